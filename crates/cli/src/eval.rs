//! `sfm eval`: scores a workspace (or a COLMAP text model folder) against a ground truth in the synthetic
//! renderer's layout (`images/`, `depth/NAME.npy`, `sparse/`). Poses: registration rate, rotation error
//! after a global rotation alignment, relative rotation and translation-direction errors over all pairs,
//! AUC at 5/10/30 degrees. Depth: the standard measures of Eigen et al. (NIPS 2014) — abs_rel, sq_rel, RMSE,
//! log-RMSE, delta < 1.25^k — after per-image median scaling and after the single scale of the similarity
//! alignment, with the fraction of true pixels that have an estimate. Cloud: precision, recall and F-score
//! of `points.ply` (aligned to the truth) against the visible true surface (the true depth maps
//! back-projected), at 1 % of that surface's bounding-box diagonal.

use std::path::{Path, PathBuf};

use serde::Serialize;
use sfm_core::alignment::{max, median, pose_errors};
use sfm_core::io::colmap::read_model;
use sfm_core::io::npy::read_depth_npy;
use sfm_core::{DepthMap, Reconstruction};

use crate::error::{Error, Result};
use crate::photos::view_stem;

/// Pose scores.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PoseScores {
    /// Ground-truth views.
    pub views: usize,
    /// Registered among them.
    pub registered: usize,
    /// Registered / views.
    pub registration_rate: f64,
    /// Rotation error after alignment, degrees.
    pub rotation_median_deg: f64,
    /// Maximum of the same.
    pub rotation_max_deg: f64,
    /// Relative rotation error over pairs, median, degrees.
    pub pair_rotation_median_deg: f64,
    /// Translation-direction error over pairs, median, degrees.
    pub pair_translation_median_deg: f64,
    /// Maximum of the same.
    pub pair_translation_max_deg: f64,
    /// AUC of max(rotation, translation) pair error at 5, 10 and 30 degrees.
    pub auc: [f64; 3],
}

/// Depth scores under one scaling.
#[derive(Clone, Debug, Default, Serialize)]
pub struct DepthScores {
    /// Mean |d - g| / g.
    pub abs_rel: f64,
    /// Mean (d - g)^2 / g.
    pub sq_rel: f64,
    /// Root mean square error, ground-truth units.
    pub rmse: f64,
    /// RMSE of log depth.
    pub log_rmse: f64,
    /// Fraction with max(d/g, g/d) below 1.25, 1.25^2, 1.25^3.
    pub delta: [f64; 3],
}

/// Depth evaluation.
#[derive(Clone, Debug, Default, Serialize)]
pub struct DepthEvaluation {
    /// Frames scored.
    pub frames: usize,
    /// Fraction of true pixels with an estimate.
    pub coverage: f64,
    /// Each image scaled by its median ratio.
    pub median_scaled: DepthScores,
    /// All images scaled by the alignment's scale.
    pub aligned: DepthScores,
}

/// Everything `sfm eval` reports.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Evaluation {
    /// Pose scores.
    pub poses: PoseScores,
    /// Depth scores, when the workspace has depth maps.
    pub depth: Option<DepthEvaluation>,
    /// Fused-cloud scores, when the workspace has `points.ply`.
    pub cloud: Option<CloudEvaluation>,
}

/// Fused point cloud against the visible true surface.
#[derive(Clone, Debug, Default, Serialize)]
pub struct CloudEvaluation {
    /// Distance threshold: 1 % of the diagonal of the visible truth's bounding box, truth units.
    pub threshold: f64,
    /// Fraction of fused points within the threshold of the truth.
    pub precision: f64,
    /// Fraction of truth points within the threshold of the cloud.
    pub recall: f64,
    /// Harmonic mean.
    pub f_score: f64,
    /// Fused points.
    pub points: usize,
}

/// The model folder of a workspace: `refined/`, else `sparse/`, else the folder itself.
pub fn model_dir(path: &Path) -> PathBuf {
    for sub in ["refined", "sparse"] {
        let model = path.join(sub);
        if model.join("images.txt").is_file() || model.join("images.bin").is_file() {
            return model;
        }
    }
    path.to_path_buf()
}

/// Scores `estimate` (workspace or model folder) against the ground truth folder `gt`.
///
/// # Errors
/// [`Error::Input`] when either model cannot be read.
pub fn evaluate(estimate: &Path, gt: &Path) -> Result<Evaluation> {
    let read = |dir: &Path| {
        read_model(dir).map_err(|e| Error::Input {
            path: dir.to_path_buf(),
            reason: format!("not a readable COLMAP model ({e})"),
        })
    };
    let mut est = read(&model_dir(estimate))?;
    let truth = read(&gt.join("sparse"))?;
    // Views are matched by name; an estimate made from converted copies (frame_0001.jpg for the truth's
    // frame_0001.png) is matched by the name without extension.
    let truth_by_stem: std::collections::HashMap<String, String> = truth
        .views
        .values()
        .map(|v| (view_stem(&v.name), v.name.clone()))
        .collect();
    for v in est.views.values_mut() {
        if let Some(name) = truth_by_stem.get(&view_stem(&v.name)) {
            v.name = name.clone();
        }
    }
    let e = pose_errors(&est, &truth);
    let poses = PoseScores {
        views: e.num_views,
        registered: e.num_registered,
        registration_rate: e.registration_rate(),
        rotation_median_deg: median(&e.rotation_deg),
        rotation_max_deg: max(&e.rotation_deg),
        pair_rotation_median_deg: median(&e.pair_rotation_deg),
        pair_translation_median_deg: median(&e.pair_translation_deg),
        pair_translation_max_deg: max(&e.pair_translation_deg),
        auc: [e.auc(5.0), e.auc(10.0), e.auc(30.0)],
    };
    let scale = e.alignment.map_or(1.0, |a| a.scale);
    let depth = evaluate_depth(estimate, gt, &est, scale);
    let cloud = e
        .alignment
        .and_then(|a| evaluate_cloud(&estimate.join("points.ply"), gt, &truth, &a));
    Ok(Evaluation {
        poses,
        depth,
        cloud,
    })
}

/// The visible true surface: every 4th pixel of every ground-truth depth map, in world coordinates.
fn visible_truth(gt: &Path, truth: &Reconstruction) -> Vec<[f32; 3]> {
    let mut out = Vec::new();
    for v in truth.views.values() {
        let (Some(pose), Some(camera)) = (v.cam_from_world, truth.cameras.get(&v.camera_id)) else {
            continue;
        };
        let Some(d) = read_depth(&gt.join("depth").join(format!("{}.npy", view_stem(&v.name))))
        else {
            continue;
        };
        let camera = camera.scaled_to(d.width, d.height);
        let world_from_cam = pose.inverse();
        for y in (0..d.height).step_by(4) {
            for x in (0..d.width).step_by(4) {
                if let Some(p) = d.point_in_cam(x, y, &camera) {
                    let w = world_from_cam.transform_vector_point(&p);
                    out.push([w.x as f32, w.y as f32, w.z as f32]);
                }
            }
        }
    }
    out
}

fn evaluate_cloud(
    ply: &Path,
    gt: &Path,
    truth: &Reconstruction,
    alignment: &sfm_core::alignment::Similarity,
) -> Option<CloudEvaluation> {
    let cloud = sfm_fusion::read_ply(ply).ok()?;
    let truth_points = visible_truth(gt, truth);
    if truth_points.is_empty() || cloud.is_empty() {
        return None;
    }
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in &truth_points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let diag = (0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum::<f32>().sqrt();
    let aligned: Vec<[f32; 3]> = cloud
        .positions
        .iter()
        .map(|p| {
            let q = alignment.apply(&nalgebra::Vector3::new(
                f64::from(p[0]),
                f64::from(p[1]),
                f64::from(p[2]),
            ));
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect();
    let s = sfm_fusion::score_cloud(&aligned, &truth_points, 0.01 * diag);
    Some(CloudEvaluation {
        threshold: f64::from(s.threshold),
        precision: s.precision,
        recall: s.recall,
        f_score: s.f_score,
        points: cloud.len(),
    })
}

fn read_depth(path: &Path) -> Option<DepthMap> {
    read_depth_npy(path).ok()
}

#[derive(Default)]
struct Accumulator {
    n: f64,
    abs_rel: f64,
    sq_rel: f64,
    sq: f64,
    log_sq: f64,
    delta: [f64; 3],
}

impl Accumulator {
    fn add(&mut self, d: f64, g: f64) {
        self.n += 1.0;
        self.abs_rel += (d - g).abs() / g;
        self.sq_rel += (d - g).powi(2) / g;
        self.sq += (d - g).powi(2);
        self.log_sq += (d.ln() - g.ln()).powi(2);
        let ratio = (d / g).max(g / d);
        for (k, t) in self.delta.iter_mut().enumerate() {
            if ratio < 1.25f64.powi(k as i32 + 1) {
                *t += 1.0;
            }
        }
    }

    fn scores(&self) -> DepthScores {
        let n = self.n.max(1.0);
        DepthScores {
            abs_rel: self.abs_rel / n,
            sq_rel: self.sq_rel / n,
            rmse: (self.sq / n).sqrt(),
            log_rmse: (self.log_sq / n).sqrt(),
            delta: self.delta.map(|t| t / n),
        }
    }
}

fn evaluate_depth(
    workspace: &Path,
    gt: &Path,
    est: &Reconstruction,
    scale: f64,
) -> Option<DepthEvaluation> {
    let mut pairs = Vec::new();
    for v in est.views.values() {
        let stem = view_stem(&v.name);
        let Some(d) = read_depth(&workspace.join("depth").join(format!("{stem}.npy"))) else {
            continue;
        };
        let Some(g) = read_depth(&gt.join("depth").join(format!("{stem}.npy"))) else {
            continue;
        };
        pairs.push((d, g));
    }
    let (est, truth): (Vec<DepthMap>, Vec<DepthMap>) = pairs.into_iter().unzip();
    depth_scores(&est, &truth, scale)
}

/// Depth scores of `estimates[i]` against `truths[i]` (resampled to the estimate's size by nearest
/// neighbour), per-image median scaled and scaled by `scale`; `None` when no pixel is comparable.
pub fn depth_scores(
    estimates: &[DepthMap],
    truths: &[DepthMap],
    scale: f64,
) -> Option<DepthEvaluation> {
    let mut med = Accumulator::default();
    let mut ali = Accumulator::default();
    let (mut frames, mut covered, mut total) = (0usize, 0usize, 0usize);
    for (d, g) in estimates.iter().zip(truths) {
        let g = g.resized_nearest(d.width, d.height);
        let pairs: Vec<(f64, f64)> = d
            .depth
            .iter()
            .zip(&g.depth)
            .filter(|(_, g)| **g > 0.0)
            .map(|(d, g)| (f64::from(*d), f64::from(*g)))
            .collect();
        total += pairs.len();
        let valid: Vec<(f64, f64)> = pairs.into_iter().filter(|(d, _)| *d > 0.0).collect();
        if valid.is_empty() {
            continue;
        }
        covered += valid.len();
        frames += 1;
        let ratios: Vec<f64> = valid.iter().map(|(d, g)| g / d).collect();
        let s = median(&ratios);
        for (d, g) in &valid {
            med.add(d * s, *g);
            ali.add(d * scale, *g);
        }
    }
    (frames > 0).then(|| DepthEvaluation {
        frames,
        coverage: covered as f64 / total.max(1) as f64,
        median_scaled: med.scores(),
        aligned: ali.scores(),
    })
}
