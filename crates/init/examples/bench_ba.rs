//! Bundle-adjustment scaling: time per Levenberg-Marquardt iteration for 20, 100 and 500 cameras on
//! point-level synthetic scenes (cameras on a 360 degree circle, 10 points per camera, 0.5 px noise, poses and
//! points perturbed). Every camera sees every point in the generator; to get the sparsity of real SfM, each
//! point keeps only the observations of the 10 consecutive cameras starting at a random one (track length 10).
//! Each size is solved with the dense and the sparse Cholesky of the reduced camera system; the sparse solver
//! reuses one symbolic factorisation for all iterations of a call.
//! `cargo run --release -p sfm-init --example bench_ba`

use std::time::Instant;

use nalgebra::{Vector3, Vector6};
use sfm_core::rng::Rng;
use sfm_core::synthetic::points::{generate_point_scene, PointSceneOptions};
use sfm_core::Rigid3;
use sfm_init::{bundle_adjust, BaObservation, BundleConfig, BundleOptions, BundleProblem};

fn main() {
    println!("| cameras | points | observations | dense s/iter | sparse s/iter | dense/sparse | RMSE before -> after 3 iterations (px) |");
    println!("|---|---|---|---|---|---|---|");
    for n in [20usize, 100, 500] {
        let s = generate_point_scene(&PointSceneOptions {
            num_views: n,
            num_points: 10 * n,
            arc_deg: 360.0,
            noise_px: 0.5,
            seed: 1,
            ..Default::default()
        });
        let gt = &s.ground_truth;
        let ids: Vec<u32> = gt.views.keys().copied().collect();
        let pids: Vec<u64> = gt.points.keys().copied().collect();
        let mut observations = Vec::new();
        let mut pick = Rng::new(3);
        for (pi, pid) in pids.iter().enumerate() {
            let first = pick.below(n);
            for el in &gt.points[pid].track {
                let vi = ids.iter().position(|&v| v == el.view_id).unwrap_or(0);
                if (vi + n - first) % n >= 10 {
                    continue;
                }
                observations.push(BaObservation {
                    view: vi,
                    point: pi,
                    xy: gt.views[&el.view_id].observations[el.observation_idx as usize].xy,
                });
            }
        }
        let mut rng = Rng::new(2);
        let mut problem = BundleProblem {
            cameras: gt.cameras.values().copied().take(1).collect(),
            view_cameras: vec![0; ids.len()],
            poses: ids
                .iter()
                .map(|v| gt.views[v].cam_from_world.unwrap_or_default())
                .collect(),
            points: pids
                .iter()
                .map(|p| {
                    gt.points[p].position
                        + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.01
                })
                .collect(),
            observations,
            position_priors: Vec::new(),
        };
        for p in problem.poses.iter_mut().skip(1) {
            *p = Rigid3::exp(&Vector6::from_fn(|_, _| 0.002 * rng.normal())) * *p;
        }
        let run = |sparse_min_params: usize| {
            let mut p = problem.clone();
            let t = Instant::now();
            let r = bundle_adjust(
                &mut p,
                &BundleConfig::default(),
                &BundleOptions {
                    max_iterations: 3,
                    function_tolerance: 0.0,
                    sparse_min_params,
                    ..Default::default()
                },
            );
            (t.elapsed().as_secs_f64() / r.iterations.max(1) as f64, r)
        };
        let (dense, rd) = run(usize::MAX);
        let (sparse, rs) = run(0);
        assert!(!rd.sparse && rs.sparse, "solver choice");
        println!(
            "| {n} | {} | {} | {dense:.4} | {sparse:.4} | {:.1} | {:.2} -> {:.2} |",
            problem.points.len(),
            problem.observations.len(),
            dense / sparse,
            rs.initial_rmse_px,
            rs.final_rmse_px
        );
    }
}
