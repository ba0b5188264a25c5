//! Mapper accuracy on point-level synthetic scenes (10 views on a 60 degree arc, 500 points, 0.5 px noise)
//! with 0 %, 30 % and 60 % wrong putative matches, each over 5 seeds: registration rate, rotation error after
//! alignment and pair translation-direction error (median and max over views/pairs, worst seed), RMSE.
//! `cargo run --release -p sfm-init --example accuracy_points`

use sfm_core::alignment::{max, median, pose_errors};
use sfm_core::synthetic::points::{generate_point_scene, PointSceneOptions};
use sfm_core::PairMatches;
use sfm_init::{
    reconstruct_sparse, verify_pair, MapperInput, MapperOptions, MapperView, TwoViewModel,
    VerifyOptions,
};

fn main() {
    println!("| outliers | seeds succeeded | registered | rotation median / max (deg) | translation-direction median / max (deg) | RMSE (px) |");
    println!("|---|---|---|---|---|---|");
    for outliers in [0.0, 0.3, 0.6] {
        let (mut ok, mut reg, mut rmed, mut rmax, mut tmed, mut tmax, mut rmse) =
            (0, 1.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for seed in 0..5 {
            let s = generate_point_scene(&PointSceneOptions {
                outlier_ratio: outliers,
                seed,
                ..Default::default()
            });
            let gt = &s.ground_truth;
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
                        keypoints: s.keypoints[id as usize - 1].clone(),
                        colors: Vec::new(),
                    },
                );
            }
            for p in &s.matches {
                let (v1, v2) = (&input.views[&p.view1], &input.views[&p.view2]);
                let g = verify_pair(
                    &input.cameras[&v1.camera_id],
                    &v1.keypoints,
                    &input.cameras[&v2.camera_id],
                    &v2.keypoints,
                    &p.matches,
                    &VerifyOptions::default(),
                );
                if g.model != TwoViewModel::Degenerate {
                    input.pairs.push(PairMatches {
                        view1: p.view1,
                        view2: p.view2,
                        matches: g.inliers,
                    });
                }
            }
            let r = reconstruct_sparse(
                &input,
                &MapperOptions {
                    seed,
                    ..Default::default()
                },
            );
            let e = pose_errors(&r.reconstruction, gt);
            if e.registration_rate() == 1.0 {
                ok += 1;
            }
            reg = reg.min(e.registration_rate());
            rmed = rmed.max(median(&e.rotation_deg));
            rmax = rmax.max(max(&e.rotation_deg));
            tmed = tmed.max(median(&e.pair_translation_deg));
            tmax = tmax.max(max(&e.pair_translation_deg));
            rmse = rmse.max(r.reconstruction.reprojection_rmse_px().unwrap_or(f64::NAN));
        }
        println!(
            "| {:.0} % | {ok}/5 | {:.0} % (worst seed) | {rmed:.3} / {rmax:.3} | {tmed:.3} / {tmax:.3} | {rmse:.3} |",
            outliers * 100.0,
            reg * 100.0
        );
    }
}
