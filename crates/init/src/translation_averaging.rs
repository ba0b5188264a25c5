//! Translation averaging: every view's camera centre from the directions between pairs' centres (from
//! their relative poses once the rotations are averaged), up to one scale — the second step of a global
//! mapper. Least unsquared deviations (Özyeşil and Singer, "Robust camera location estimation by convex
//! programming", CVPR 2015): minimise Σ ‖c_j − c_i − d_ij u_ij‖ over the centres and the pair lengths
//! d_ij ≥ 1, by alternating the lengths (the projections, at least 1) with a reweighted least-squares
//! solve of the centres (ℓ1 weights, so wrong pairs count little). The lengths' floor fixes the scale and
//! keeps each pair's sign; the first centre is the origin.
//!
//! Directions alone cannot place cameras that all lie on one line (a sideways walk), nor scale the
//! pairs of a chain: there the spacing is unobservable. The global mapper therefore solves this problem
//! over cameras and points, with the tracks' rays as the directions ([`crate::global_positioning`]).

use faer::Mat;
use nalgebra::{Matrix3, Vector3};

use crate::view_system;

/// The direction between the centres of one pair.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PairDirection {
    /// First view (index).
    pub i: usize,
    /// Second view.
    pub j: usize,
    /// Unit direction from view i's centre to view j's, world frame.
    pub direction: Vector3<f64>,
}

/// Reweighting iterations.
const ITERATIONS: usize = 50;

/// Residuals below this (in units of the shortest pair length) weigh alike in the ℓ1 reweighting.
const RESIDUAL_FLOOR: f64 = 1e-3;

/// The centres of `num_views` views (the first at the origin); `None` when the pairs do not connect the
/// views or an index is out of range.
pub fn average_translations(
    num_views: usize,
    pairs: &[PairDirection],
) -> Option<Vec<Vector3<f64>>> {
    if num_views < 2
        || pairs
            .iter()
            .any(|p| p.i >= num_views || p.j >= num_views || p.i == p.j)
        || !connected(num_views, pairs)
    {
        return None;
    }
    // Each pair's length is its projection when that is above 1 (the residual is then the part of
    // c_j − c_i across u) and 1 otherwise (the residual is c_j − c_i − u): solved jointly with the
    // centres for the current split and weights, which are then updated.
    let mut at_floor = vec![true; pairs.len()];
    let mut weights = vec![1.0; pairs.len()];
    let mut solver = view_system::Solver::default();
    let mut centres = solve(&mut solver, num_views, pairs, &at_floor, &weights)?;
    for _ in 0..ITERATIONS {
        // The objective shrinks with the scale until a length reaches its floor: there is its optimum.
        let smallest = pairs
            .iter()
            .map(|p| (centres[p.j] - centres[p.i]).dot(&p.direction))
            .fold(f64::INFINITY, f64::min);
        if smallest > 1.0 && smallest.is_finite() {
            centres.iter_mut().for_each(|c| *c /= smallest);
        }
        for ((floor, w), p) in at_floor.iter_mut().zip(&mut weights).zip(pairs) {
            let delta = centres[p.j] - centres[p.i];
            let d = delta.dot(&p.direction).max(1.0);
            *floor = d <= 1.0;
            *w = 1.0 / (delta - p.direction * d).norm().max(RESIDUAL_FLOOR);
        }
        centres = solve(&mut solver, num_views, pairs, &at_floor, &weights)?;
    }
    Some(centres)
}

/// Whether the pairs connect every view (union-find).
fn connected(n: usize, pairs: &[PairDirection]) -> bool {
    let mut parent: Vec<usize> = (0..n).collect();
    fn root(parent: &mut [usize], mut v: usize) -> usize {
        while parent[v] != v {
            parent[v] = parent[parent[v]];
            v = parent[v];
        }
        v
    }
    for p in pairs {
        let (a, b) = (root(&mut parent, p.i), root(&mut parent, p.j));
        parent[a] = b;
    }
    let r = root(&mut parent, 0);
    (0..n).all(|v| root(&mut parent, v) == r)
}

/// The weighted least-squares centres (c_0 = 0) of Σ w ‖P (c_j − c_i) − t‖², where a pair at its length
/// floor has P = I, t = u and one above it P = I − u uᵀ, t = 0.
fn solve(
    solver: &mut view_system::Solver,
    n: usize,
    pairs: &[PairDirection],
    at_floor: &[bool],
    weights: &[f64],
) -> Option<Vec<Vector3<f64>>> {
    let unknowns = 3 * (n - 1);
    let column = view_system::column;
    let mut entries = view_system::Entries::default();
    let mut rhs = Mat::<f64>::zeros(unknowns, 1);
    for ((p, &floor), &w) in pairs.iter().zip(at_floor).zip(weights) {
        let u = p.direction;
        // PᵀP = P for both projections.
        let (block, target) = if floor {
            (Matrix3::identity(), u)
        } else {
            (Matrix3::identity() - u * u.transpose(), Vector3::zeros())
        };
        for (a, sa) in [(p.j, 1.0), (p.i, -1.0)] {
            let Some(ca) = column(a) else { continue };
            for k in 0..3 {
                rhs[(ca + k, 0)] += w * sa * target[k];
            }
            for (b, sb) in [(p.j, 1.0), (p.i, -1.0)] {
                let Some(cb) = column(b) else { continue };
                for r in 0..3 {
                    for c in 0..3 {
                        entries.add(ca + r, cb + c, w * sa * sb * block[(r, c)]);
                    }
                }
            }
        }
    }
    solver.solve(n, entries, &rhs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use sfm_core::rng::Rng;

    #[test]
    fn centres_in_general_position_come_back_up_to_scale_despite_wrong_directions() {
        const OUTLIERS: f64 = 0.1;
        const NOISE: f64 = 0.01;
        let mut rng = Rng::new(2);
        let n = 40;
        let truth: Vec<Vector3<f64>> = (0..n)
            .map(|_| Vector3::new(rng.normal(), rng.normal(), 0.3 * rng.normal()) * 5.0)
            .collect();
        let mut pairs = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                if rng.uniform() > 0.3 {
                    continue;
                }
                let true_direction = (truth[j] - truth[i]).normalize();
                let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * NOISE;
                let direction = if rng.uniform() < OUTLIERS {
                    Vector3::new(rng.normal(), rng.normal(), rng.normal()).normalize()
                } else {
                    (true_direction + noise).normalize()
                };
                pairs.push(PairDirection { i, j, direction });
            }
        }
        let est = average_translations(n, &pairs).unwrap();
        // Align scale (the centres are relative to the first).
        let rel_truth: Vec<Vector3<f64>> = truth.iter().map(|c| c - truth[0]).collect();
        let scale = est
            .iter()
            .zip(&rel_truth)
            .map(|(e, t)| e.dot(t))
            .sum::<f64>()
            / est.iter().map(|e| e.norm_squared()).sum::<f64>();
        let mut errors: Vec<f64> = est
            .iter()
            .zip(&rel_truth)
            .map(|(e, t)| (e * scale - t).norm())
            .collect();
        errors.sort_by(f64::total_cmp);
        let spread = rel_truth.iter().map(|c| c.norm()).sum::<f64>() / n as f64;
        let median = errors[n / 2] / spread;
        eprintln!(
            "median error {median:.4} of the spread, max {:.4}",
            errors[n - 1] / spread
        );
        // ~1° of direction noise, 10 % of the pairs wrong: measured 0.036 of the spread (median), 0.22
        // at most; without the wrong pairs 0.012 / 0.028, without the noise 0.003 / 0.11, exact 0.
        assert!(median < 0.05, "{median}");
        assert!(errors[n - 1] / spread < 0.3, "{}", errors[n - 1] / spread);
    }

    #[test]
    fn disconnected_or_bad_input_is_refused() {
        let d = Vector3::x();
        let pairs = [
            PairDirection {
                i: 0,
                j: 1,
                direction: d,
            },
            PairDirection {
                i: 2,
                j: 3,
                direction: d,
            },
        ];
        assert!(average_translations(4, &pairs).is_none());
        assert!(average_translations(2, &pairs).is_none());
    }
}
