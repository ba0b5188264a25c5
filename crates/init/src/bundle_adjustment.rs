//! Bundle adjustment: Levenberg-Marquardt over camera poses and 3D points minimising the reprojection error
//! under a Huber loss (Triggs et al., "Bundle Adjustment — A Modern Synthesis", 2000), with analytic Jacobians
//! and the Schur complement onto the cameras (the reduced camera system, solved by faer's dense Cholesky).
//!
//! Parametrisation: `cam_from_world = (exp(w) R, t + dt)`, so a translation coordinate can be held fixed. The
//! gauge is fixed the way COLMAP does it: the first view's pose is constant and, when no other pose is held, one
//! translation coordinate of the second view is too (which fixes the scale).

use faer::prelude::*;
use faer::{Mat, Side};
use nalgebra::{
    Matrix2x3, Matrix3, Matrix3x6, Matrix6, Point2, UnitQuaternion, Vector2, Vector3, Vector6,
};
use sfm_core::{Camera, Rigid3};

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
}

impl Default for BundleOptions {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            huber_px: 1.0,
            function_tolerance: 1e-10,
        }
    }
}

/// What may move.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BundleConfig {
    /// Views whose pose is held constant (default: the first, plus one translation coordinate of the second).
    pub constant_views: Vec<usize>,
    /// Hold every point fixed (pose-only refinement).
    pub constant_points: bool,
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
}

/// Cameras, poses, points and observations.
#[derive(Clone, Debug)]
pub struct BundleProblem {
    /// Camera model of each view (intrinsics are held constant).
    pub cameras: Vec<Camera>,
    /// `cam_from_world` of each view.
    pub poses: Vec<Rigid3>,
    /// 3D points, world frame.
    pub points: Vec<Vector3<f64>>,
    /// Observations.
    pub observations: Vec<BaObservation>,
}

/// Jacobian of the pixel with respect to the camera-frame point.
fn projection_jacobian(
    camera: &Camera,
    pc: &Vector3<f64>,
) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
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
            Some((px, j))
        }
        Camera::SimpleRadial(c) => {
            let r2 = n.norm_squared();
            let d = 1.0 + c.k1 * r2;
            let px = Vector2::new(c.f * n.x * d + c.cx, c.f * n.y * d + c.cy);
            let jd = nalgebra::Matrix2::identity() * d + n * n.transpose() * (2.0 * c.k1);
            Some((px, jd * jn * c.f))
        }
    }
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

impl BundleProblem {
    fn residual(&self, o: &BaObservation) -> Option<Vector2<f64>> {
        let pc = self.poses[o.view].transform_vector_point(&self.points[o.point]);
        let px = self.cameras[o.view].project(&pc)?;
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
        self.observations
            .iter()
            .map(|o| {
                let e = self.residual(o).map_or(100.0, |r| r.norm());
                if e <= huber {
                    e * e
                } else {
                    2.0 * huber * e - huber * huber
                }
            })
            .sum()
    }
}

/// Runs bundle adjustment on `problem` in place.
pub fn bundle_adjust(
    problem: &mut BundleProblem,
    config: &BundleConfig,
    options: &BundleOptions,
) -> BundleReport {
    let nv = problem.poses.len();
    let np = problem.points.len();
    let initial = problem.rmse_px();
    // Free-parameter mask per view: 3 rotation + 3 translation.
    let mut free = vec![[true; 6]; nv];
    let constants: Vec<usize> = if config.constant_views.is_empty() {
        vec![0]
    } else {
        config.constant_views.clone()
    };
    for &v in &constants {
        if v < nv {
            free[v] = [false; 6];
        }
    }
    if config.constant_views.is_empty() && nv > 1 && !config.constant_points {
        // Fix the scale: hold the largest translation coordinate of the second view.
        let t = problem.poses[1].translation;
        let k = (0..3)
            .max_by(|&a, &b| t[a].abs().total_cmp(&t[b].abs()))
            .unwrap_or(0);
        free[1][3 + k] = false;
    }
    let mut lambda = 1e-4;
    let mut cost = problem.robust_cost(options.huber_px);
    let mut iterations = 0;
    for _ in 0..options.max_iterations {
        iterations += 1;
        // Normal equations blocks.
        let mut u = vec![Matrix6::<f64>::zeros(); nv];
        let mut gc = vec![Vector6::<f64>::zeros(); nv];
        let mut v = vec![Matrix3::<f64>::zeros(); np];
        let mut gp = vec![Vector3::<f64>::zeros(); np];
        let mut w: Vec<(usize, usize, Matrix3x6<f64>)> =
            Vec::with_capacity(problem.observations.len()); // (view, point, W^T block)
        for o in &problem.observations {
            let pose = &problem.poses[o.view];
            let x = problem.points[o.point];
            let rx = pose.rotation * x;
            let pc = rx + pose.translation;
            let Some((px, jp)) = projection_jacobian(&problem.cameras[o.view], &pc) else {
                continue;
            };
            let r = Vector2::new(px.x - o.xy.x, px.y - o.xy.y);
            let e = r.norm();
            let weight = if e <= options.huber_px {
                1.0
            } else {
                options.huber_px / e
            };
            // d pc / d w = -[R x]x ; d pc / d t = I ; d pc / d X = R.
            let mut jc = nalgebra::Matrix2x6::<f64>::zeros();
            jc.fixed_view_mut::<2, 3>(0, 0)
                .copy_from(&(jp * -skew(&rx)));
            jc.fixed_view_mut::<2, 3>(0, 3).copy_from(&jp);
            for (k, f) in free[o.view].iter().enumerate() {
                if !f {
                    jc.column_mut(k).fill(0.0);
                }
            }
            let jx = if config.constant_points {
                Matrix2x3::zeros()
            } else {
                jp * pose.rotation_matrix()
            };
            u[o.view] += weight * jc.transpose() * jc;
            gc[o.view] += weight * jc.transpose() * r;
            v[o.point] += weight * jx.transpose() * jx;
            gp[o.point] += weight * jx.transpose() * r;
            w.push((o.view, o.point, weight * jx.transpose() * jc));
        }
        // Observations grouped by point for the Schur complement.
        let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); np];
        for (k, (_, p, _)) in w.iter().enumerate() {
            by_point[*p].push(k);
        }
        let mut improved = false;
        for _ in 0..10 {
            let n = 6 * nv;
            let mut s = Mat::<f64>::zeros(n, n);
            let mut b = Mat::<f64>::zeros(n, 1);
            for c in 0..nv {
                for i in 0..6 {
                    for j in 0..6 {
                        s[(6 * c + i, 6 * c + j)] = u[c][(i, j)];
                    }
                    s[(6 * c + i, 6 * c + i)] += lambda * u[c][(i, i)].max(1e-9);
                    b[(6 * c + i, 0)] = -gc[c][i];
                    if !free[c][i] {
                        for j in 0..n {
                            s[(6 * c + i, j)] = 0.0;
                            s[(j, 6 * c + i)] = 0.0;
                        }
                        s[(6 * c + i, 6 * c + i)] = 1.0;
                        b[(6 * c + i, 0)] = 0.0;
                    }
                }
            }
            let mut v_inv = vec![Matrix3::<f64>::zeros(); np];
            if !config.constant_points {
                for p in 0..np {
                    let mut vp = v[p];
                    for k in 0..3 {
                        vp[(k, k)] += lambda * vp[(k, k)].max(1e-9);
                    }
                    v_inv[p] = vp.try_inverse().unwrap_or_else(Matrix3::zeros);
                    for &ka in &by_point[p] {
                        let (ca, _, wa) = &w[ka];
                        let wv = wa.transpose() * v_inv[p];
                        let rhs = wv * gp[p];
                        for i in 0..6 {
                            if free[*ca][i] {
                                b[(6 * ca + i, 0)] += rhs[i];
                            }
                        }
                        for &kb in &by_point[p] {
                            let (cb, _, wb) = &w[kb];
                            let blk = wv * wb;
                            for i in 0..6 {
                                for j in 0..6 {
                                    if free[*ca][i] && free[*cb][j] {
                                        s[(6 * ca + i, 6 * cb + j)] -= blk[(i, j)];
                                    }
                                }
                            }
                        }
                    }
                }
            }
            let Ok(llt) = s.llt(Side::Lower) else {
                lambda *= 10.0;
                continue;
            };
            llt.solve_in_place(b.as_mut());
            let dc: Vec<Vector6<f64>> = (0..nv)
                .map(|c| Vector6::from_fn(|i, _| b[(6 * c + i, 0)]))
                .collect();
            let mut candidate = problem.clone();
            for (pose, d) in candidate.poses.iter_mut().zip(&dc) {
                let rot = UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2]))
                    * pose.rotation;
                *pose = Rigid3::new(rot, pose.translation + Vector3::new(d[3], d[4], d[5]));
            }
            if !config.constant_points {
                for p in 0..np {
                    let mut rhs = -gp[p];
                    for &k in &by_point[p] {
                        let (c, _, wk) = &w[k];
                        rhs -= wk * dc[*c];
                    }
                    candidate.points[p] += v_inv[p] * rhs;
                }
            }
            let new_cost = candidate.robust_cost(options.huber_px);
            if new_cost < cost {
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
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sfm_core::rng::Rng;
    use sfm_core::synthetic::points::{generate_point_scene, PointSceneOptions};

    fn problem_from_scene(noise_px: f64, seed: u64) -> (BundleProblem, BundleProblem) {
        let s = generate_point_scene(&PointSceneOptions {
            num_views: 8,
            num_points: 300,
            noise_px,
            seed,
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
        let truth = BundleProblem {
            cameras: ids
                .iter()
                .map(|v| gt.cameras[&gt.views[v].camera_id])
                .collect(),
            poses: ids
                .iter()
                .map(|v| gt.views[v].cam_from_world.unwrap())
                .collect(),
            points: pids.iter().map(|p| gt.points[p].position).collect(),
            observations: obs,
        };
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
        };
        let r = bundle_adjust(&mut noisy, &config, &BundleOptions::default());
        assert!(r.final_rmse_px < 1e-6, "{r:?}");
        for (a, b) in noisy.poses.iter().zip(&truth.poses) {
            assert!(
                a.rotation_angle_deg_to(b) < 1e-6 && (a.translation - b.translation).norm() < 1e-6
            );
        }
    }
}
