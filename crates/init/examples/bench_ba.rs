//! Bundle-adjustment scaling: time per Levenberg-Marquardt iteration for 20, 100 and 500 cameras on
//! point-level synthetic scenes (cameras on a 360 degree circle, 10 points per camera, 0.5 px noise, poses and
//! points perturbed). Every camera sees every point in the generator; to get the sparsity of real SfM, each
//! point keeps only the observations of the 10 consecutive cameras starting at a random one (track length 10).
//! `cargo run --release -p sfm-init --example bench_ba`

use std::time::Instant;

use nalgebra::{Vector3, Vector6};
use sfm_core::rng::Rng;
use sfm_core::synthetic::points::{generate_point_scene, PointSceneOptions};
use sfm_core::Rigid3;
use sfm_init::{bundle_adjust, BaObservation, BundleConfig, BundleOptions, BundleProblem};

fn main() {
    println!("| cameras | points | observations | s per LM iteration | RMSE before -> after 1 iteration (px) |");
    println!("|---|---|---|---|---|");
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
            cameras: ids
                .iter()
                .map(|v| gt.cameras[&gt.views[v].camera_id])
                .collect(),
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
        };
        for p in problem.poses.iter_mut().skip(1) {
            *p = Rigid3::exp(&Vector6::from_fn(|_, _| 0.002 * rng.normal())) * *p;
        }
        let t = Instant::now();
        let r = bundle_adjust(
            &mut problem,
            &BundleConfig::default(),
            &BundleOptions {
                max_iterations: 1,
                ..Default::default()
            },
        );
        let secs = t.elapsed().as_secs_f64();
        println!(
            "| {n} | {} | {} | {secs:.3} | {:.2} -> {:.2} |",
            problem.points.len(),
            problem.observations.len(),
            r.initial_rmse_px,
            r.final_rmse_px
        );
    }
}
