//! Accuracy and completeness of a point cloud against ground-truth surface points, as in the Tanks and
//! Temples benchmark (Knapitsch et al., SIGGRAPH 2017): precision is the fraction of reconstructed points
//! within `threshold` of the truth, recall the fraction of true points within `threshold` of the
//! reconstruction, and the F-score their harmonic mean.

use rayon::prelude::*;

use crate::grid::HashGrid;

/// Precision, recall and F-score at one distance threshold.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CloudScore {
    /// The distance threshold, scene units.
    pub threshold: f32,
    /// Fraction of reconstructed points near the truth.
    pub precision: f64,
    /// Fraction of true points near the reconstruction.
    pub recall: f64,
    /// Harmonic mean of precision and recall (0 when both are 0).
    pub f_score: f64,
}

fn fraction_near(queries: &[[f32; 3]], targets: &[[f32; 3]], threshold: f32) -> f64 {
    if queries.is_empty() {
        return 0.0;
    }
    let grid = HashGrid::new(targets, threshold);
    let near = queries
        .par_iter()
        .filter(|q| grid.nearest_within(q).is_some())
        .count();
    near as f64 / queries.len() as f64
}

/// Scores `reconstruction` against `truth` at `threshold` (> 0).
pub fn score_cloud(reconstruction: &[[f32; 3]], truth: &[[f32; 3]], threshold: f32) -> CloudScore {
    let precision = fraction_near(reconstruction, truth, threshold);
    let recall = fraction_near(truth, reconstruction, threshold);
    let f_score = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    CloudScore {
        threshold,
        precision,
        recall,
        f_score,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_partial_and_offset_clouds() {
        let truth: Vec<[f32; 3]> = (0..100).map(|i| [i as f32 * 0.1, 0.0, 0.0]).collect();
        let s = score_cloud(&truth, &truth, 0.05);
        assert_eq!((s.precision, s.recall, s.f_score), (1.0, 1.0, 1.0));
        let half = &truth[..50];
        let s = score_cloud(half, &truth, 0.05);
        assert!((s.precision - 1.0).abs() < 1e-12 && (s.recall - 0.5).abs() < 1e-12);
        let off: Vec<[f32; 3]> = truth.iter().map(|p| [p[0], 0.2, 0.0]).collect();
        assert_eq!(score_cloud(&off, &truth, 0.05).f_score, 0.0);
    }
}
