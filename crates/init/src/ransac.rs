//! RANSAC (Fischler and Bolles, CACM 1981) with an adaptive number of iterations from the inlier ratio and
//! local optimisation of the best model by non-minimal refits on its inliers (LO-RANSAC, Chum, Matas and
//! Kittler, DAGM 2003). Models are ranked by the truncated quadratic cost (MSAC, Torr and Zisserman, CVIU
//! 2000), which prefers the more accurate of two models with similar support. One estimator interface serves
//! every estimator in sfm-init; seeds are explicit.

use sfm_core::rng::Rng;

/// A model estimator: minimal sample size, fitting, and residuals.
pub trait Estimator {
    /// The estimated model.
    type Model: Clone;
    /// Size of a minimal sample.
    const MIN_SAMPLE_SIZE: usize;
    /// Number of data points.
    fn len(&self) -> usize;
    /// Whether there are no data points.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Models fitted to the points `sample` (minimal or larger); possibly several, possibly none.
    fn fit(&self, sample: &[usize]) -> Vec<Self::Model>;
    /// Squared residual of point `i` under `model`, in the units of [`RansacOptions::max_error`] squared.
    fn residual_sq(&self, model: &Self::Model, i: usize) -> f64;
    /// A better model for the points `inliers`, starting from `model` (local optimisation). The default
    /// refits from scratch with [`Estimator::fit`]; estimators with a nonlinear refinement start from `model`.
    fn refine(&self, model: &Self::Model, inliers: &[usize]) -> Vec<Self::Model> {
        let _ = model;
        self.fit(inliers)
    }
}

/// RANSAC options.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacOptions {
    /// Inlier threshold on the residual (e.g. pixels; default 4, COLMAP's two-view default).
    pub max_error: f64,
    /// Probability that at least one sample is outlier-free when the loop stops (default 0.999).
    pub confidence: f64,
    /// At least this many iterations (default 100).
    pub min_iterations: usize,
    /// At most this many iterations (default 50 000: with 60 % outliers an 8-point sample is clean once in
    /// ~1 500 draws, and only some clean samples give a model good enough to polish).
    pub max_iterations: usize,
    /// Refit the best model on its inliers (default true).
    pub local_optimization: bool,
    /// Seed of the sampling (default 0).
    pub seed: u64,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            max_error: 4.0,
            confidence: 0.999,
            min_iterations: 100,
            max_iterations: 50_000,
            local_optimization: true,
            seed: 0,
        }
    }
}

/// The outcome of RANSAC: geometric failure is a value (`model == None`), not an error.
#[derive(Clone, Debug)]
pub struct RansacReport<M> {
    /// The best model, if any sample gave one.
    pub model: Option<M>,
    /// Inlier flag per data point under `model`.
    pub inliers: Vec<bool>,
    /// Number of inliers.
    pub num_inliers: usize,
    /// Iterations run.
    pub iterations: usize,
}

/// Iterations needed to draw one all-inlier sample of size `s` with probability `confidence` when a
/// fraction `inlier_ratio` of the data are inliers.
pub fn required_iterations(inlier_ratio: f64, s: usize, confidence: f64) -> usize {
    let good = inlier_ratio.clamp(0.0, 1.0).powi(s as i32);
    if good <= f64::EPSILON {
        return usize::MAX;
    }
    if good >= 1.0 - f64::EPSILON {
        return 1;
    }
    ((1.0 - confidence).ln() / (1.0 - good).ln())
        .ceil()
        .max(1.0) as usize
}

fn score<E: Estimator>(e: &E, model: &E::Model, max_sq: f64) -> (usize, f64) {
    score_bounded(e, model, max_sq, (f64::INFINITY, 0)).unwrap_or((0, f64::INFINITY))
}

/// Inlier count and truncated squared error (MSAC cost, lower is better); `None` as soon as the cost
/// reaches `bound.0` while the points left could not bring the count to `bound.1` (the model can then
/// neither win nor be worth polishing, so the rest of the points need not be scored).
fn score_bounded<E: Estimator>(
    e: &E,
    model: &E::Model,
    max_sq: f64,
    (max_cost, min_count): (f64, usize),
) -> Option<(usize, f64)> {
    let len = e.len();
    let mut n = 0;
    let mut cost = 0.0;
    for i in 0..len {
        let r = e.residual_sq(model, i);
        if r <= max_sq {
            n += 1;
            cost += r;
        } else {
            cost += max_sq;
            if cost >= max_cost && n + (len - i - 1) < min_count {
                return None;
            }
        }
    }
    Some((n, cost))
}

/// Runs RANSAC.
pub fn ransac<E: Estimator>(estimator: &E, options: &RansacOptions) -> RansacReport<E::Model> {
    let n = estimator.len();
    let s = E::MIN_SAMPLE_SIZE;
    let max_sq = options.max_error * options.max_error;
    let mut report = RansacReport {
        model: None,
        inliers: vec![false; n],
        num_inliers: 0,
        iterations: 0,
    };
    if n < s || s == 0 {
        return report;
    }
    let mut rng = Rng::new(options.seed);
    let mut best: Option<(E::Model, usize, f64)> = None;
    // Largest unpolished support among the samples polished so far: only a sample that beats it is worth
    // polishing again, which bounds local optimisation to a few runs (Chum et al., LO-RANSAC, 2003).
    let mut polished_raw_count = 0usize;
    let mut needed = options.max_iterations;
    let mut it = 0;
    while it
        < needed
            .max(options.min_iterations)
            .min(options.max_iterations)
    {
        it += 1;
        let sample = rng.sample_indices(n, s);
        for model in estimator.fit(&sample) {
            // What a model must reach to matter: a lower cost, or the support that gets it polished.
            let bound = match &best {
                Some(b) if options.local_optimization => {
                    (b.2, b.1.div_ceil(2).max(polished_raw_count + 1).max(3 * s))
                }
                Some(b) => (b.2, usize::MAX),
                None => (f64::INFINITY, 0),
            };
            let Some((count, cost)) = score_bounded(estimator, &model, max_sq, bound) else {
                continue;
            };
            let mut cand = (model, count, cost);
            // Minimal samples of noisy points give rough models; one with at least half the best support (and
            // more raw support than any polished before) is polished before the comparison, so a rough
            // correct model is not lost to a lucky wrong one.
            let promising = best
                .as_ref()
                .is_none_or(|b| cost < b.2 || (2 * count >= b.1 && count > polished_raw_count));
            if options.local_optimization && promising && count >= 3 * s {
                polished_raw_count = polished_raw_count.max(count);
                cand = local_optimize(estimator, cand, max_sq);
            }
            if best.as_ref().is_none_or(|b| cand.2 < b.2) {
                needed = required_iterations(cand.1 as f64 / n as f64, s, options.confidence);
                best = Some(cand);
            }
        }
    }
    report.iterations = it;
    if let Some((model, _, _)) = best {
        for (i, f) in report.inliers.iter_mut().enumerate() {
            *f = estimator.residual_sq(&model, i) <= max_sq;
        }
        report.num_inliers = report.inliers.iter().filter(|&&f| f).count();
        report.model = Some(model);
    }
    report
}

/// Refines on the inliers until the cost stops decreasing (at most 10 rounds: a rough model's support grows
/// over several rounds).
fn local_optimize<E: Estimator>(
    e: &E,
    mut best: (E::Model, usize, f64),
    max_sq: f64,
) -> (E::Model, usize, f64) {
    for _ in 0..10 {
        let inliers: Vec<usize> = (0..e.len())
            .filter(|&i| e.residual_sq(&best.0, i) <= max_sq)
            .collect();
        let mut improved = false;
        for m in e.refine(&best.0, &inliers) {
            let (count, cost) = score(e, &m, max_sq);
            if cost < best.2 {
                best = (m, count, cost);
                improved = true;
            }
        }
        if !improved {
            break;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A line y = a x + b through 2D points.
    struct Line(Vec<(f64, f64)>);

    impl Estimator for Line {
        type Model = (f64, f64);
        const MIN_SAMPLE_SIZE: usize = 2;
        fn len(&self) -> usize {
            self.0.len()
        }
        fn fit(&self, s: &[usize]) -> Vec<(f64, f64)> {
            // Least squares over the sample.
            let n = s.len() as f64;
            let (mx, my) = s.iter().fold((0.0, 0.0), |a, &i| {
                (a.0 + self.0[i].0 / n, a.1 + self.0[i].1 / n)
            });
            let (sxy, sxx) = s.iter().fold((0.0, 0.0), |a, &i| {
                let (dx, dy) = (self.0[i].0 - mx, self.0[i].1 - my);
                (a.0 + dx * dy, a.1 + dx * dx)
            });
            if sxx < 1e-12 {
                return vec![];
            }
            let a = sxy / sxx;
            vec![(a, my - a * mx)]
        }
        fn residual_sq(&self, m: &(f64, f64), i: usize) -> f64 {
            let (x, y) = self.0[i];
            (y - m.0 * x - m.1).powi(2)
        }
    }

    #[test]
    fn finds_a_line_among_60_percent_outliers_and_stops_early_when_clean() {
        let mut rng = Rng::new(1);
        let pts: Vec<(f64, f64)> = (0..200)
            .map(|i| {
                let x = i as f64 * 0.1;
                if i % 5 < 3 {
                    (x, rng.range(-50.0, 50.0))
                } else {
                    (x, 2.0 * x + 1.0 + 0.01 * rng.normal())
                }
            })
            .collect();
        let r = ransac(
            &Line(pts),
            &RansacOptions {
                max_error: 0.1,
                ..Default::default()
            },
        );
        let (a, b) = r.model.unwrap();
        assert!((a - 2.0).abs() < 0.01 && (b - 1.0).abs() < 0.05, "{a} {b}");
        assert!(
            r.num_inliers >= 80 && r.num_inliers < 90,
            "{}",
            r.num_inliers
        );
        let clean: Vec<(f64, f64)> = (0..100).map(|i| (i as f64, 3.0 * i as f64)).collect();
        let r = ransac(
            &Line(clean),
            &RansacOptions {
                min_iterations: 1,
                ..Default::default()
            },
        );
        assert_eq!(r.num_inliers, 100);
        assert!(r.iterations <= 2, "{}", r.iterations);
        // Deterministic for a seed.
        assert_eq!(required_iterations(0.5, 8, 0.999), 1765);
    }
}
