//! Incremental mapper, after COLMAP (Schönberger and Frahm, "Structure-from-Motion Revisited", CVPR 2016,
//! §4.2-4.5): feature tracks from the verified matches; an initial pair with many inliers and enough
//! parallax; then, one image at a time, P3P-RANSAC registration against the triangulated points (of the
//! best-connected candidates, the pose with the largest inlier ratio first, so that a view whose
//! correspondences are dominated by repeated texture waits for more of the scene), triangulation
//! of the new view's tracks, local bundle adjustment around it, and global bundle adjustment with
//! retriangulation whenever the model has grown by a fixed ratio. Observations with a large reprojection error
//! and points with too small a triangulation angle are filtered after every adjustment. Views that cannot be
//! registered are reported.

use std::collections::{BTreeMap, HashMap, HashSet};

use nalgebra::{Point2, Vector3};
use rayon::prelude::*;
use sfm_core::{
    Camera, CameraId, Observation, PairMatches, Point3D, PointId, Reconstruction, Rigid3,
    TrackElement, View, ViewId,
};

use crate::bundle_adjustment::{
    bundle_adjust, BaObservation, BundleConfig, BundleOptions, BundleProblem, IntrinsicsRefinement,
};
use crate::essential::EssentialSolver;
use crate::pnp::AbsolutePoseEstimator;
use crate::ransac::{ransac, RansacOptions};
use crate::relative_pose::estimate_relative_pose;
use crate::tracks::build_tracks;
use crate::triangulation::{is_in_front, triangulate_dlt, triangulation_angle_deg};

/// One image given to the mapper.
#[derive(Clone, Debug, PartialEq)]
pub struct MapperView {
    /// Image file name.
    pub name: String,
    /// Its camera (a key of [`MapperInput::cameras`]).
    pub camera_id: CameraId,
    /// Keypoint positions, pixels.
    pub keypoints: Vec<Point2<f64>>,
    /// Colour of each keypoint (may be empty: points are then grey).
    pub colors: Vec<[u8; 3]>,
}

/// Everything the mapper reads: cameras, views with keypoints, and the verified (inlier) matches of pairs.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MapperInput {
    /// Cameras by id (initial intrinsics).
    pub cameras: BTreeMap<CameraId, Camera>,
    /// Views by id.
    pub views: BTreeMap<ViewId, MapperView>,
    /// Geometrically verified matches per pair.
    pub pairs: Vec<PairMatches>,
}

/// Mapper options (COLMAP's `IncrementalMapperOptions` where they exist).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MapperOptions {
    /// The initial pair needs at least this many well-triangulated points (default 100; halved, then halved
    /// again, when no pair qualifies).
    pub init_min_num_points: usize,
    /// Median triangulation angle the initial pair's points need, degrees (default 4; relaxed with the above).
    pub init_min_tri_angle_deg: f64,
    /// Number of best-connected pairs tried as the initial pair (default 30).
    pub init_num_candidates: usize,
    /// PnP inlier threshold, pixels (default 8).
    pub abs_pose_max_error_px: f64,
    /// PnP needs at least this many inliers (default 30).
    pub abs_pose_min_num_inliers: usize,
    /// ... and at least this fraction of the 2D-3D correspondences (default 0.1; COLMAP 0.25). Views go in
    /// by inlier ratio, so a low ratio only lets in the last ones: on the 12-view orbit the correct poses of
    /// the last three have 13-25 % inliers (their tracks run through repeated texture).
    pub abs_pose_min_inlier_ratio: f64,
    /// Observations reprojecting further than this are removed, pixels (default 4).
    pub max_reproj_error_px: f64,
    /// Points need a triangulation angle of at least this, degrees (default 1.5).
    pub min_tri_angle_deg: f64,
    /// Unregistered views, the best-connected first, whose poses are estimated before each registration;
    /// the one with the largest PnP inlier ratio is added (default 8).
    pub register_num_candidates: usize,
    /// Views in a local bundle adjustment, the new one included (default 6).
    pub local_ba_num_views: usize,
    /// Global bundle adjustment whenever the number of registered views has grown by this ratio (default 1.2).
    pub global_ba_ratio: f64,
    /// Bundle-adjustment solver options (default: stop when an iteration lowers the cost by less than
    /// 1e-4 of it — past that the Huber reweighting only crawls, ~2e-5 per iteration on the room walk, and
    /// the poses no longer move; the local adjustments run at most 15 iterations).
    pub ba: BundleOptions,
    /// Intrinsics refined by the global adjustments (default none: known intrinsics).
    pub refine_intrinsics: IntrinsicsRefinement,
    /// Seed of every RANSAC run.
    pub seed: u64,
    /// Start from this pair instead of the best-scoring one (COLMAP's `init_image_id1/2`; default none).
    pub initial_pair: Option<(ViewId, ViewId)>,
    /// Minimal solver of the initial pair's essential matrix (default eight-point: with the five-point
    /// one the little-textured forward-motion scene of the photoreal tuning half started from a wrong
    /// solution of a near-planar pair and ended 7.8° off, against 0.17°).
    pub essential_solver: EssentialSolver,
}

impl Default for MapperOptions {
    fn default() -> Self {
        Self {
            init_min_num_points: 100,
            init_min_tri_angle_deg: 4.0,
            init_num_candidates: 30,
            abs_pose_max_error_px: 8.0,
            abs_pose_min_num_inliers: 30,
            abs_pose_min_inlier_ratio: 0.1,
            max_reproj_error_px: 4.0,
            min_tri_angle_deg: 1.5,
            register_num_candidates: 8,
            local_ba_num_views: 6,
            global_ba_ratio: 1.2,
            ba: BundleOptions {
                function_tolerance: 1e-4,
                ..BundleOptions::default()
            },
            refine_intrinsics: IntrinsicsRefinement::default(),
            seed: 0,
            initial_pair: None,
            essential_solver: EssentialSolver::EightPoint,
        }
    }
}

/// The mapper's result. Geometric failure (no initial pair) is a report with no registered view.
#[derive(Clone, Debug, PartialEq)]
pub struct SparseReport {
    /// Cameras (refined when asked), every input view (registered ones have a pose; observations are the
    /// keypoints, in order) and the triangulated points with tracks and colours.
    pub reconstruction: Reconstruction,
    /// Views that could not be registered, by id.
    pub unregistered: Vec<ViewId>,
    /// The initial pair.
    pub initial_pair: Option<(ViewId, ViewId)>,
    /// Registered views in the order they were added (the initial pair first).
    pub registration_order: Vec<ViewId>,
    /// Number of global bundle adjustments run.
    pub num_global_ba: usize,
    /// Number of local bundle adjustments run.
    pub num_local_ba: usize,
}

/// A pose found for an unregistered view, not yet added.
struct Registration {
    pose: Rigid3,
    /// (keypoint index, track) per 2D-3D correspondence, and whether each is an inlier.
    correspondences: Vec<(u32, usize)>,
    inliers: Vec<bool>,
    inlier_ratio: f64,
}

#[derive(Clone, Debug)]
struct MapPoint {
    position: Vector3<f64>,
    observed: Vec<TrackElement>,
}

struct Mapper<'a> {
    input: &'a MapperInput,
    options: &'a MapperOptions,
    cameras: BTreeMap<CameraId, Camera>,
    tracks: Vec<Vec<TrackElement>>,
    track_of: HashMap<(ViewId, u32), usize>,
    points: Vec<Option<MapPoint>>,
    poses: BTreeMap<ViewId, Rigid3>,
    order: Vec<ViewId>,
    num_global_ba: usize,
    num_local_ba: usize,
}

/// Runs incremental SfM on `input`. Deterministic for a given `options.seed`.
pub fn reconstruct_sparse(input: &MapperInput, options: &MapperOptions) -> SparseReport {
    let mut m = Mapper::new(input, options);
    let initial_pair = m.initialize();
    if initial_pair.is_some() {
        m.grow();
    }
    m.finish(initial_pair)
}

/// Global adjustments (each followed by retriangulation) of the known-poses mode with the poses free.
const KNOWN_POSE_BA_ROUNDS: usize = 3;

/// Known-poses mode: takes `cam_from_world` for some views, triangulates every track, and — when
/// `refine_poses` — runs three (`KNOWN_POSE_BA_ROUNDS`) global bundle adjustments that also move the poses
/// (first view and scale fixed), each followed by retriangulation.
pub fn triangulate_known_poses(
    input: &MapperInput,
    poses: &BTreeMap<ViewId, Rigid3>,
    refine_poses: bool,
    options: &MapperOptions,
) -> SparseReport {
    let mut m = Mapper::new(input, options);
    for (&v, &pose) in poses {
        if input.views.contains_key(&v) {
            m.poses.insert(v, pose);
            m.order.push(v);
        }
    }
    m.retriangulate();
    let constant = if refine_poses {
        Vec::new()
    } else {
        m.order.clone()
    };
    // With the poses free, tracks rejected at the given poses come back after each adjustment.
    let rounds = if refine_poses {
        KNOWN_POSE_BA_ROUNDS
    } else {
        1
    };
    for _ in 0..rounds {
        m.adjust(
            &m.order.clone(),
            &constant,
            options.refine_intrinsics,
            options.ba,
        );
        m.num_global_ba += 1;
        m.retriangulate();
    }
    m.finish(None)
}

impl<'a> Mapper<'a> {
    fn new(input: &'a MapperInput, options: &'a MapperOptions) -> Self {
        let valid: Vec<PairMatches> = input
            .pairs
            .iter()
            .filter(|p| input.views.contains_key(&p.view1) && input.views.contains_key(&p.view2))
            .map(|p| PairMatches {
                view1: p.view1,
                view2: p.view2,
                matches: p
                    .matches
                    .iter()
                    .copied()
                    .filter(|m| {
                        (m.idx1 as usize) < input.views[&p.view1].keypoints.len()
                            && (m.idx2 as usize) < input.views[&p.view2].keypoints.len()
                    })
                    .collect(),
            })
            .collect();
        let tracks = build_tracks(&valid, 2);
        let mut track_of = HashMap::new();
        for (t, track) in tracks.iter().enumerate() {
            for e in track {
                track_of.insert((e.view_id, e.observation_idx), t);
            }
        }
        Self {
            input,
            options,
            cameras: input.cameras.clone(),
            points: vec![None; tracks.len()],
            tracks,
            track_of,
            poses: BTreeMap::new(),
            order: Vec::new(),
            num_global_ba: 0,
            num_local_ba: 0,
        }
    }

    fn camera(&self, view: ViewId) -> Option<&Camera> {
        self.cameras.get(&self.input.views.get(&view)?.camera_id)
    }

    fn keypoint(&self, e: &TrackElement) -> Option<Point2<f64>> {
        self.input
            .views
            .get(&e.view_id)?
            .keypoints
            .get(e.observation_idx as usize)
            .copied()
    }

    fn normalized(&self, e: &TrackElement) -> Option<Point2<f64>> {
        Some(Point2::from(
            self.camera(e.view_id)?.cam_from_img(self.keypoint(e)?),
        ))
    }

    /// Reprojection error of `x` in the element's view, pixels (infinite behind the camera).
    fn error_px(&self, e: &TrackElement, x: &Vector3<f64>) -> f64 {
        let (Some(pose), Some(camera), Some(kp)) = (
            self.poses.get(&e.view_id),
            self.camera(e.view_id),
            self.keypoint(e),
        ) else {
            return f64::INFINITY;
        };
        camera
            .project(&pose.transform_vector_point(x))
            .map_or(f64::INFINITY, |p| (p - kp).norm())
    }

    /// Largest triangulation angle of `x` over (at most the first 20) observing views, degrees.
    fn max_angle_deg(&self, elements: &[TrackElement], x: &Vector3<f64>) -> f64 {
        let centers: Vec<Vector3<f64>> = elements
            .iter()
            .take(20)
            .filter_map(|e| self.poses.get(&e.view_id).map(Rigid3::camera_center))
            .collect();
        let mut best = 0.0f64;
        for (i, a) in centers.iter().enumerate() {
            for b in &centers[..i] {
                best = best.max(triangulation_angle_deg(a, b, x));
            }
        }
        best
    }

    fn accept(&self, elements: &[TrackElement], x: &Vector3<f64>) -> bool {
        elements.len() >= 2
            && elements.iter().all(|e| {
                self.poses
                    .get(&e.view_id)
                    .is_some_and(|p| is_in_front(p, x))
                    && self.error_px(e, x) <= self.options.max_reproj_error_px
            })
            && self.max_angle_deg(elements, x) >= self.options.min_tri_angle_deg
    }

    fn dlt(&self, elements: &[TrackElement]) -> Option<Vector3<f64>> {
        let obs: Option<Vec<(Rigid3, Point2<f64>)>> = elements
            .iter()
            .map(|e| Some((*self.poses.get(&e.view_id)?, self.normalized(e)?)))
            .collect();
        triangulate_dlt(&obs?)
    }

    /// Robust triangulation of a track from its registered views: all of them first, else the two-view
    /// hypothesis (among the first 20 elements) with the most inliers, refit on those.
    fn triangulate_track(&self, t: usize) -> Option<MapPoint> {
        let registered: Vec<TrackElement> = self.tracks[t]
            .iter()
            .copied()
            .filter(|e| self.poses.contains_key(&e.view_id))
            .collect();
        if registered.len() < 2 {
            return None;
        }
        if let Some(x) = self.dlt(&registered) {
            if self.accept(&registered, &x) {
                return Some(MapPoint {
                    position: x,
                    observed: registered,
                });
            }
        }
        let head = &registered[..registered.len().min(20)];
        let mut best: Option<Vec<TrackElement>> = None;
        for (i, a) in head.iter().enumerate() {
            for b in &head[..i] {
                let Some(x) = self.dlt(&[*a, *b]) else {
                    continue;
                };
                if !self.accept(&[*a, *b], &x) {
                    continue;
                }
                let inliers: Vec<TrackElement> = registered
                    .iter()
                    .copied()
                    .filter(|e| self.error_px(e, &x) <= self.options.max_reproj_error_px)
                    .collect();
                if best.as_ref().is_none_or(|b| inliers.len() > b.len()) {
                    best = Some(inliers);
                }
            }
        }
        let inliers = best?;
        let x = self.dlt(&inliers)?;
        self.accept(&inliers, &x).then_some(MapPoint {
            position: x,
            observed: inliers,
        })
    }

    /// Chooses and reconstructs the initial pair; `None` when no pair qualifies.
    fn initialize(&mut self) -> Option<(ViewId, ViewId)> {
        let mut candidates: Vec<&PairMatches> = self
            .input
            .pairs
            .iter()
            .filter(|p| {
                p.view1 != p.view2
                    && self.camera(p.view1).is_some()
                    && self.camera(p.view2).is_some()
                    && p.matches.len() >= 30
                    && self.options.initial_pair.is_none_or(|(a, b)| {
                        (a, b) == (p.view1, p.view2) || (b, a) == (p.view1, p.view2)
                    })
            })
            .collect();
        candidates.sort_by_key(|p| std::cmp::Reverse(p.matches.len()));
        candidates.truncate(self.options.init_num_candidates);
        let scored: Vec<(usize, f64, Rigid3, &PairMatches)> = candidates
            .par_iter()
            .filter_map(|p| {
                self.score_initial_pair(p)
                    .map(|(n, a, pose)| (n, a, pose, *p))
            })
            .collect();
        for relax in [1.0, 0.5, 0.25] {
            let min_points = (self.options.init_min_num_points as f64 * relax) as usize;
            let min_angle = self.options.init_min_tri_angle_deg * relax;
            let best = scored
                .iter()
                .filter(|(n, a, _, _)| *n >= min_points.max(15) && *a >= min_angle)
                .max_by_key(|(n, _, _, p)| (*n, std::cmp::Reverse((p.view1, p.view2))));
            if let Some((_, _, pose, p)) = best {
                self.poses.insert(p.view1, Rigid3::identity());
                self.poses.insert(p.view2, *pose);
                self.order.extend([p.view1, p.view2]);
                self.retriangulate();
                self.global_adjustment();
                if self.num_points() >= 15 {
                    return Some((p.view1, p.view2));
                }
                self.poses.clear();
                self.order.clear();
                self.points.iter_mut().for_each(|p| *p = None);
            }
        }
        None
    }

    /// Relative pose of a candidate pair with its number of well-triangulated points and their median
    /// triangulation angle.
    fn score_initial_pair(&self, p: &PairMatches) -> Option<(usize, f64, Rigid3)> {
        let e1 = |m: &sfm_core::Match| TrackElement {
            view_id: p.view1,
            observation_idx: m.idx1,
        };
        let e2 = |m: &sfm_core::Match| TrackElement {
            view_id: p.view2,
            observation_idx: m.idx2,
        };
        let (x1, x2): (Vec<Point2<f64>>, Vec<Point2<f64>>) = p
            .matches
            .iter()
            .filter_map(|m| Some((self.normalized(&e1(m))?, self.normalized(&e2(m))?)))
            .unzip();
        let (c1, c2) = (self.camera(p.view1)?, self.camera(p.view2)?);
        let focal = 0.5 * (c1.focal_lengths().0 + c2.focal_lengths().0);
        let (pose, in1, in2) = estimate_relative_pose(
            &x1,
            &x2,
            focal,
            self.options.essential_solver,
            &RansacOptions {
                max_error: self.options.max_reproj_error_px,
                seed: self.options.seed ^ (u64::from(p.view1) << 32 | u64::from(p.view2)),
                ..Default::default()
            },
        )?;
        let identity = Rigid3::identity();
        let mut angles = Vec::new();
        for (a, b) in in1.iter().zip(&in2) {
            let Some(x) = triangulate_dlt(&[(identity, *a), (pose, *b)]) else {
                continue;
            };
            let err = |q: &Rigid3, o: &Point2<f64>| {
                crate::triangulation::reprojection_error(q, o, &x) * focal
            };
            if err(&identity, a) <= self.options.max_reproj_error_px
                && err(&pose, b) <= self.options.max_reproj_error_px
            {
                let angle =
                    triangulation_angle_deg(&identity.camera_center(), &pose.camera_center(), &x);
                if angle >= self.options.min_tri_angle_deg {
                    angles.push(angle);
                }
            }
        }
        if angles.is_empty() {
            return None;
        }
        angles.sort_by(f64::total_cmp);
        Some((angles.len(), angles[angles.len() / 2], pose))
    }

    fn num_points(&self) -> usize {
        self.points.iter().flatten().count()
    }

    /// 2D-3D correspondences of an unregistered view: (keypoint index, track).
    fn correspondences(&self, view: ViewId) -> Vec<(u32, usize)> {
        let Some(v) = self.input.views.get(&view) else {
            return Vec::new();
        };
        (0..v.keypoints.len() as u32)
            .filter_map(|k| {
                let &t = self.track_of.get(&(view, k))?;
                self.points[t].is_some().then_some((k, t))
            })
            .collect()
    }

    fn grow(&mut self) {
        let mut failed_at: HashMap<ViewId, usize> = HashMap::new();
        let mut last_global = self.poses.len();
        loop {
            let registered = self.poses.len();
            let mut candidates: Vec<(usize, ViewId)> = self
                .input
                .views
                .keys()
                .filter(|v| !self.poses.contains_key(v))
                .filter(|v| failed_at.get(v).is_none_or(|&n| n < registered))
                .map(|&v| (self.correspondences(v).len(), v))
                .filter(|(n, _)| *n >= self.options.abs_pose_min_num_inliers)
                .collect();
            candidates.sort_by_key(|&(n, v)| (std::cmp::Reverse(n), v));
            // Of the best-connected candidates, the one whose pose has the largest inlier ratio goes
            // first: a view that repeated texture makes ambiguous waits until more of the scene is known.
            let mut best: Option<(ViewId, Registration)> = None;
            for chunk in candidates.chunks(self.options.register_num_candidates.max(1)) {
                let estimates: Vec<(ViewId, Option<Registration>)> = chunk
                    .par_iter()
                    .map(|&(_, v)| (v, self.estimate_pose(v)))
                    .collect();
                for (v, r) in estimates {
                    match r {
                        None => {
                            failed_at.insert(v, registered);
                        }
                        Some(r) => {
                            if best
                                .as_ref()
                                .is_none_or(|(_, b)| r.inlier_ratio > b.inlier_ratio)
                            {
                                best = Some((v, r));
                            }
                        }
                    }
                }
                if best.is_some() {
                    break;
                }
            }
            let added = best.map(|(v, r)| {
                self.commit_registration(v, r);
                v
            });
            let Some(v) = added else { break };
            self.triangulate_view(v);
            self.local_adjustment(v);
            if self.poses.len() as f64 >= self.options.global_ba_ratio * last_global as f64 {
                self.global_adjustment();
                last_global = self.poses.len();
            }
        }
        if self.poses.len() != last_global {
            self.global_adjustment();
        }
    }

    /// P3P-RANSAC pose of `view` from its 2D-3D correspondences; `None` when it has too few inliers.
    fn estimate_pose(&self, view: ViewId) -> Option<Registration> {
        let camera = self.camera(view).copied()?;
        let corr = self.correspondences(view);
        let mut points = Vec::with_capacity(corr.len());
        let mut observations = Vec::with_capacity(corr.len());
        for &(k, t) in &corr {
            let e = TrackElement {
                view_id: view,
                observation_idx: k,
            };
            if let (Some(p), Some(n)) = (&self.points[t], self.normalized(&e)) {
                points.push(p.position);
                observations.push(n);
            }
        }
        let report = ransac(
            &AbsolutePoseEstimator {
                points: &points,
                observations: &observations,
                pixel_scale: camera.focal_lengths().0,
            },
            &RansacOptions {
                max_error: self.options.abs_pose_max_error_px,
                // A clean 3-point sample at the minimum inlier ratio (0.25) needs ~440 draws.
                max_iterations: 10_000,
                seed: self.options.seed ^ u64::from(view).wrapping_mul(0x9e37_79b9_7f4a_7c15),
                ..Default::default()
            },
        );
        let pose = report.model?;
        let inlier_ratio = report.num_inliers as f64 / points.len().max(1) as f64;
        if report.num_inliers < self.options.abs_pose_min_num_inliers
            || inlier_ratio < self.options.abs_pose_min_inlier_ratio
        {
            return None;
        }
        Some(Registration {
            pose,
            correspondences: corr,
            inliers: report.inliers,
            inlier_ratio,
        })
    }

    /// Sets the pose of `view` and adds its inlier observations to their points.
    fn commit_registration(&mut self, view: ViewId, r: Registration) {
        self.poses.insert(view, r.pose);
        self.order.push(view);
        for ((k, t), inlier) in r.correspondences.into_iter().zip(r.inliers) {
            let e = TrackElement {
                view_id: view,
                observation_idx: k,
            };
            if !inlier {
                continue;
            }
            let ok = self.points[t].as_ref().is_some_and(|p| {
                self.error_px(&e, &p.position) <= self.options.max_reproj_error_px
            });
            if let (true, Some(p)) = (ok, self.points[t].as_mut()) {
                p.observed.push(e);
            }
        }
    }

    /// Triangulates the tracks through `view` that have no point yet.
    fn triangulate_view(&mut self, view: ViewId) {
        let Some(v) = self.input.views.get(&view) else {
            return;
        };
        let todo: Vec<usize> = (0..v.keypoints.len() as u32)
            .filter_map(|k| self.track_of.get(&(view, k)).copied())
            .filter(|&t| self.points[t].is_none())
            .collect();
        let made: Vec<(usize, Option<MapPoint>)> = todo
            .par_iter()
            .map(|&t| (t, self.triangulate_track(t)))
            .collect();
        for (t, p) in made {
            self.points[t] = p;
        }
    }

    /// Triangulates every track without a point, and extends the points' observations to registered views
    /// whose keypoint reprojects within the threshold (COLMAP's track completion).
    fn retriangulate(&mut self) {
        let made: Vec<(usize, Option<MapPoint>)> = (0..self.tracks.len())
            .into_par_iter()
            .map(|t| match &self.points[t] {
                None => (t, self.triangulate_track(t)),
                Some(p) => {
                    let mut q = p.clone();
                    for e in &self.tracks[t] {
                        if self.poses.contains_key(&e.view_id)
                            && !q.observed.contains(e)
                            && self.error_px(e, &q.position) <= self.options.max_reproj_error_px
                        {
                            q.observed.push(*e);
                        }
                    }
                    (t, Some(q))
                }
            })
            .collect();
        for (t, p) in made {
            if p.is_some() {
                self.points[t] = p;
            }
        }
    }

    /// The new view and its best-connected registered neighbours move; the other views observing their
    /// points are held. Falls back to a global adjustment while the model is small.
    fn local_adjustment(&mut self, view: ViewId) {
        let mut shared: HashMap<ViewId, usize> = HashMap::new();
        for p in self.points.iter().flatten() {
            if p.observed.iter().any(|e| e.view_id == view) {
                for e in &p.observed {
                    if e.view_id != view {
                        *shared.entry(e.view_id).or_default() += 1;
                    }
                }
            }
        }
        let mut neighbours: Vec<(usize, ViewId)> =
            shared.into_iter().map(|(v, n)| (n, v)).collect();
        neighbours.sort_by_key(|&(n, v)| (std::cmp::Reverse(n), v));
        let mut local: HashSet<ViewId> = neighbours
            .iter()
            .take(self.options.local_ba_num_views.saturating_sub(1))
            .map(|&(_, v)| v)
            .collect();
        local.insert(view);
        let mut involved: HashSet<ViewId> = HashSet::new();
        for p in self.points.iter().flatten() {
            if p.observed.iter().any(|e| local.contains(&e.view_id)) {
                involved.extend(p.observed.iter().map(|e| e.view_id));
            }
        }
        let constant: Vec<ViewId> = self
            .order
            .iter()
            .copied()
            .filter(|v| involved.contains(v) && !local.contains(v))
            .collect();
        let views: Vec<ViewId> = self
            .order
            .iter()
            .copied()
            .filter(|v| involved.contains(v))
            .collect();
        let ba = BundleOptions {
            max_iterations: self.options.ba.max_iterations.min(15),
            ..self.options.ba
        };
        if constant.len() < 2 {
            self.adjust(
                &self.order.clone(),
                &[],
                IntrinsicsRefinement::default(),
                ba,
            );
        } else {
            self.adjust(&views, &constant, IntrinsicsRefinement::default(), ba);
        }
        self.num_local_ba += 1;
    }

    fn global_adjustment(&mut self) {
        let refine = if self.poses.len() >= 3 {
            self.options.refine_intrinsics
        } else {
            IntrinsicsRefinement::default()
        };
        self.adjust(&self.order.clone(), &[], refine, self.options.ba);
        self.num_global_ba += 1;
        self.retriangulate();
    }

    /// Bundle adjustment of the points observed by `views` (ordered: the first is the gauge when `constant`
    /// is empty), holding the `constant` views; then filters observations and points.
    fn adjust(
        &mut self,
        views: &[ViewId],
        constant: &[ViewId],
        intrinsics: IntrinsicsRefinement,
        ba: BundleOptions,
    ) {
        let view_index: HashMap<ViewId, usize> =
            views.iter().enumerate().map(|(i, &v)| (v, i)).collect();
        let camera_ids: Vec<CameraId> = {
            let mut ids: Vec<CameraId> = views
                .iter()
                .filter_map(|v| self.input.views.get(v).map(|x| x.camera_id))
                .collect();
            ids.sort_unstable();
            ids.dedup();
            ids
        };
        let mut problem = BundleProblem {
            cameras: camera_ids
                .iter()
                .filter_map(|c| self.cameras.get(c).copied())
                .collect(),
            view_cameras: views
                .iter()
                .map(|v| {
                    let c = self.input.views.get(v).map_or(0, |x| x.camera_id);
                    camera_ids.iter().position(|&id| id == c).unwrap_or(0)
                })
                .collect(),
            poses: views
                .iter()
                .map(|v| self.poses.get(v).copied().unwrap_or_default())
                .collect(),
            points: Vec::new(),
            observations: Vec::new(),
            position_priors: Vec::new(),
        };
        if problem.cameras.len() != camera_ids.len() {
            return;
        }
        let mut point_tracks = Vec::new();
        for (t, p) in self.points.iter().enumerate() {
            let Some(p) = p else { continue };
            let moving = p
                .observed
                .iter()
                .any(|e| view_index.contains_key(&e.view_id) && !constant.contains(&e.view_id));
            if !moving {
                continue;
            }
            let pi = problem.points.len();
            for e in &p.observed {
                if let (Some(&vi), Some(xy)) = (view_index.get(&e.view_id), self.keypoint(e)) {
                    problem.observations.push(BaObservation {
                        view: vi,
                        point: pi,
                        xy,
                    });
                }
            }
            problem.points.push(p.position);
            point_tracks.push(t);
        }
        let config = BundleConfig {
            constant_views: constant
                .iter()
                .filter_map(|v| view_index.get(v).copied())
                .collect(),
            constant_points: false,
            intrinsics,
        };
        bundle_adjust(&mut problem, &config, &ba);
        for (v, pose) in views.iter().zip(&problem.poses) {
            self.poses.insert(*v, *pose);
        }
        for (c, camera) in camera_ids.iter().zip(&problem.cameras) {
            self.cameras.insert(*c, *camera);
        }
        for (t, x) in point_tracks.into_iter().zip(problem.points) {
            self.filter_point(t, x);
        }
    }

    /// Sets point `t` to `x`, dropping observations that reproject badly; removes the point if fewer than
    /// two remain or the triangulation angle became too small.
    fn filter_point(&mut self, t: usize, x: Vector3<f64>) {
        let Some(p) = &self.points[t] else { return };
        let observed: Vec<TrackElement> = p
            .observed
            .iter()
            .copied()
            .filter(|e| {
                self.poses
                    .get(&e.view_id)
                    .is_some_and(|q| is_in_front(q, &x))
                    && self.error_px(e, &x) <= self.options.max_reproj_error_px
            })
            .collect();
        let keep = observed.len() >= 2
            && self.max_angle_deg(&observed, &x) >= self.options.min_tri_angle_deg;
        self.points[t] = keep.then_some(MapPoint {
            position: x,
            observed,
        });
    }

    fn finish(self, initial_pair: Option<(ViewId, ViewId)>) -> SparseReport {
        let mut rec = Reconstruction {
            cameras: self.cameras.clone(),
            ..Default::default()
        };
        for (&id, v) in &self.input.views {
            rec.views.insert(
                id,
                View {
                    name: v.name.clone(),
                    camera_id: v.camera_id,
                    cam_from_world: self.poses.get(&id).copied(),
                    observations: v
                        .keypoints
                        .iter()
                        .map(|&xy| Observation { xy, point_id: None })
                        .collect(),
                },
            );
        }
        for (next, p) in (1 as PointId..).zip(self.points.iter().flatten()) {
            let mut track = p.observed.clone();
            track.sort_unstable();
            let mut color = [0.0f64; 3];
            let mut err = 0.0;
            for e in &track {
                let c = self
                    .input
                    .views
                    .get(&e.view_id)
                    .and_then(|v| v.colors.get(e.observation_idx as usize))
                    .copied()
                    .unwrap_or([128; 3]);
                for k in 0..3 {
                    color[k] += f64::from(c[k]);
                }
                err += self.error_px(e, &p.position);
                if let Some(o) = rec
                    .views
                    .get_mut(&e.view_id)
                    .and_then(|v| v.observations.get_mut(e.observation_idx as usize))
                {
                    o.point_id = Some(next);
                }
            }
            let n = track.len().max(1) as f64;
            rec.points.insert(
                next,
                Point3D {
                    position: p.position,
                    color: color.map(|c| (c / n).round().clamp(0.0, 255.0) as u8),
                    error_px: err / n,
                    track,
                },
            );
        }
        let unregistered = self
            .input
            .views
            .keys()
            .copied()
            .filter(|v| !self.poses.contains_key(v))
            .collect();
        SparseReport {
            reconstruction: rec,
            unregistered,
            initial_pair,
            registration_order: self.order.clone(),
            num_global_ba: self.num_global_ba,
            num_local_ba: self.num_local_ba,
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::verify::{verify_pair, TwoViewModel, VerifyOptions};
    use sfm_core::alignment::{max, median, pose_errors};
    use sfm_core::rng::Rng;
    use sfm_core::synthetic::points::{generate_point_scene, PointScene, PointSceneOptions};

    /// Mapper input from a point scene: every pair's putative matches verified first.
    pub(crate) fn input_from(scene: &PointScene) -> MapperInput {
        let gt = &scene.ground_truth;
        let mut input = MapperInput {
            cameras: gt.cameras.clone(),
            ..Default::default()
        };
        for (&id, v) in &gt.views {
            input.views.insert(
                id,
                MapperView {
                    name: v.name.clone(),
                    camera_id: v.camera_id,
                    keypoints: scene.keypoints[id as usize - 1].clone(),
                    colors: Vec::new(),
                },
            );
        }
        input.pairs = verified(&input, &scene.matches);
        input
    }

    fn verified(input: &MapperInput, pairs: &[PairMatches]) -> Vec<PairMatches> {
        pairs
            .iter()
            .filter_map(|p| {
                let (v1, v2) = (&input.views[&p.view1], &input.views[&p.view2]);
                let g = verify_pair(
                    &input.cameras[&v1.camera_id],
                    &v1.keypoints,
                    &input.cameras[&v2.camera_id],
                    &v2.keypoints,
                    &p.matches,
                    &VerifyOptions::default(),
                );
                (g.model != TwoViewModel::Degenerate).then_some(PairMatches {
                    view1: p.view1,
                    view2: p.view2,
                    matches: g.inliers,
                })
            })
            .collect()
    }

    fn scene(views: usize, outliers: f64, seed: u64) -> PointScene {
        generate_point_scene(&PointSceneOptions {
            num_views: views,
            num_points: 400,
            noise_px: 0.5,
            outlier_ratio: outliers,
            seed,
            ..Default::default()
        })
    }

    fn check(scene: &PointScene, report: &SparseReport, max_rot_deg: f64, max_trans_deg: f64) {
        let e = pose_errors(&report.reconstruction, &scene.ground_truth);
        assert_eq!(
            e.registration_rate(),
            1.0,
            "unregistered {:?}",
            report.unregistered
        );
        assert!(report.unregistered.is_empty());
        assert!(
            median(&e.rotation_deg) < max_rot_deg,
            "{:?}",
            e.rotation_deg
        );
        assert!(
            median(&e.pair_translation_deg) < max_trans_deg,
            "{:?}",
            e.pair_translation_deg
        );
        assert!(max(&e.pair_rotation_deg) < 5.0 * max_rot_deg);
        let rmse = report
            .reconstruction
            .reprojection_rmse_px()
            .unwrap_or(f64::INFINITY);
        assert!(rmse < 1.0, "rmse {rmse}");
        assert!(report.reconstruction.points.len() > 200);
    }

    #[test]
    fn point_scenes_with_outliers_register_every_view() {
        for outliers in [0.0, 0.3, 0.6] {
            let s = scene(10, outliers, 11);
            let report = reconstruct_sparse(&input_from(&s), &MapperOptions::default());
            check(&s, &report, 0.1, 0.5);
        }
    }

    #[test]
    fn five_seeds_succeed_and_a_seed_is_deterministic() {
        let s = scene(12, 0.3, 21);
        let input = input_from(&s);
        for seed in 0..5 {
            let options = MapperOptions {
                seed,
                ..Default::default()
            };
            let report = reconstruct_sparse(&input, &options);
            check(&s, &report, 0.1, 0.5);
            if seed == 0 {
                assert_eq!(report, reconstruct_sparse(&input, &options));
            }
        }
    }

    #[test]
    fn a_two_image_scene_works() {
        let s = scene(2, 0.2, 31);
        let report = reconstruct_sparse(&input_from(&s), &MapperOptions::default());
        assert_eq!(report.reconstruction.num_registered(), 2);
        let e = pose_errors(&report.reconstruction, &s.ground_truth);
        assert!(
            e.pair_rotation_deg[0] < 0.3 && e.pair_translation_deg[0] < 0.5,
            "{e:?}"
        );
    }

    #[test]
    fn a_given_initial_pair_is_the_one_started_from() {
        let s = scene(6, 0.0, 37);
        let input = input_from(&s);
        let chosen = reconstruct_sparse(&input, &MapperOptions::default()).initial_pair;
        let other = (2, 5);
        assert_ne!(chosen, Some(other));
        let report = reconstruct_sparse(
            &input,
            &MapperOptions {
                initial_pair: Some((5, 2)),
                ..Default::default()
            },
        );
        assert_eq!(report.initial_pair, Some(other));
        assert_eq!(report.registration_order[..2], [2, 5]);
        assert_eq!(report.reconstruction.num_registered(), 6);
    }

    #[test]
    fn an_unrelated_image_is_reported_and_the_rest_registered() {
        let s = scene(8, 0.0, 41);
        let mut input = input_from(&s);
        // View 99 has random keypoints and random matches to three other views.
        let mut rng = Rng::new(5);
        let kps: Vec<Point2<f64>> = (0..400)
            .map(|_| Point2::new(rng.range(0.0, 640.0), rng.range(0.0, 480.0)))
            .collect();
        input.views.insert(
            99,
            MapperView {
                name: "unrelated.png".into(),
                camera_id: 1,
                keypoints: kps,
                colors: Vec::new(),
            },
        );
        let random: Vec<PairMatches> = (1..=3)
            .map(|v| PairMatches {
                view1: v,
                view2: 99,
                matches: (0..200)
                    .map(|_| sfm_core::Match {
                        idx1: rng.below(input.views[&v].keypoints.len()) as u32,
                        idx2: rng.below(400) as u32,
                    })
                    .collect(),
            })
            .collect();
        let extra = verified(&input, &random);
        input.pairs.extend(extra);
        let report = reconstruct_sparse(&input, &MapperOptions::default());
        assert_eq!(report.unregistered, vec![99]);
        assert_eq!(report.reconstruction.num_registered(), 8);
        // Even if random matches had survived verification, PnP must not register the view.
        let mut forced = input.clone();
        forced.pairs.extend(random);
        let report = reconstruct_sparse(&forced, &MapperOptions::default());
        assert_eq!(report.unregistered, vec![99]);
    }

    #[test]
    fn known_poses_are_triangulated_and_optionally_refined() {
        let s = scene(6, 0.0, 51);
        let input = input_from(&s);
        let truth: BTreeMap<ViewId, Rigid3> = s
            .ground_truth
            .views
            .iter()
            .filter_map(|(&id, v)| v.cam_from_world.map(|p| (id, p)))
            .collect();
        let report = triangulate_known_poses(&input, &truth, false, &MapperOptions::default());
        for (id, v) in &report.reconstruction.views {
            assert_eq!(v.cam_from_world, truth.get(id).copied(), "poses held");
        }
        assert!(report.reconstruction.points.len() > 300);
        assert!(report.reconstruction.reprojection_rmse_px().unwrap() < 1.0);
        // Refining from perturbed poses brings them back near the truth.
        let mut rng = Rng::new(9);
        let noisy: BTreeMap<ViewId, Rigid3> = truth
            .iter()
            .map(|(&id, p)| {
                let d = nalgebra::Vector6::from_fn(|_, _| 0.002 * rng.normal());
                (id, if id == 1 { *p } else { Rigid3::exp(&d) * *p })
            })
            .collect();
        let report = triangulate_known_poses(&input, &noisy, true, &MapperOptions::default());
        let e = pose_errors(&report.reconstruction, &s.ground_truth);
        assert!(max(&e.pair_rotation_deg) < 0.1, "{e:?}");
    }
}
