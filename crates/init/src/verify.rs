//! Geometric verification of the putative matches of an image pair, after COLMAP's `TwoViewGeometry`
//! (Schönberger and Frahm, "Structure-from-Motion Revisited", CVPR 2016, §4.1): RANSAC estimates of the
//! essential matrix (calibrated cameras), the fundamental matrix and a homography; the pair is classified as
//! calibrated, uncalibrated, planar/panoramic (the homography explains nearly as many matches as the epipolar
//! model, so the epipolar geometry is unreliable) or degenerate (too few inliers). Guided matching with the
//! returned F lives with the matcher in sfm-features; the pipeline calls it and verifies again.

use nalgebra::{Matrix3, Point2};
use sfm_core::{Camera, Match, Rigid3};

use crate::essential::{
    ransac_essential, EssentialEstimator, EssentialSolver, FundamentalEstimator,
};
use crate::homography::HomographyEstimator;
use crate::ransac::{ransac, required_iterations, RansacOptions};
use crate::relative_pose::{inlier_correspondences, pose_from_essential};

/// Verification options (COLMAP's `TwoViewGeometryOptions` defaults).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VerifyOptions {
    /// RANSAC settings; `max_error` is the inlier threshold in pixels (default 4).
    pub ransac: RansacOptions,
    /// Fewer inliers than this make the pair degenerate (default 15).
    pub min_num_inliers: usize,
    /// A smaller fraction of inliers among the putative matches makes the pair degenerate (default 0.25):
    /// random matches between unrelated images always contain a few that fit some epipolar geometry.
    pub min_inlier_ratio: f64,
    /// A homography with at least this fraction of the epipolar model's inliers marks the pair planar or
    /// panoramic (default 0.8).
    pub max_h_inlier_ratio: f64,
    /// Minimal solver of the essential matrix (default five-point).
    pub essential_solver: EssentialSolver,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        Self {
            ransac: RansacOptions::default(),
            min_num_inliers: 15,
            min_inlier_ratio: 0.25,
            max_h_inlier_ratio: 0.8,
            essential_solver: EssentialSolver::default(),
        }
    }
}

/// What the matches of a pair are consistent with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TwoViewModel {
    /// An essential matrix (known intrinsics) explains the matches.
    Calibrated,
    /// A fundamental matrix explains them (intrinsics unknown or the essential fit was poor).
    Uncalibrated,
    /// A homography explains nearly as many: a planar scene or a pure rotation.
    PlanarOrPanoramic,
    /// Too few consistent matches.
    Degenerate,
}

/// The verified geometry of a pair.
#[derive(Clone, Debug)]
pub struct TwoViewGeometry {
    /// The classification.
    pub model: TwoViewModel,
    /// The inlier matches of the chosen model.
    pub inliers: Vec<Match>,
    /// Inliers over putative matches.
    pub inlier_ratio: f64,
    /// Fundamental matrix in pixels (`x2^T F x1 = 0`), when estimated.
    pub fundamental: Option<Matrix3<f64>>,
    /// Essential matrix, for calibrated pairs.
    pub essential: Option<Matrix3<f64>>,
    /// Homography in pixels, when estimated.
    pub homography: Option<Matrix3<f64>>,
    /// Relative pose (unit translation) from the essential matrix, for calibrated pairs.
    pub cam2_from_cam1: Option<Rigid3>,
}

/// Verifies the putative `matches` between keypoints `kp1` (camera `cam1`) and `kp2` (camera `cam2`), all in
/// pixels. Geometric failure is reported as [`TwoViewModel::Degenerate`], not as an error.
pub fn verify_pair(
    cam1: &Camera,
    kp1: &[Point2<f64>],
    cam2: &Camera,
    kp2: &[Point2<f64>],
    matches: &[Match],
    options: &VerifyOptions,
) -> TwoViewGeometry {
    let valid: Vec<Match> = matches
        .iter()
        .copied()
        .filter(|m| (m.idx1 as usize) < kp1.len() && (m.idx2 as usize) < kp2.len())
        .collect();
    let degenerate = TwoViewGeometry {
        model: TwoViewModel::Degenerate,
        inliers: Vec::new(),
        inlier_ratio: 0.0,
        fundamental: None,
        essential: None,
        homography: None,
        cam2_from_cam1: None,
    };
    if valid.len() < options.min_num_inliers.max(8) {
        return degenerate;
    }
    let p1: Vec<Point2<f64>> = valid.iter().map(|m| kp1[m.idx1 as usize]).collect();
    let p2: Vec<Point2<f64>> = valid.iter().map(|m| kp2[m.idx2 as usize]).collect();
    let n1: Vec<Point2<f64>> = p1
        .iter()
        .map(|p| Point2::from(cam1.cam_from_img(*p)))
        .collect();
    let n2: Vec<Point2<f64>> = p2
        .iter()
        .map(|p| Point2::from(cam2.cam_from_img(*p)))
        .collect();
    let focal = 0.5 * (cam1.focal_lengths().0 + cam2.focal_lengths().0);
    let e = ransac_essential(
        EssentialEstimator {
            x1: &n1,
            x2: &n2,
            pixel_scale: focal,
        },
        options.essential_solver,
        &options.ransac,
    );
    let f = ransac(&FundamentalEstimator { x1: &p1, x2: &p2 }, &options.ransac);
    let best_epipolar = e.num_inliers.max(f.num_inliers);
    if best_epipolar < options.min_num_inliers
        || (best_epipolar as f64) < options.min_inlier_ratio * valid.len() as f64
    {
        return degenerate;
    }
    // The homography only matters if it explains `max_h_inlier_ratio` of the epipolar inliers: search just
    // long enough to find a model with that inlier ratio (in a general 3D scene no homography has it, and an
    // uncapped search would run to `max_iterations`).
    let h_ratio = options.max_h_inlier_ratio * best_epipolar as f64 / valid.len() as f64;
    let h_options = RansacOptions {
        max_iterations: required_iterations(h_ratio, 4, options.ransac.confidence)
            .clamp(options.ransac.min_iterations, options.ransac.max_iterations),
        ..options.ransac
    };
    let h = ransac(&HomographyEstimator { x1: &p1, x2: &p2 }, &h_options);
    let pick = |mask: &[bool]| -> Vec<Match> {
        valid
            .iter()
            .zip(mask)
            .filter(|(_, &k)| k)
            .map(|(m, _)| *m)
            .collect()
    };
    let planar = h.num_inliers as f64 >= options.max_h_inlier_ratio * best_epipolar as f64;
    // Prefer the essential matrix unless the fundamental matrix explains clearly more (wrong intrinsics).
    let calibrated = e.num_inliers as f64 >= 0.95 * f.num_inliers as f64;
    let (model, mask) = match (planar, calibrated) {
        (true, _) => (TwoViewModel::PlanarOrPanoramic, &h.inliers),
        (false, true) => (TwoViewModel::Calibrated, &e.inliers),
        (false, false) => (TwoViewModel::Uncalibrated, &f.inliers),
    };
    let inliers = pick(mask);
    let cam2_from_cam1 = e.model.as_ref().and_then(|em| {
        let (a, b) = inlier_correspondences(&n1, &n2, &e.inliers);
        pose_from_essential(em, &a, &b).map(|(p, _)| p)
    });
    TwoViewGeometry {
        model,
        inlier_ratio: inliers.len() as f64 / valid.len() as f64,
        inliers,
        fundamental: f.model,
        essential: e.model,
        homography: h.model.map(|m| m.h),
        cam2_from_cam1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sfm_core::synthetic::points::{generate_point_scene, PointSceneOptions};

    #[test]
    fn general_scenes_verify_as_calibrated_and_planes_as_planar() {
        let s = generate_point_scene(&PointSceneOptions {
            outlier_ratio: 0.3,
            seed: 2,
            ..Default::default()
        });
        let k = s
            .matches
            .iter()
            .position(|p| p.view1 == 2 && p.view2 == 5)
            .unwrap();
        let cam = s.ground_truth.cameras[&1];
        let g = verify_pair(
            &cam,
            &s.keypoints[1],
            &cam,
            &s.keypoints[4],
            &s.matches[k].matches,
            &VerifyOptions::default(),
        );
        assert_eq!(g.model, TwoViewModel::Calibrated);
        let true_in = s.is_inlier[k].iter().filter(|&&t| t).count();
        assert!(
            (g.inliers.len() as f64 - true_in as f64).abs() < 0.05 * true_in as f64,
            "{} vs {true_in}",
            g.inliers.len()
        );
        assert!(g.cam2_from_cam1.is_some());

        // A pure rotation: every match is explained by a homography.
        let rot = Rigid3::new(
            nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.1, 0.02),
            nalgebra::Vector3::zeros(),
        );
        let mut rng = sfm_core::rng::Rng::new(1);
        let (mut a, mut b) = (Vec::new(), Vec::new());
        while a.len() < 200 {
            let p = nalgebra::Vector3::new(
                rng.range(-2.0, 2.0),
                rng.range(-1.5, 1.5),
                rng.range(3.0, 9.0),
            );
            if let (Some(x), Some(y)) = (
                cam.project(&p),
                cam.project(&rot.transform_vector_point(&p)),
            ) {
                if cam.contains(&x) && cam.contains(&y) {
                    a.push(x);
                    b.push(y);
                }
            }
        }
        let matches: Vec<Match> = (0..a.len() as u32)
            .map(|i| Match { idx1: i, idx2: i })
            .collect();
        let g = verify_pair(&cam, &a, &cam, &b, &matches, &VerifyOptions::default());
        assert_eq!(g.model, TwoViewModel::PlanarOrPanoramic);
        // And unrelated images are degenerate.
        let shuffled: Vec<Match> = (0..a.len() as u32)
            .map(|i| Match {
                idx1: i,
                idx2: (i * 37 + 11) % a.len() as u32,
            })
            .collect();
        assert_eq!(
            verify_pair(&cam, &a, &cam, &b, &shuffled, &VerifyOptions::default()).model,
            TwoViewModel::Degenerate
        );
    }
}
