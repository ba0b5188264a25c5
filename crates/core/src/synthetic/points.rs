//! Point-level synthetic scenes for geometry tests without images, after COLMAP's `SynthesizeDataset`:
//! random 3D points, cameras around them, projections with Gaussian pixel noise, and putative matches with a
//! chosen fraction of outliers.

use nalgebra::{Point2, Vector3};

use super::camera_path::{jitter, look_at};
use crate::camera::{Camera, PinholeCamera};
use crate::ids::ViewId;
use crate::matches::{Match, PairMatches};
use crate::reconstruction::{Observation, Point3D, Reconstruction, TrackElement, View};
use crate::rng::Rng;

/// Options of a point-level scene.
#[derive(Clone, Copy, Debug)]
pub struct PointSceneOptions {
    /// Number of 3D points (default 500), uniform in a cube of side 2 around the origin.
    pub num_points: usize,
    /// Extent of the points along y, the axis towards the middle of the arc, as a fraction of the cube's
    /// (default 1; 0 puts every point on the plane y = 0, facing the cameras).
    pub depth_extent: f64,
    /// Number of views (default 10) on an arc of radius 5 looking at the origin.
    pub num_views: usize,
    /// Arc spanned by the cameras, degrees (default 60).
    pub arc_deg: f64,
    /// Standard deviation of the keypoint noise, pixels (default 0.5).
    pub noise_px: f64,
    /// Fraction of each pair's putative matches that are wrong (default 0).
    pub outlier_ratio: f64,
    /// Camera model of every view (default pinhole 640x480, f = 525).
    pub camera: Camera,
    /// Seed.
    pub seed: u64,
}

impl Default for PointSceneOptions {
    fn default() -> Self {
        Self {
            num_points: 500,
            depth_extent: 1.0,
            num_views: 10,
            arc_deg: 60.0,
            noise_px: 0.5,
            outlier_ratio: 0.0,
            camera: Camera::Pinhole(PinholeCamera::centered(640, 480, 525.0)),
            seed: 0,
        }
    }
}

/// A point-level scene: ground truth, noisy keypoints and putative matches.
#[derive(Clone, Debug)]
pub struct PointScene {
    /// The true model; its views' observations are the noisy keypoints with their true point ids.
    pub ground_truth: Reconstruction,
    /// Keypoints of each view (view ids 1..=n, index i = view i + 1).
    pub keypoints: Vec<Vec<Point2<f64>>>,
    /// Putative matches of every view pair that shares points (`view1 < view2`).
    pub matches: Vec<PairMatches>,
    /// Per pair, whether each match is a true correspondence.
    pub is_inlier: Vec<Vec<bool>>,
}

/// Generates a point-level scene.
pub fn generate_point_scene(options: &PointSceneOptions) -> PointScene {
    let mut rng = Rng::new(options.seed);
    let camera = options.camera;
    let mut gt = Reconstruction::default();
    gt.cameras.insert(1, camera);
    let positions: Vec<Vector3<f64>> = (0..options.num_points)
        .map(|_| {
            Vector3::new(
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0) * options.depth_extent,
                rng.range(-1.0, 1.0),
            )
        })
        .collect();
    let n = options.num_views;
    let mut keypoints = Vec::with_capacity(n);
    // For each view: point index -> keypoint index.
    let mut kp_of_point: Vec<Vec<Option<u32>>> = Vec::with_capacity(n);
    for v in 0..n {
        let t = if n > 1 {
            v as f64 / (n - 1) as f64 - 0.5
        } else {
            0.0
        };
        let a = (options.arc_deg * t).to_radians();
        let eye = Vector3::new(5.0 * a.sin(), -5.0 * a.cos(), rng.range(-0.5, 0.5));
        let pose = jitter(&look_at(eye, Vector3::zeros(), Vector3::z()), 2.0, &mut rng);
        let mut obs: Vec<(usize, Point2<f64>)> = Vec::new();
        for (pi, p) in positions.iter().enumerate() {
            if let Some(px) = camera.project(&pose.transform_vector_point(p)) {
                let noisy = Point2::new(
                    px.x + options.noise_px * rng.normal(),
                    px.y + options.noise_px * rng.normal(),
                );
                if camera.contains(&noisy) {
                    obs.push((pi, noisy));
                }
            }
        }
        // Shuffle so keypoint order says nothing about correspondence.
        let order = rng.sample_indices(obs.len(), obs.len());
        let mut map = vec![None; positions.len()];
        let mut kps = Vec::with_capacity(obs.len());
        let mut observations = Vec::with_capacity(obs.len());
        for (k, &o) in order.iter().enumerate() {
            let (pi, xy) = obs[o];
            map[pi] = Some(k as u32);
            kps.push(xy);
            observations.push(Observation {
                xy,
                point_id: Some(pi as u64 + 1),
            });
        }
        gt.views.insert(
            v as ViewId + 1,
            View {
                name: format!("view_{v:04}.png"),
                camera_id: 1,
                cam_from_world: Some(pose),
                observations,
            },
        );
        keypoints.push(kps);
        kp_of_point.push(map);
    }
    for (pi, p) in positions.iter().enumerate() {
        let track: Vec<TrackElement> = (0..n)
            .filter_map(|v| {
                kp_of_point[v][pi].map(|k| TrackElement {
                    view_id: v as ViewId + 1,
                    observation_idx: k,
                })
            })
            .collect();
        if !track.is_empty() {
            gt.points.insert(
                pi as u64 + 1,
                Point3D {
                    position: *p,
                    color: [128, 128, 128],
                    error_px: options.noise_px,
                    track,
                },
            );
        }
    }
    let mut matches = Vec::new();
    let mut is_inlier = Vec::new();
    let ratio = options.outlier_ratio.clamp(0.0, 0.95);
    for a in 0..n {
        for b in a + 1..n {
            let mut m: Vec<(Match, bool)> = (0..positions.len())
                .filter_map(|pi| match (kp_of_point[a][pi], kp_of_point[b][pi]) {
                    (Some(i), Some(j)) => Some((Match { idx1: i, idx2: j }, true)),
                    _ => None,
                })
                .collect();
            if m.is_empty() {
                continue;
            }
            let n_out = (ratio / (1.0 - ratio) * m.len() as f64).round() as usize;
            let (na, nb) = (keypoints[a].len(), keypoints[b].len());
            let mut added = 0;
            let mut tries = 0;
            while added < n_out && tries < n_out * 20 {
                tries += 1;
                let (i, j) = (rng.below(na) as u32, rng.below(nb) as u32);
                let true_match = positions
                    .iter()
                    .enumerate()
                    .any(|(pi, _)| kp_of_point[a][pi] == Some(i) && kp_of_point[b][pi] == Some(j));
                if !true_match {
                    m.push((Match { idx1: i, idx2: j }, false));
                    added += 1;
                }
            }
            let order = rng.sample_indices(m.len(), m.len());
            let shuffled: Vec<(Match, bool)> = order.into_iter().map(|k| m[k]).collect();
            matches.push(PairMatches {
                view1: a as ViewId + 1,
                view2: b as ViewId + 1,
                matches: shuffled.iter().map(|x| x.0).collect(),
            });
            is_inlier.push(shuffled.iter().map(|x| x.1).collect());
        }
    }
    PointScene {
        ground_truth: gt,
        keypoints,
        matches,
        is_inlier,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_and_outlier_ratio_are_as_asked() {
        let o = PointSceneOptions {
            num_views: 4,
            outlier_ratio: 0.3,
            noise_px: 0.5,
            ..Default::default()
        };
        let s = generate_point_scene(&o);
        assert_eq!(s.keypoints.len(), 4);
        let rmse = s.ground_truth.reprojection_rmse_px().unwrap();
        // Two axes of 0.5 px noise give an RMS distance of about 0.71 px.
        assert!((rmse - 0.5 * 2f64.sqrt()).abs() < 0.08, "{rmse}");
        let inl: usize = s.is_inlier.iter().flatten().filter(|&&b| b).count();
        let all: usize = s.is_inlier.iter().map(Vec::len).sum();
        let out = 1.0 - inl as f64 / all as f64;
        assert!((out - 0.3).abs() < 0.02, "{out}");
        // The same seed gives the same scene.
        let again = generate_point_scene(&o);
        assert_eq!(again.matches, s.matches);
    }
}
