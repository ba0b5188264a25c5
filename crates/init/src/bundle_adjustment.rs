//! Bundle adjustment: Levenberg-Marquardt over camera poses, 3D points and (optionally) shared intrinsics,
//! minimising the reprojection error under a Huber loss (Triggs et al., "Bundle Adjustment — A Modern
//! Synthesis", 2000), with analytic Jacobians and the Schur complement onto the camera parameters (the reduced
//! camera system). The reduced system is solved with faer: a dense Cholesky for small problems, a sparse
//! Cholesky for large ones, whose symbolic factorisation is computed once per call and reused by every
//! iteration (the sparsity pattern — which cameras share points — does not change while LM runs).
//!
//! Parametrisation: `cam_from_world = (exp(w) R, t + dt)`, so a translation coordinate can be held fixed. The
//! gauge is fixed the way COLMAP does it: the first view's pose is constant and, when no other pose is held, one
//! translation coordinate of the second view is too (which fixes the scale).

use std::collections::HashMap;

use faer::prelude::*;
use faer::sparse::linalg::solvers::{Llt as SparseLlt, SymbolicLlt};
use faer::sparse::{Pair, SparseColMat, SymbolicSparseColMat};
use faer::{Mat, Side};
use nalgebra::{
    Matrix2x3, Matrix2x6, Matrix3, Matrix3x6, Matrix6, Point2, SMatrix, UnitQuaternion, Vector2,
    Vector3, Vector6,
};
use rayon::prelude::*;
use sfm_core::{Camera, Rigid3};

use crate::position_prior::PositionPrior;

/// One observation: view `view` sees point `point` at pixel `xy`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BaObservation {
    /// Index into the problem's views.
    pub view: usize,
    /// Index into the problem's points.
    pub point: usize,
    /// Observed pixel.
    pub xy: Point2<f64>,
}

/// Solver options.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BundleOptions {
    /// Maximum LM iterations (default 50).
    pub max_iterations: usize,
    /// Huber threshold on the reprojection error, pixels (default 1).
    pub huber_px: f64,
    /// Stop when the relative cost decrease falls below this (default 1e-10).
    pub function_tolerance: f64,
    /// Reduced systems with at least this many free camera parameters use the sparse Cholesky (default 60,
    /// about 10 cameras; `examples/bench_ba` measures the sparse solver faster from 20 cameras up).
    pub sparse_min_params: usize,
}

impl Default for BundleOptions {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            huber_px: 1.0,
            function_tolerance: 1e-10,
            sparse_min_params: 60,
        }
    }
}

/// Which intrinsics BA refines (all shared by the views of one camera). COLMAP's defaults when refining:
/// focal length and distortion, not the principal point (poorly constrained).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct IntrinsicsRefinement {
    /// Focal length (PINHOLE: fx, with fy following at the same aspect ratio).
    pub focal_length: bool,
    /// Principal point.
    pub principal_point: bool,
    /// Radial distortion `k1` (SIMPLE_RADIAL).
    pub distortion: bool,
}

impl IntrinsicsRefinement {
    /// Focal length and distortion, as COLMAP refines them.
    pub fn focal_and_distortion() -> Self {
        Self {
            focal_length: true,
            principal_point: false,
            distortion: true,
        }
    }

    fn any(&self) -> bool {
        self.focal_length || self.principal_point || self.distortion
    }

    /// Indices into `Camera::params()` that are free, at most [`MAX_FREE_INTRINSICS`]: the focal length,
    /// then the distortion coefficients, then the principal point while there is room (OPENCV and
    /// OPENCV_FISHEYE, with four coefficients, refine theirs with the focal length but not the principal
    /// point).
    fn free_params(&self, camera: &Camera) -> Vec<usize> {
        let mut free = Vec::new();
        match camera {
            Camera::Pinhole(_) => {
                // One focal length, the aspect ratio fy / fx held: a free aspect ratio is barely
                // constrained and drifts (1.7 % on a 16-view orbit from the 1.2 x width prior).
                if self.focal_length {
                    free.push(0);
                }
                if self.principal_point {
                    free.extend([2, 3]);
                }
            }
            Camera::SimpleRadial(_) => {
                if self.focal_length {
                    free.push(0);
                }
                if self.principal_point {
                    free.extend([1, 2]);
                }
                if self.distortion {
                    free.push(3);
                }
            }
            Camera::Lens(c) => {
                // COLMAP's parameter order: f (or fx, fy), cx, cy, then the coefficients.
                let pp = if c.model.single_focal() { 1 } else { 2 };
                if self.focal_length {
                    free.push(0);
                }
                if self.distortion {
                    free.extend(pp + 2..camera.params().len());
                }
                if self.principal_point && free.len() + 2 <= MAX_FREE_INTRINSICS {
                    free.extend([pp, pp + 1]);
                }
            }
        }
        free
    }
}

/// The most intrinsics of one camera that bundle adjustment refines (its column blocks are 6 wide, as a
/// pose's).
const MAX_FREE_INTRINSICS: usize = 6;

/// The most parameters a supported camera model has (OPENCV, OPENCV_FISHEYE).
const MAX_CAMERA_PARAMS: usize = 8;

/// Jacobian of a projection with respect to the camera's parameters, in `Camera::params()` order.
type IntrinsicsJacobian = SMatrix<f64, 2, MAX_CAMERA_PARAMS>;

/// What may move.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BundleConfig {
    /// Views whose pose is held constant (default: the first, plus one translation coordinate of the second).
    pub constant_views: Vec<usize>,
    /// Hold every point fixed (pose-only refinement).
    pub constant_points: bool,
    /// Intrinsics to refine (default: none, intrinsics constant).
    pub intrinsics: IntrinsicsRefinement,
}

/// The outcome: costs and iterations (the problem is updated in place).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BundleReport {
    /// Root-mean-square reprojection error before, pixels.
    pub initial_rmse_px: f64,
    /// After.
    pub final_rmse_px: f64,
    /// LM iterations run.
    pub iterations: usize,
    /// Whether the sparse solver was used.
    pub sparse: bool,
}

/// Cameras, poses, points and observations.
#[derive(Clone, Debug)]
pub struct BundleProblem {
    /// Distinct cameras (intrinsics), shared by views.
    pub cameras: Vec<Camera>,
    /// Index into `cameras` of each view.
    pub view_cameras: Vec<usize>,
    /// `cam_from_world` of each view.
    pub poses: Vec<Rigid3>,
    /// 3D points, world frame.
    pub points: Vec<Vector3<f64>>,
    /// Observations.
    pub observations: Vec<BaObservation>,
    /// Camera-centre priors (GPS); with any, and no constant view asked for, they fix the gauge (three
    /// or more, not on one line, are needed for that).
    pub position_priors: Vec<PositionPrior>,
}

/// Projection of a camera-frame point with its Jacobians with respect to the point (2x3) and to the
/// camera's parameters in `Camera::params()` order (2x8; for models with fx and fy, column 0 moves fy
/// with fx at their aspect ratio, see `free_params`).
fn project_with_jacobians(
    camera: &Camera,
    pc: &Vector3<f64>,
) -> Option<(Vector2<f64>, Matrix2x3<f64>, IntrinsicsJacobian)> {
    if pc.z <= 1e-9 {
        return None;
    }
    let iz = 1.0 / pc.z;
    let n = Vector2::new(pc.x * iz, pc.y * iz);
    let jn = Matrix2x3::new(iz, 0.0, -pc.x * iz * iz, 0.0, iz, -pc.y * iz * iz);
    match camera {
        Camera::Pinhole(c) => {
            let px = Vector2::new(c.fx * n.x + c.cx, c.fy * n.y + c.cy);
            let j = Matrix2x3::from_rows(&[jn.row(0) * c.fx, jn.row(1) * c.fy]);
            // Column 0: fx with fy = fx * (fy / fx) following it (see `free_params`); column 1 unused.
            let aspect = c.fy / c.fx;
            let mut ji = IntrinsicsJacobian::zeros();
            ji.fixed_view_mut::<2, 4>(0, 0)
                .copy_from(&nalgebra::Matrix2x4::new(
                    n.x,
                    0.0,
                    1.0,
                    0.0,
                    aspect * n.y,
                    0.0,
                    0.0,
                    1.0,
                ));
            Some((px, j, ji))
        }
        Camera::SimpleRadial(c) => {
            let r2 = n.norm_squared();
            let d = 1.0 + c.k1 * r2;
            let px = Vector2::new(c.f * n.x * d + c.cx, c.f * n.y * d + c.cy);
            let jd = nalgebra::Matrix2::identity() * d + n * n.transpose() * (2.0 * c.k1);
            let mut ji = IntrinsicsJacobian::zeros();
            ji.fixed_view_mut::<2, 4>(0, 0)
                .copy_from(&nalgebra::Matrix2x4::new(
                    n.x * d,
                    1.0,
                    0.0,
                    c.f * n.x * r2,
                    n.y * d,
                    0.0,
                    1.0,
                    c.f * n.y * r2,
                ));
            Some((px, jd * jn * c.f, ji))
        }
        Camera::Lens(c) => lens_projection_with_jacobians(camera, c, &n, &jn),
    }
}

/// [`project_with_jacobians`] for the further lens models: the distortion's Jacobian by central
/// differences in normalised coordinates, the intrinsics' analytically from it.
fn lens_projection_with_jacobians(
    camera: &Camera,
    c: &sfm_core::LensCamera,
    n: &Vector2<f64>,
    jn: &Matrix2x3<f64>,
) -> Option<(Vector2<f64>, Matrix2x3<f64>, IntrinsicsJacobian)> {
    let d = c.model.distort(*n);
    let px = Vector2::new(c.fx * d.x + c.cx, c.fy * d.y + c.cy);
    let h = 1e-6;
    let dx = (c.model.distort(n + Vector2::new(h, 0.0))
        - c.model.distort(n - Vector2::new(h, 0.0)))
        / (2.0 * h);
    let dy = (c.model.distort(n + Vector2::new(0.0, h))
        - c.model.distort(n - Vector2::new(0.0, h)))
        / (2.0 * h);
    let jd = nalgebra::Matrix2::from_columns(&[dx, dy]);
    let f = nalgebra::Matrix2::new(c.fx, 0.0, 0.0, c.fy);
    let mut ji = IntrinsicsJacobian::zeros();
    // The focal length (fy following fx at their ratio), the principal point.
    ji[(0, 0)] = d.x;
    ji[(1, 0)] = d.y * c.fy / c.fx;
    let pp = if c.model.single_focal() { 1 } else { 2 };
    ji[(0, pp)] = 1.0;
    ji[(1, pp + 1)] = 1.0;
    // The coefficients, by central differences of the whole projection.
    let params = camera.params();
    let (w, hgt) = camera.size();
    for k in pp + 2..params.len() {
        let step = 1e-7;
        let at = |delta: f64| {
            let mut p = params.clone();
            p[k] += delta;
            Camera::from_colmap(camera.model_name(), w, hgt, &p)
                .ok()
                .map(|cam| cam.img_from_cam(*n).coords)
        };
        let (Some(plus), Some(minus)) = (at(step), at(-step)) else {
            return None;
        };
        ji.set_column(k, &((plus - minus) / (2.0 * step)));
    }
    Some((px, f * jd * jn, ji))
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

impl BundleProblem {
    /// A problem where every view has its own camera (`view_cameras[i] = i`).
    pub fn with_camera_per_view(
        cameras: Vec<Camera>,
        poses: Vec<Rigid3>,
        points: Vec<Vector3<f64>>,
        observations: Vec<BaObservation>,
    ) -> Self {
        Self {
            view_cameras: (0..cameras.len()).collect(),
            cameras,
            poses,
            points,
            observations,
            position_priors: Vec::new(),
        }
    }

    fn camera_of(&self, view: usize) -> &Camera {
        &self.cameras[self.view_cameras[view]]
    }

    fn residual(&self, o: &BaObservation) -> Option<Vector2<f64>> {
        let pc = self.poses[o.view].transform_vector_point(&self.points[o.point]);
        let px = self.camera_of(o.view).project(&pc)?;
        Some(Vector2::new(px.x - o.xy.x, px.y - o.xy.y))
    }

    /// Root-mean-square reprojection error, pixels (observations behind a camera count as 100 px).
    pub fn rmse_px(&self) -> f64 {
        if self.observations.is_empty() {
            return 0.0;
        }
        let s: f64 = self
            .observations
            .iter()
            .map(|o| self.residual(o).map_or(1e4, |r| r.norm_squared()))
            .sum();
        (s / self.observations.len() as f64).sqrt()
    }

    fn robust_cost(&self, huber: f64) -> f64 {
        // Fixed chunks summed in order: the same cost whatever the thread scheduling, so runs are
        // reproducible bit for bit.
        let partial: Vec<f64> = self
            .observations
            .par_chunks(1024)
            .map(|chunk| {
                chunk
                    .iter()
                    .map(|o| {
                        let e = self.residual(o).map_or(100.0, |r| r.norm());
                        if e <= huber {
                            e * e
                        } else {
                            2.0 * huber * e - huber * huber
                        }
                    })
                    .sum::<f64>()
            })
            .collect();
        let priors: f64 = self
            .position_priors
            .iter()
            .map(|p| p.cost(&self.poses[p.view]))
            .sum();
        partial.iter().sum::<f64>() + priors
    }

    fn is_consistent(&self) -> bool {
        self.view_cameras.len() == self.poses.len()
            && self.view_cameras.iter().all(|&c| c < self.cameras.len())
            && self
                .observations
                .iter()
                .all(|o| o.view < self.poses.len() && o.point < self.points.len())
            && self
                .position_priors
                .iter()
                .all(|p| p.view < self.poses.len() && p.std_m > 0.0 && p.std_m.is_finite())
    }
}

/// A group of camera-side parameters: the 6 pose parameters of a view, or the intrinsics of a camera.
/// `free` lists the group's free local parameters; `first` is the global index of the first of them.
struct Group {
    first: usize,
    free: Vec<usize>,
}

/// Of a camera's group, which entry of `Camera::params()` each of its columns moves.
type CameraColumns = Vec<usize>;

/// FxHash-style hasher for the block map (keys are small integer pairs; SipHash would dominate the Schur
/// loop's lookups).
#[derive(Default, Clone, Copy)]
struct PairHasher(u64);

impl std::hash::Hasher for PairHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(u64::from(b));
        }
    }
    fn write_u64(&mut self, i: u64) {
        self.0 = (self.0.rotate_left(5) ^ i).wrapping_mul(0x517c_c1b7_2722_0a95);
    }
    fn write_usize(&mut self, i: usize) {
        self.write_u64(i as u64);
    }
}

type BlockMap = HashMap<(usize, usize), usize, std::hash::BuildHasherDefault<PairHasher>>;

/// The reduced camera system stored as 6x6 blocks (row group >= column group), with the scalar pattern of
/// its lower triangle built once.
struct ReducedSystem {
    n: usize,
    block_of: BlockMap,
    values: Vec<f64>,
    /// Scalar entries of the lower triangle: (row, col, index into `values`).
    entries: Vec<(usize, usize, usize)>,
    /// Index into `values` of each scalar diagonal entry.
    diagonal: Vec<usize>,
    sparse: Option<(
        SymbolicSparseColMat<usize>,
        faer::sparse::Argsort<usize>,
        SymbolicLlt<usize>,
    )>,
}

impl ReducedSystem {
    fn new(
        groups: &[Group],
        pairs: impl Iterator<Item = (usize, usize)>,
        sparse: bool,
    ) -> Option<Self> {
        let n = groups.iter().map(|g| g.free.len()).sum();
        let mut block_of = BlockMap::default();
        for (a, b) in pairs {
            let key = (a.max(b), a.min(b));
            let next = block_of.len();
            block_of.entry(key).or_insert(next);
        }
        let mut entries = Vec::new();
        let mut diagonal = vec![0; n];
        for (&(a, b), &k) in &block_of {
            for (ii, &i) in groups[a].free.iter().enumerate() {
                for (jj, &j) in groups[b].free.iter().enumerate() {
                    let (row, col) = (groups[a].first + ii, groups[b].first + jj);
                    if row >= col {
                        entries.push((row, col, 36 * k + 6 * i + j));
                    }
                    if row == col {
                        diagonal[row] = 36 * k + 6 * i + j;
                    }
                }
            }
        }
        entries.sort_unstable_by_key(|&(r, c, _)| (c, r));
        let sparse = if sparse {
            let idx: Vec<Pair<usize, usize>> = entries
                .iter()
                .map(|&(row, col, _)| Pair { row, col })
                .collect();
            let (symbolic, argsort) =
                SymbolicSparseColMat::try_new_from_indices(n, n, &idx).ok()?;
            let llt = SymbolicLlt::try_new(symbolic.as_ref(), Side::Lower).ok()?;
            Some((symbolic, argsort, llt))
        } else {
            None
        };
        Some(Self {
            n,
            values: vec![0.0; 36 * block_of.len()],
            block_of,
            entries,
            diagonal,
            sparse,
        })
    }

    /// Adds `m` to block (a, b); blocks with a < b are stored transposed.
    fn add(&mut self, a: usize, b: usize, m: &Matrix6<f64>, sign: f64) {
        add_block(&self.block_of, &mut self.values, a, b, m, sign);
    }
}

/// Adds `sign * m` to block (a, b) of `values` laid out per `block_of` (a < b stored transposed).
fn add_block(
    block_of: &BlockMap,
    values: &mut [f64],
    a: usize,
    b: usize,
    m: &Matrix6<f64>,
    sign: f64,
) {
    {
        let Some(&k) = block_of.get(&(a.max(b), a.min(b))) else {
            return;
        };
        let dst = &mut values[36 * k..36 * k + 36];
        for i in 0..6 {
            for j in 0..6 {
                let v = if a >= b { m[(i, j)] } else { m[(j, i)] };
                dst[6 * i + j] += sign * v;
            }
        }
    }
}

impl ReducedSystem {
    /// Solves `S x = b` in place; `None` when S is not positive definite.
    fn solve(&self, b: &mut Mat<f64>) -> Option<()> {
        match &self.sparse {
            Some((symbolic, argsort, llt_symbolic)) => {
                let vals: Vec<f64> = self
                    .entries
                    .iter()
                    .map(|&(_, _, k)| self.values[k])
                    .collect();
                let m = SparseColMat::new_from_argsort(symbolic.clone(), argsort, &vals).ok()?;
                let llt =
                    SparseLlt::try_new_with_symbolic(llt_symbolic.clone(), m.as_ref(), Side::Lower)
                        .ok()?;
                llt.solve_in_place(b.as_mut());
            }
            None => {
                let mut s = Mat::<f64>::zeros(self.n, self.n);
                for &(r, c, k) in &self.entries {
                    s[(r, c)] = self.values[k];
                    s[(c, r)] = self.values[k];
                }
                let llt = s.llt(Side::Lower).ok()?;
                llt.solve_in_place(b.as_mut());
            }
        }
        b.col(0).iter().all(|v| v.is_finite()).then_some(())
    }
}

/// One observation's linearisation: camera-side parts (group, 2x6 Jacobian with unused columns zero), the
/// point Jacobian, the residual and the Huber weight.
struct Linearized {
    parts: [(usize, Matrix2x6<f64>); 2],
    num_parts: usize,
    jx: Matrix2x3<f64>,
    r: Vector2<f64>,
    weight: f64,
}

/// Runs bundle adjustment on `problem` in place. An inconsistent problem (indices out of range) is left
/// unchanged and reported with zero iterations.
pub fn bundle_adjust(
    problem: &mut BundleProblem,
    config: &BundleConfig,
    options: &BundleOptions,
) -> BundleReport {
    let np = problem.points.len();
    let initial = problem.rmse_px();
    let unchanged = BundleReport {
        initial_rmse_px: initial,
        final_rmse_px: initial,
        iterations: 0,
        sparse: false,
    };
    if !problem.is_consistent() || problem.observations.is_empty() {
        return unchanged;
    }
    let params = free_parameters(problem, config);
    if params.n == 0 && config.constant_points {
        return unchanged;
    }
    let use_sparse = params.n >= options.sparse_min_params;
    let Some(mut system) = ReducedSystem::new(
        &params.groups,
        block_pairs(problem, config, &params).into_iter(),
        use_sparse,
    ) else {
        return unchanged;
    };
    let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); np];
    for (k, o) in problem.observations.iter().enumerate() {
        by_point[o.point].push(k);
    }

    let mut lambda = 1e-4;
    let mut cost = problem.robust_cost(options.huber_px);
    let mut iterations = 0;
    for _ in 0..options.max_iterations {
        iterations += 1;
        let lin: Vec<Option<Linearized>> = problem
            .observations
            .par_iter()
            .with_min_len(1024)
            .map(|o| linearize(problem, o, &params, config, options.huber_px))
            .collect();
        let normal = normal_equations(problem, &lin, &params, &mut system);
        let reduction = Reduction {
            lin: &lin,
            by_point: &by_point,
            normal: &normal,
            params: &params,
        };
        let base = system.values.clone();
        let mut improved = false;
        for _ in 0..10 {
            system.values.copy_from_slice(&base);
            for &d in &system.diagonal {
                system.values[d] += lambda * base[d].max(1e-9);
            }
            let mut b = Mat::<f64>::from_fn(params.n, 1, |i, _| -normal.grad[i]);
            let v_inv = if config.constant_points {
                vec![Matrix3::<f64>::zeros(); np]
            } else {
                reduction.reduce_points(&mut system, &mut b, lambda)
            };
            if system.solve(&mut b).is_none() {
                lambda *= 10.0;
                continue;
            }
            let candidate = reduction.stepped(problem, &b, &v_inv, config.constant_points);
            let new_cost = candidate
                .as_ref()
                .map_or(f64::INFINITY, |c| c.robust_cost(options.huber_px));
            if let Some(candidate) = candidate.filter(|_| new_cost < cost) {
                let rel = (cost - new_cost) / cost.max(1e-300);
                *problem = candidate;
                cost = new_cost;
                lambda = (lambda * 0.2).max(1e-12);
                improved = rel > options.function_tolerance;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    BundleReport {
        initial_rmse_px: initial,
        final_rmse_px: problem.rmse_px(),
        iterations,
        sparse: use_sparse,
    }
}

/// What bundle adjustment moves: per view its free pose coordinates (3 rotation + 3 translation), per
/// camera its refined intrinsics, as groups of columns of the reduced system.
struct Parameters {
    free_pose: Vec<[bool; 6]>,
    /// Views first (index = view), then cameras (index = number of views + camera).
    groups: Vec<Group>,
    /// Per camera, the parameter each of its group's columns moves (a camera group's `free` is its
    /// columns, 0..k).
    camera_columns: Vec<CameraColumns>,
    /// Columns of the reduced system.
    n: usize,
    refine_intrinsics: bool,
}

/// The free parameters of `problem`: every pose but the constant views' (view 0 by default, with the
/// largest translation coordinate of view 1 held to fix the scale; none when position priors fix the
/// gauge), and the intrinsics `config` refines.
fn free_parameters(problem: &BundleProblem, config: &BundleConfig) -> Parameters {
    let nv = problem.poses.len();
    let mut free_pose = vec![[true; 6]; nv];
    let gauge_from_priors = config.constant_views.is_empty() && !problem.position_priors.is_empty();
    let constants: Vec<usize> = if gauge_from_priors {
        Vec::new()
    } else if config.constant_views.is_empty() {
        vec![0]
    } else {
        config.constant_views.clone()
    };
    for &v in &constants {
        if v < nv {
            free_pose[v] = [false; 6];
        }
    }
    if config.constant_views.is_empty() && !gauge_from_priors && nv > 1 && !config.constant_points {
        // Fix the scale: hold the largest translation coordinate of the second view.
        let t = problem.poses[1].translation;
        let k = (0..3)
            .max_by(|&a, &b| t[a].abs().total_cmp(&t[b].abs()))
            .unwrap_or(0);
        free_pose[1][3 + k] = false;
    }
    let mut groups = Vec::with_capacity(nv + problem.cameras.len());
    let mut first = 0;
    for f in &free_pose {
        let free: Vec<usize> = (0..6).filter(|&k| f[k]).collect();
        groups.push(Group { first, free });
        first += groups[groups.len() - 1].free.len();
    }
    let mut camera_columns = Vec::with_capacity(problem.cameras.len());
    for camera in &problem.cameras {
        let columns = config.intrinsics.free_params(camera);
        groups.push(Group {
            first,
            free: (0..columns.len()).collect(),
        });
        first += columns.len();
        camera_columns.push(columns);
    }
    Parameters {
        free_pose,
        groups,
        camera_columns,
        n: first,
        refine_intrinsics: config.intrinsics.any(),
    }
}

/// The camera-side blocks of the reduced system that can be non-zero: each group with itself, a view
/// with its camera, and every two groups that observe a common point.
fn block_pairs(
    problem: &BundleProblem,
    config: &BundleConfig,
    params: &Parameters,
) -> Vec<(usize, usize)> {
    let (nv, nc, np) = (
        problem.poses.len(),
        problem.cameras.len(),
        problem.points.len(),
    );
    let mut groups_of_point: Vec<Vec<usize>> = vec![Vec::new(); np];
    for o in &problem.observations {
        groups_of_point[o.point].push(o.view);
        if params.refine_intrinsics {
            groups_of_point[o.point].push(nv + problem.view_cameras[o.view]);
        }
    }
    for g in &mut groups_of_point {
        g.sort_unstable();
        g.dedup();
    }
    let nonempty = |g: usize| !params.groups[g].free.is_empty();
    let mut pairs: Vec<(usize, usize)> = (0..nv + nc)
        .filter(|&g| nonempty(g))
        .map(|g| (g, g))
        .collect();
    if params.refine_intrinsics {
        for v in 0..nv {
            pairs.push((v, nv + problem.view_cameras[v]));
        }
    }
    if !config.constant_points {
        for g in &groups_of_point {
            for (i, &a) in g.iter().enumerate() {
                for &b in &g[..i] {
                    pairs.push((a, b));
                }
            }
        }
    }
    pairs
        .into_iter()
        .filter(|&(a, b)| nonempty(a) && nonempty(b))
        .collect()
}

/// The undamped normal equations of one linearisation: the camera-side gradient (the camera-camera blocks
/// go into the system), and per point its 3x3 block and gradient.
struct NormalEquations {
    grad: Vec<f64>,
    v: Vec<Matrix3<f64>>,
    gp: Vec<Vector3<f64>>,
}

/// Fills `system`'s values with the camera-camera blocks of `lin` and returns the rest of the normal
/// equations.
fn normal_equations(
    problem: &BundleProblem,
    lin: &[Option<Linearized>],
    params: &Parameters,
    system: &mut ReducedSystem,
) -> NormalEquations {
    let np = problem.points.len();
    let groups = &params.groups;
    system.values.iter_mut().for_each(|v| *v = 0.0);
    let mut grad = vec![0.0; params.n];
    let mut v = vec![Matrix3::<f64>::zeros(); np];
    let mut gp = vec![Vector3::<f64>::zeros(); np];
    for (o, l) in problem.observations.iter().zip(lin) {
        let Some(l) = l else { continue };
        for (ga, ja) in &l.parts[..l.num_parts] {
            let ga_r = ja.transpose() * l.r * l.weight;
            for (ii, &i) in groups[*ga].free.iter().enumerate() {
                grad[groups[*ga].first + ii] += ga_r[i];
            }
            for (gb, jb) in &l.parts[..l.num_parts] {
                if ga >= gb {
                    system.add(*ga, *gb, &(ja.transpose() * jb * l.weight), 1.0);
                }
            }
        }
        v[o.point] += l.weight * l.jx.transpose() * l.jx;
        gp[o.point] += l.weight * l.jx.transpose() * l.r;
    }
    for prior in &problem.position_priors {
        let g = prior.view;
        let (r, mut j, weight) = prior.linearize(&problem.poses[g]);
        for (k, f) in params.free_pose[g].iter().enumerate() {
            if !f {
                j.column_mut(k).fill(0.0);
            }
        }
        let jr = j.transpose() * r * weight;
        for (ii, &i) in groups[g].free.iter().enumerate() {
            grad[groups[g].first + ii] += jr[i];
        }
        system.add(g, g, &(j.transpose() * j * weight), 1.0);
    }
    NormalEquations { grad, v, gp }
}

/// One linearisation's pieces that the point elimination and the step need.
struct Reduction<'a> {
    lin: &'a [Option<Linearized>],
    by_point: &'a [Vec<usize>],
    normal: &'a NormalEquations,
    params: &'a Parameters,
}

impl Reduction<'_> {
    /// Eliminates the points: adds their Schur complement, with their blocks damped by `lambda`, to
    /// `system` and `b`; returns the damped point blocks' inverses. Points go in fixed chunks, each into
    /// its own copy of the (small) reduced system, the copies summed in chunk order: parallel, and
    /// deterministic whatever the scheduling and thread count.
    fn reduce_points(
        &self,
        system: &mut ReducedSystem,
        b: &mut Mat<f64>,
        lambda: f64,
    ) -> Vec<Matrix3<f64>> {
        let (n, np) = (self.params.n, self.normal.v.len());
        let mut v_inv = vec![Matrix3::<f64>::zeros(); np];
        v_inv
            .par_iter_mut()
            .zip(&self.normal.v)
            .for_each(|(vi, vp)| {
                let mut vp = *vp;
                for k in 0..3 {
                    vp[(k, k)] += lambda * vp[(k, k)].max(1e-9);
                }
                *vi = vp.try_inverse().unwrap_or_else(Matrix3::zeros);
            });
        let nvals = system.values.len();
        let chunk = np
            .div_ceil(4 * rayon::current_num_threads().max(1))
            .max(256);
        let block_of = &system.block_of;
        let parts: Vec<(Vec<f64>, Vec<f64>)> = (0..np.div_ceil(chunk))
            .into_par_iter()
            .map(|c| {
                let (mut dv, mut db) = (vec![0.0; nvals], vec![0.0; n]);
                let points = c * chunk..((c + 1) * chunk).min(np);
                let blocks = v_inv[points.clone()]
                    .iter()
                    .zip(&self.normal.gp[points.clone()]);
                for (observations, (vi, gp)) in self.by_point[points].iter().zip(blocks) {
                    schur_point(
                        block_of,
                        (&mut dv, &mut db),
                        self.lin,
                        observations,
                        (vi, gp),
                        &self.params.groups,
                    );
                }
                (dv, db)
            })
            .collect();
        let (mut dv, mut db) = (vec![0.0; nvals], vec![0.0; n]);
        for (a, bb) in &parts {
            dv.iter_mut().zip(a).for_each(|(x, y)| *x += y);
            db.iter_mut().zip(bb).for_each(|(x, y)| *x += y);
        }
        system.values.iter_mut().zip(&dv).for_each(|(x, y)| *x += y);
        for (i, y) in db.iter().enumerate() {
            b[(i, 0)] += y;
        }
        v_inv
    }

    /// `problem` moved by the camera-side step `b` and the points' back-substitution (unless
    /// `constant_points`); `None` when a camera's updated parameters are not a valid camera.
    fn stepped(
        &self,
        problem: &BundleProblem,
        b: &Mat<f64>,
        v_inv: &[Matrix3<f64>],
        constant_points: bool,
    ) -> Option<BundleProblem> {
        let groups = &self.params.groups;
        let nv = problem.poses.len();
        let mut candidate = problem.clone();
        let step_of = |g: usize| -> Vector6<f64> {
            let mut d = Vector6::zeros();
            for (ii, &i) in groups[g].free.iter().enumerate() {
                d[i] = b[(groups[g].first + ii, 0)];
            }
            d
        };
        let steps: Vec<Vector6<f64>> = (0..groups.len()).map(step_of).collect();
        for (pose, d) in candidate.poses.iter_mut().zip(&steps) {
            let rot =
                UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2])) * pose.rotation;
            *pose = Rigid3::new(rot, pose.translation + Vector3::new(d[3], d[4], d[5]));
        }
        if self.params.refine_intrinsics {
            for (c, camera) in candidate.cameras.iter_mut().enumerate() {
                let mut params = camera.params();
                for (column, &i) in self.params.camera_columns[c].iter().enumerate() {
                    params[i] += steps[nv + c][column];
                }
                // fy follows fx at their ratio where the model has both.
                let separate_fy = match camera {
                    Camera::Pinhole(_) => true,
                    Camera::Lens(l) => !l.model.single_focal(),
                    Camera::SimpleRadial(_) => false,
                };
                if separate_fy && self.params.camera_columns[c].first() == Some(&0) {
                    let (fx, fy) = camera.focal_lengths();
                    params[1] += steps[nv + c][0] * fy / fx;
                }
                let (w, h) = camera.size();
                *camera = Camera::from_colmap(camera.model_name(), w, h, &params).ok()?;
            }
        }
        if !constant_points {
            for (p, point) in candidate.points.iter_mut().enumerate() {
                let mut rhs = -self.normal.gp[p];
                for &k in &self.by_point[p] {
                    if let Some(l) = &self.lin[k] {
                        for (g, j) in &l.parts[..l.num_parts] {
                            rhs -= l.weight * l.jx.transpose() * (j * steps[*g]);
                        }
                    }
                }
                *point += v_inv[p] * rhs;
            }
        }
        Some(candidate)
    }
}

fn linearize(
    problem: &BundleProblem,
    o: &BaObservation,
    params: &Parameters,
    config: &BundleConfig,
    huber_px: f64,
) -> Option<Linearized> {
    let (free_pose, groups) = (&params.free_pose, &params.groups);
    let pose = &problem.poses[o.view];
    let x = problem.points[o.point];
    let rx = pose.rotation * x;
    let pc = rx + pose.translation;
    let cam = problem.view_cameras[o.view];
    let (px, jp, ji) = project_with_jacobians(&problem.cameras[cam], &pc)?;
    let r = Vector2::new(px.x - o.xy.x, px.y - o.xy.y);
    let e = r.norm();
    let weight = if e <= huber_px { 1.0 } else { huber_px / e };
    // d pc / d w = -[R x]x ; d pc / d t = I ; d pc / d X = R.
    let mut jc = Matrix2x6::<f64>::zeros();
    jc.fixed_view_mut::<2, 3>(0, 0)
        .copy_from(&(jp * -skew(&rx)));
    jc.fixed_view_mut::<2, 3>(0, 3).copy_from(&jp);
    for (k, f) in free_pose[o.view].iter().enumerate() {
        if !f {
            jc.column_mut(k).fill(0.0);
        }
    }
    let jx = if config.constant_points {
        Matrix2x3::zeros()
    } else {
        jp * pose.rotation_matrix()
    };
    let g_cam = problem.poses.len() + cam;
    let mut jint = Matrix2x6::<f64>::zeros();
    for (column, &i) in params.camera_columns[cam].iter().enumerate() {
        jint.set_column(column, &ji.column(i));
    }
    let num_parts = if groups[g_cam].free.is_empty() { 1 } else { 2 };
    Some(Linearized {
        parts: [(o.view, jc), (g_cam, jint)],
        num_parts,
        jx,
        r,
        weight,
    })
}

/// Subtracts point `p`'s contribution `W^T V^-1 W` from the reduced system and adds `W^T V^-1 g_p` to the
/// right-hand side.
fn schur_point(
    block_of: &BlockMap,
    (values, b): (&mut [f64], &mut [f64]),
    lin: &[Option<Linearized>],
    obs: &[usize],
    (v_inv, gp): (&Matrix3<f64>, &Vector3<f64>),
    groups: &[Group],
) {
    // W blocks (3x6) of every camera-side part that sees this point.
    let mut w: Vec<(usize, Matrix3x6<f64>)> = Vec::with_capacity(2 * obs.len());
    for &k in obs {
        if let Some(l) = &lin[k] {
            for (g, j) in &l.parts[..l.num_parts] {
                w.push((*g, l.weight * l.jx.transpose() * j));
            }
        }
    }
    for (a, (ga, wa)) in w.iter().enumerate() {
        let wv = wa.transpose() * v_inv;
        let rhs = wv * gp;
        for (ii, &i) in groups[*ga].free.iter().enumerate() {
            b[groups[*ga].first + ii] += rhs[i];
        }
        for (bi, (gb, wb)) in w[..=a].iter().enumerate() {
            let blk = wv * wb;
            if ga == gb && bi != a {
                // Two parts of the same group (two views of one camera): both orders of the pair.
                add_block(block_of, values, *ga, *gb, &(blk + blk.transpose()), -1.0);
            } else {
                add_block(block_of, values, *ga, *gb, &blk, -1.0);
            }
        }
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use sfm_core::rng::Rng;
    use sfm_core::synthetic::points::{generate_point_scene, PointSceneOptions};

    fn problem_from_scene(noise_px: f64, seed: u64) -> (BundleProblem, BundleProblem) {
        problem_with_camera(noise_px, seed, PointSceneOptions::default().camera)
    }

    fn problem_with_camera(
        noise_px: f64,
        seed: u64,
        camera: Camera,
    ) -> (BundleProblem, BundleProblem) {
        let s = generate_point_scene(&PointSceneOptions {
            num_views: 8,
            num_points: 300,
            noise_px,
            seed,
            camera,
            ..Default::default()
        });
        let gt = &s.ground_truth;
        let ids: Vec<u32> = gt.views.keys().copied().collect();
        let pids: Vec<u64> = gt.points.keys().copied().collect();
        let mut obs = Vec::new();
        for (pi, pid) in pids.iter().enumerate() {
            for el in &gt.points[pid].track {
                let vi = ids.iter().position(|&v| v == el.view_id).unwrap();
                obs.push(BaObservation {
                    view: vi,
                    point: pi,
                    xy: gt.views[&el.view_id].observations[el.observation_idx as usize].xy,
                });
            }
        }
        let truth = BundleProblem::with_camera_per_view(
            ids.iter()
                .map(|v| gt.cameras[&gt.views[v].camera_id])
                .collect(),
            ids.iter()
                .map(|v| gt.views[v].cam_from_world.unwrap())
                .collect(),
            pids.iter().map(|p| gt.points[p].position).collect(),
            obs,
        );
        // Perturb every pose but the first, and every point.
        let mut rng = Rng::new(seed + 100);
        let mut noisy = truth.clone();
        for p in noisy.poses.iter_mut().skip(1) {
            let d = Vector6::from_fn(|_, _| 0.01 * rng.normal());
            *p = Rigid3::exp(&d) * *p;
        }
        for x in &mut noisy.points {
            *x += Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.02;
        }
        (truth, noisy)
    }

    #[test]
    fn ba_reduces_a_perturbed_scene_to_the_noise_floor() {
        let (truth, mut noisy) = problem_from_scene(0.5, 3);
        let floor = truth.rmse_px();
        let report = bundle_adjust(
            &mut noisy,
            &BundleConfig::default(),
            &BundleOptions::default(),
        );
        assert!(report.initial_rmse_px > 10.0 * floor, "{report:?}");
        // Least squares fits some of the noise: the optimum is at or just below the noise floor.
        assert!(
            report.final_rmse_px < 1.02 * floor && report.final_rmse_px > 0.8 * floor,
            "{report:?}, floor {floor}"
        );
        // The gauge held the first pose.
        assert_eq!(noisy.poses[0], truth.poses[0]);
    }

    #[test]
    fn pose_only_refinement_with_fixed_points() {
        let (truth, mut noisy) = problem_from_scene(0.0, 4);
        noisy.points = truth.points.clone();
        let config = BundleConfig {
            constant_views: vec![0],
            constant_points: true,
            ..Default::default()
        };
        let r = bundle_adjust(&mut noisy, &config, &BundleOptions::default());
        assert!(r.final_rmse_px < 1e-6, "{r:?}");
        for (a, b) in noisy.poses.iter().zip(&truth.poses) {
            assert!(
                a.rotation_angle_deg_to(b) < 1e-6 && (a.translation - b.translation).norm() < 1e-6
            );
        }
    }

    #[test]
    fn sparse_and_dense_solvers_agree() {
        let (_, noisy) = problem_from_scene(0.5, 5);
        let run = |sparse_min_params| {
            let mut p = noisy.clone();
            let r = bundle_adjust(
                &mut p,
                &BundleConfig::default(),
                &BundleOptions {
                    max_iterations: 5,
                    sparse_min_params,
                    ..Default::default()
                },
            );
            (p, r)
        };
        let (dense, rd) = run(usize::MAX);
        let (sparse, rs) = run(0);
        assert!(!rd.sparse && rs.sparse);
        assert!(
            (rd.final_rmse_px - rs.final_rmse_px).abs() < 1e-9,
            "{rd:?} {rs:?}"
        );
        for (a, b) in dense.poses.iter().zip(&sparse.poses) {
            assert!((a.translation - b.translation).norm() < 1e-8);
            assert!(a.rotation_angle_deg_to(b) < 1e-6);
        }
    }

    #[test]
    fn shared_focal_length_and_distortion_are_recovered() {
        use sfm_core::camera::SimpleRadialCamera;
        let truth_camera = Camera::SimpleRadial(SimpleRadialCamera {
            width: 640,
            height: 480,
            f: 525.0,
            cx: 320.0,
            cy: 240.0,
            k1: -0.08,
        });
        let (truth, noisy) = problem_with_camera(0.3, 6, truth_camera);
        // One camera shared by all views, starting 6 % off in focal length and without distortion.
        let mut start = BundleProblem {
            cameras: vec![Camera::from_colmap(
                "SIMPLE_RADIAL",
                640,
                480,
                &[556.5, 320.0, 240.0, 0.0],
            )
            .unwrap()],
            view_cameras: vec![0; noisy.poses.len()],
            ..noisy
        };
        let floor = truth.rmse_px();
        let config = BundleConfig {
            intrinsics: IntrinsicsRefinement::focal_and_distortion(),
            ..Default::default()
        };
        let r = bundle_adjust(&mut start, &config, &BundleOptions::default());
        let p = start.cameras[0].params();
        assert!((p[0] - 525.0).abs() < 0.01 * 525.0, "f {}", p[0]);
        assert!((p[3] + 0.08).abs() < 0.01, "k1 {}", p[3]);
        assert_eq!((p[1], p[2]), (320.0, 240.0), "principal point held");
        assert!(r.final_rmse_px < 1.02 * floor, "{r:?} floor {floor}");
        // Without intrinsics refinement the wrong focal length leaves a larger error (the points fill only
        // the image centre, so structure absorbs much of it).
        let mut fixed = BundleProblem {
            cameras: vec![Camera::from_colmap(
                "SIMPLE_RADIAL",
                640,
                480,
                &[556.5, 320.0, 240.0, 0.0],
            )
            .unwrap()],
            view_cameras: vec![0; truth.poses.len()],
            ..problem_with_camera(0.3, 6, truth_camera).1
        };
        let rf = bundle_adjust(
            &mut fixed,
            &BundleConfig::default(),
            &BundleOptions::default(),
        );
        assert!(rf.final_rmse_px > 1.05 * r.final_rmse_px, "{rf:?} vs {r:?}");
    }

    #[test]
    fn opencv_and_fisheye_focal_lengths_and_coefficients_are_recovered() {
        for (model, truth_params, start_params) in [
            (
                "OPENCV",
                vec![525.0, 520.0, 320.0, 240.0, -0.12, 0.02, 0.002, -0.001],
                vec![556.5, 551.2, 320.0, 240.0, 0.0, 0.0, 0.0, 0.0],
            ),
            (
                "OPENCV_FISHEYE",
                vec![400.0, 400.0, 320.0, 240.0, 0.04, -0.01, 0.0, 0.0],
                vec![424.0, 424.0, 320.0, 240.0, 0.0, 0.0, 0.0, 0.0],
            ),
            (
                "RADIAL",
                vec![525.0, 320.0, 240.0, -0.1, 0.02],
                vec![556.5, 320.0, 240.0, 0.0, 0.0],
            ),
        ] {
            let truth_camera = Camera::from_colmap(model, 640, 480, &truth_params).unwrap();
            let (truth, noisy) = problem_with_camera(0.3, 6, truth_camera);
            let mut start = BundleProblem {
                cameras: vec![Camera::from_colmap(model, 640, 480, &start_params).unwrap()],
                view_cameras: vec![0; noisy.poses.len()],
                ..noisy
            };
            let floor = truth.rmse_px();
            let config = BundleConfig {
                intrinsics: IntrinsicsRefinement::focal_and_distortion(),
                ..Default::default()
            };
            let r = bundle_adjust(&mut start, &config, &BundleOptions::default());
            let (cam, p) = (start.cameras[0], start.cameras[0].params());
            assert!(
                (p[0] - truth_params[0]).abs() < 0.01 * truth_params[0],
                "{model} f {p:?}"
            );
            if model != "RADIAL" {
                let (fx, fy) = cam.focal_lengths();
                let held = start_params[1] / start_params[0];
                assert!(
                    (fy / fx - held).abs() < 1e-9,
                    "{model}: the aspect ratio is held"
                );
            }
            assert!(
                r.final_rmse_px < 1.05 * floor,
                "{model}: {r:?} floor {floor}"
            );
            // The lens maps the rays the points span as the truth does (the fisheye's four coefficients
            // trade off against each other over that field, so they are compared through it).
            let mut worst = 0.0f64;
            for k in 0..25 {
                let ray = Vector2::new(
                    -0.3 + 0.15 * f64::from(k % 5),
                    -0.2 + 0.1 * f64::from(k / 5),
                );
                let d = cam.img_from_cam(ray) - truth_camera.img_from_cam(ray);
                worst = worst.max(d.norm() * 525.0 / truth_params[0]);
            }
            assert!(worst < 1.5, "{model}: {worst} px from the true lens");
            if model != "OPENCV_FISHEYE" {
                let k = if model == "RADIAL" { 3 } else { 4 };
                let (k1, k1_truth) = (p[k], truth_params[k]);
                assert!(
                    (k1 - k1_truth).abs() < 0.2 * k1_truth.abs(),
                    "{model} k1 {k1} vs {k1_truth}"
                );
            }
        }
    }

    #[test]
    fn a_pinhole_focal_length_is_recovered_with_its_aspect_ratio_held() {
        let truth_camera = Camera::Pinhole(sfm_core::camera::PinholeCamera {
            width: 640,
            height: 480,
            fx: 525.0,
            fy: 525.0,
            cx: 320.0,
            cy: 240.0,
        });
        let (truth, noisy) = problem_with_camera(0.3, 6, truth_camera);
        let mut start = BundleProblem {
            cameras: vec![
                Camera::from_colmap("PINHOLE", 640, 480, &[556.5, 556.5, 320.0, 240.0]).unwrap(),
            ],
            view_cameras: vec![0; noisy.poses.len()],
            ..noisy
        };
        let config = BundleConfig {
            intrinsics: IntrinsicsRefinement::focal_and_distortion(),
            ..Default::default()
        };
        let r = bundle_adjust(&mut start, &config, &BundleOptions::default());
        let p = start.cameras[0].params();
        assert!((p[0] - 525.0).abs() < 0.01 * 525.0, "fx {}", p[0]);
        assert!((p[1] / p[0] - 1.0).abs() < 1e-12, "aspect {}", p[1] / p[0]);
        assert!(r.final_rmse_px < 1.02 * truth.rmse_px(), "{r:?}");
    }

    /// `problem` moved by the similarity `x -> scale * R x + t` (points, and poses so that every
    /// observation still fits).
    fn moved(problem: &BundleProblem, scale: f64, new_from_old: &Rigid3) -> BundleProblem {
        let mut out = problem.clone();
        for x in &mut out.points {
            *x = new_from_old.transform_vector_point(&(*x * scale));
        }
        let r_inv = new_from_old.rotation.inverse();
        for p in &mut out.poses {
            let rot = p.rotation * r_inv;
            *p = Rigid3::new(rot, p.translation * scale - rot * new_from_old.translation);
        }
        out
    }

    fn centre_errors(a: &BundleProblem, b: &BundleProblem) -> f64 {
        a.poses
            .iter()
            .zip(&b.poses)
            .map(|(p, q)| (p.inverse().translation - q.inverse().translation).norm())
            .fold(0.0, f64::max)
    }

    #[test]
    fn position_priors_fix_the_gauge_and_pull_the_model_onto_them() {
        let (truth, noisy) = problem_from_scene(0.5, 11);
        // Where a fit to GPS leaves the model: 2 % too large, turned by ~1.5°, shifted.
        let off = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.01, -0.015, 0.02),
            Vector3::new(0.05, -0.03, 0.04),
        );
        let start = moved(&noisy, 1.02, &off);
        let mut rng = Rng::new(5);
        let priors: Vec<PositionPrior> = truth
            .poses
            .iter()
            .enumerate()
            .map(|(view, p)| PositionPrior {
                view,
                position: p.inverse().translation
                    + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.01,
                std_m: 0.01,
            })
            .collect();
        let mut without = start.clone();
        bundle_adjust(
            &mut without,
            &BundleConfig::default(),
            &BundleOptions::default(),
        );
        let mut with = BundleProblem {
            position_priors: priors,
            ..start.clone()
        };
        let r = bundle_adjust(
            &mut with,
            &BundleConfig::default(),
            &BundleOptions::default(),
        );
        let (e_with, e_without) = (
            centre_errors(&with, &truth),
            centre_errors(&without, &truth),
        );
        eprintln!("largest centre error: {e_with:.4} with priors, {e_without:.4} without; {r:?}");
        // The priors (1 cm) move the model onto the truth; without them the gauge stays where it was.
        assert!(e_with < 0.02, "{e_with}");
        assert!(e_without > 5.0 * e_with, "{e_without} vs {e_with}");
        assert!(r.final_rmse_px < 1.05 * truth.rmse_px(), "{r:?}");
    }
}
