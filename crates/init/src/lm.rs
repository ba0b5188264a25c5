//! A small Levenberg-Marquardt minimiser (Marquardt 1963) for refinements with a handful of parameters:
//! forward-difference Jacobian, multiplicative damping of the normal equations' diagonal, accept/reject steps.

use nalgebra::{DMatrix, DVector};

/// Minimises the sum of squared `residuals` over a parameter `P` updated by `step(p, delta)` with a
/// `dim`-dimensional delta; returns the best parameter found within `iterations`.
pub(crate) fn minimize<P: Clone>(
    start: P,
    dim: usize,
    iterations: usize,
    residuals: impl Fn(&P) -> Vec<f64>,
    step: impl Fn(&P, &[f64]) -> P,
) -> P {
    let cost = |r: &[f64]| r.iter().map(|v| v * v).sum::<f64>();
    let mut p = start;
    let mut r0 = residuals(&p);
    let mut c0 = cost(&r0);
    let mut lambda = 1e-3;
    let h = 1e-7;
    for _ in 0..iterations {
        let mut j = DMatrix::<f64>::zeros(r0.len(), dim);
        for k in 0..dim {
            let mut d = vec![0.0; dim];
            d[k] = h;
            for (i, (a, b)) in residuals(&step(&p, &d)).iter().zip(&r0).enumerate() {
                j[(i, k)] = (a - b) / h;
            }
        }
        let jtj = j.transpose() * &j;
        let jtr = j.transpose() * DVector::from_column_slice(&r0);
        let mut improved = false;
        for _ in 0..8 {
            let mut damped = jtj.clone();
            for k in 0..dim {
                damped[(k, k)] += lambda * jtj[(k, k)].max(1e-12);
            }
            let Some(delta) = damped.lu().solve(&(-&jtr)) else {
                break;
            };
            let cand = step(&p, delta.as_slice());
            let r1 = residuals(&cand);
            let c1 = cost(&r1);
            if c1 < c0 {
                let converged = c0 - c1 < 1e-12 * c0.max(1e-300);
                p = cand;
                r0 = r1;
                c0 = c1;
                lambda = (lambda * 0.3).max(1e-12);
                improved = !converged;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    p
}
