//! Sparse reconstruction on a rendered data set (`sfm synth` layout): per-step wall time and pose accuracy
//! against the ground truth. `cargo run --release -p sfm --example bench_sparse -- DATASET [--unknown-focal] [--guided | --no-guided-fallback] [--pairs] [--out MODEL_DIR] [--seed S]`;
//! `--guided` re-matches every pair along its epipolar geometry before mapping, `--no-guided-fallback` never
//! (default: only when the first mapping leaves views unregistered; "map" then includes the second round);
//! `--pairs` prints, per verified pair, its true correspondences (by the true depth), the inliers' distance to
//! the true epipolar lines, the two-view model and its rotation and translation-direction errors (degrees), then the registration order;
//! `--verify-max-error PX` sets the verification threshold, `--only-pair A-B` maps that pair's matches alone,
//! `--init-only` stops after the initial pair, `--min-inlier-ratio R` sets the mapper's PnP inlier ratio,
//! `--abs-pose-max-error PX` its PnP inlier threshold, `--initial-pair A-B` the mapper's initial pair,
//! `--tilt T` a simulated horizontal tilt of every image's features from the start (0: none),
//! `--no-tilt-fallback` no second round with the simulated tilt when views are left unregistered,
//! `--progress-json` every stage's progress (with its elapsed time) as JSON lines on stderr, `--eight-point`
//! the eight-point essential matrix in verification (default five-point), `--five-point-init` the
//! five-point one for the initial pair (default eight-point), `--global` the global mapper.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use sfm::photos::{
    assign_cameras, list_photos, load_photos, CameraModel, CameraOptions, Intrinsics,
};
use sfm::progress::{Progress, ProgressMode};
use sfm::sparse::{
    extract_features, map_views, match_features, verify_matches, working_images, GuidedMatching,
    SparseOptions, WorkingImage,
};
use sfm_core::alignment::{max, median, pose_errors};
use sfm_core::io::colmap::read_text_model;
use sfm_core::{Camera, CameraId, Features, PairMatches, Reconstruction, VerifiedPair};
use sfm_init::{IntrinsicsRefinement, SparseReport};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = PathBuf::from(
        args.get(1)
            .ok_or("usage: bench_sparse DATASET [--unknown-focal] [--guided]")?,
    );
    let unknown = args.iter().any(|a| a == "--unknown-focal");
    let guided = args.iter().any(|a| a == "--guided");
    let truth = read_text_model(&dir.join("sparse"))?;
    let cam = truth.cameras.values().next().ok_or("no camera")?.pinhole();
    let progress = if args.iter().any(|a| a == "--progress-json") {
        Progress::new(ProgressMode::Json)
    } else {
        Progress::none()
    };
    let t0 = Instant::now();
    let paths = list_photos(&dir.join("images"), false)?;
    let (photos, _) = load_photos(&dir.join("images"), &paths, 4096, &progress);
    let options = CameraOptions {
        intrinsics: (!unknown).then_some(Intrinsics {
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
        }),
        // Unknown intrinsics: the model `sfm reconstruct` estimates by default (one focal length and k1).
        model: if unknown {
            CameraModel::SimpleRadial
        } else {
            CameraModel::Pinhole
        },
        single_camera: true,
        camera_per_folder: false,
    };
    let (cameras, camera_of) = assign_cameras(&photos, &options)?;
    let images = working_images(&photos, &camera_of, None);
    let mut so = sparse_options(&args, unknown, guided)?;
    let t_load = t0.elapsed().as_secs_f64();
    let t = Instant::now();
    let features = extract_features(&images, &so.features, &progress)?;
    let t_feat = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let putative = match_features(&features, &so, &progress);
    let t_match = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let verified = verify_matches(&cameras, &camera_of, &features, &putative, &so, &progress);
    let t_verify = t.elapsed().as_secs_f64();
    if args.iter().any(|a| a == "--pairs") {
        let inputs = PairInputs {
            truth: &truth,
            dir: &dir,
            images: &images,
            cameras: &cameras,
            camera_of: &camera_of,
            features: &features,
        };
        print_pairs(&inputs, &putative, &verified, &so)?;
    }
    let t = Instant::now();
    let verified: Vec<_> = match args
        .iter()
        .position(|a| a == "--only-pair")
        .and_then(|i| args.get(i + 1))
    {
        // The mapper sees that pair's verified matches only (no tracks through other views).
        Some(pair) => verified
            .into_iter()
            .filter(|v| format!("{}-{}", v.matches.view1, v.matches.view2) == *pair)
            .collect(),
        None => verified,
    };
    if args
        .iter()
        .any(|a| a == "--only-pair" || a == "--init-only")
    {
        so.guided_matching = GuidedMatching::Off;
    }
    let (report, rematch, _) = map_views(
        &images,
        &cameras,
        &features,
        verified.clone(),
        &so,
        &progress,
    );
    let t_map = t.elapsed().as_secs_f64();
    let e = pose_errors(&report.reconstruction, &truth);
    if let Some(i) = args.iter().position(|a| a == "--out") {
        let out = PathBuf::from(args.get(i + 1).ok_or("--out needs a folder")?);
        sfm_core::io::colmap::write_text_model(&report.reconstruction, &out)?;
    }
    println!(
        "{}: {} images; load {t_load:.2} s, features {t_feat:.2} s, match {t_match:.2} s ({} pairs), verify {t_verify:.2} s ({} verified), map {t_map:.2} s; total (features..map) {:.2} s",
        dir.display(),
        images.len(),
        putative.len(),
        verified.len(),
        t_feat + t_match + t_verify + t_map
    );
    println!(
        "initial pair {:?}, unregistered {:?}, guided re-match {}, tilted re-match {}",
        report.initial_pair, report.unregistered, rematch.guided, rematch.tilted
    );
    if args.iter().any(|a| a == "--pairs") {
        print_registration_order(&report, &truth);
    }
    println!(
        "registered {}/{}; rotation error median {:.3} max {:.3} deg; pair translation-direction median {:.3} max {:.3} deg; RMSE {:.3} px; {} points; focal {:?}",
        e.num_registered,
        e.num_views,
        median(&e.rotation_deg),
        max(&e.rotation_deg),
        median(&e.pair_translation_deg),
        max(&e.pair_translation_deg),
        report.reconstruction.reprojection_rmse_px().unwrap_or(f64::NAN),
        report.reconstruction.points.len(),
        report.reconstruction.cameras.values().next().map(|c| c.params()[0])
    );
    Ok(())
}

/// The sparse options the flags ask for.
fn sparse_options(
    args: &[String],
    unknown: bool,
    guided: bool,
) -> Result<SparseOptions, Box<dyn std::error::Error>> {
    let mut so = SparseOptions {
        guided_matching: if guided {
            GuidedMatching::Always
        } else if args.iter().any(|a| a == "--no-guided-fallback") {
            GuidedMatching::Off
        } else {
            GuidedMatching::WhenUnregistered
        },
        ..Default::default()
    };
    if let Some(seed) = args
        .iter()
        .position(|a| a == "--seed")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
    {
        so.mapper.seed = seed;
        so.verify.ransac.seed = seed;
    }
    if args.iter().any(|a| a == "--eight-point") {
        so.verify.essential_solver = sfm_init::EssentialSolver::EightPoint;
    }
    if args.iter().any(|a| a == "--global") {
        so.mapper_kind = sfm_init::MapperKind::Global;
    }
    if args.iter().any(|a| a == "--five-point-init") {
        so.mapper.essential_solver = sfm_init::EssentialSolver::FivePoint;
    }
    if let Some(px) = args
        .iter()
        .position(|a| a == "--verify-max-error")
        .and_then(|i| args.get(i + 1))
    {
        so.verify.ransac.max_error = px.parse().map_err(|_| "--verify-max-error needs pixels")?;
    }
    if let Some(r) = args
        .iter()
        .position(|a| a == "--min-inlier-ratio")
        .and_then(|i| args.get(i + 1))
    {
        so.mapper.abs_pose_min_inlier_ratio =
            r.parse().map_err(|_| "--min-inlier-ratio needs a number")?;
    }
    if let Some(px) = args
        .iter()
        .position(|a| a == "--abs-pose-max-error")
        .and_then(|i| args.get(i + 1))
    {
        so.mapper.abs_pose_max_error_px = px
            .parse()
            .map_err(|_| "--abs-pose-max-error needs pixels")?;
    }
    if let Some(pair) = args
        .iter()
        .position(|a| a == "--initial-pair")
        .and_then(|i| args.get(i + 1))
    {
        let (a, b) = pair.split_once('-').ok_or("--initial-pair A-B")?;
        so.mapper.initial_pair = Some((a.parse()?, b.parse()?));
    }
    if let Some(t) = args
        .iter()
        .position(|a| a == "--tilt")
        .and_then(|i| args.get(i + 1))
    {
        // 0 turns the simulated tilt off.
        let t: f32 = t.parse().map_err(|_| "--tilt needs a number")?;
        so.features.horizontal_tilt = (t > 1.0).then_some(t);
    }
    if args.iter().any(|a| a == "--no-tilt-fallback") {
        so.tilt_when_unregistered = None;
    }
    if args.iter().any(|a| a == "--init-only") {
        // No view passes registration: the model is the initial pair alone.
        so.mapper.abs_pose_min_num_inliers = usize::MAX;
    }
    if unknown {
        so.mapper.refine_intrinsics = IntrinsicsRefinement::focal_and_distortion();
    }
    Ok(so)
}

/// What the per-pair diagnostics read.
struct PairInputs<'a> {
    truth: &'a Reconstruction,
    dir: &'a Path,
    images: &'a [WorkingImage],
    cameras: &'a BTreeMap<CameraId, Camera>,
    camera_of: &'a [CameraId],
    features: &'a [Features],
}

/// Per verified pair: how many inliers are true correspondences (by the true depth and poses), the
/// two-view model and the error of its relative rotation; exposes pairs verified on repeated texture.
fn print_pairs(
    inputs: &PairInputs<'_>,
    putative: &[PairMatches],
    verified: &[VerifiedPair],
    so: &SparseOptions,
) -> Result<(), Box<dyn std::error::Error>> {
    let PairInputs {
        truth,
        dir,
        images,
        cameras,
        camera_of,
        features,
    } = *inputs;
    let truth_pose = |i: usize| {
        truth
            .view_by_name(&images[i].name)
            .and_then(|(_, v)| v.cam_from_world)
    };
    let truth_cam = *truth.cameras.values().next().ok_or("no camera")?;
    let depths: Vec<sfm_core::DepthMap> = images
        .iter()
        .map(|im| {
            let stem = im.name.rsplit_once('.').map_or(im.name.as_str(), |s| s.0);
            sfm_core::io::npy::read_depth_npy(&dir.join("depth").join(format!("{stem}.npy")))
        })
        .collect::<Result<_, _>>()?;
    let kp = |i: usize| -> Vec<nalgebra::Point2<f64>> {
        features[i]
            .keypoints
            .iter()
            .map(|k| nalgebra::Point2::new(f64::from(k.x), f64::from(k.y)))
            .collect()
    };
    for (p, v) in putative.iter().filter_map(|p| {
        verified
            .iter()
            .find(|v| v.matches.view1 == p.view1 && v.matches.view2 == p.view2)
            .map(|v| (p, &v.matches))
    }) {
        let (i, j) = (p.view1 as usize - 1, p.view2 as usize - 1);
        // Per inlier: correct (the first keypoint, back-projected with the true depth, lands within 2 px
        // of the second) and its distance to the true epipolar line, pixels.
        let scored: Vec<(bool, f64)> = truth_pose(i)
            .zip(truth_pose(j))
            .map(|(pa, pb)| {
                let rel = pb * pa.inverse();
                let t = rel.translation;
                let tx = nalgebra::Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0);
                let k_inv = truth_cam.k_matrix().try_inverse().unwrap_or_default();
                let f = k_inv.transpose() * tx * rel.rotation_matrix() * k_inv;
                v.matches
                    .iter()
                    .map(|m| {
                        let a = &features[i].keypoints[m.idx1 as usize];
                        let b = &features[j].keypoints[m.idx2 as usize];
                        let (xa, xb) = (
                            nalgebra::Point2::new(f64::from(a.x), f64::from(a.y)),
                            nalgebra::Point2::new(f64::from(b.x), f64::from(b.y)),
                        );
                        let ok = depths[i]
                            .get(a.x as u32, a.y as u32)
                            .filter(|d| *d > 0.0)
                            .and_then(|d| {
                                let ray = truth_cam.ray_in_cam(xa);
                                truth_cam.project(
                                    &rel.transform_vector_point(&(ray / ray.z * f64::from(d))),
                                )
                            })
                            .is_some_and(|x| (x - xb).norm() < 2.0);
                        let line = f * xa.to_homogeneous();
                        (ok, xb.to_homogeneous().dot(&line).abs() / line.xy().norm())
                    })
                    .collect()
            })
            .unwrap_or_default();
        let correct = scored.iter().filter(|s| s.0).count();
        let epipolar_median = |want: bool| {
            let d: Vec<f64> = scored.iter().filter(|s| s.0 == want).map(|s| s.1).collect();
            median(&d)
        };
        let g = sfm_init::verify_pair(
            &cameras[&camera_of[i]],
            &kp(i),
            &cameras[&camera_of[j]],
            &kp(j),
            &p.matches,
            &so.verify,
        );
        let (rot_err, trans_err) = g
            .cam2_from_cam1
            .zip(truth_pose(i).zip(truth_pose(j)))
            .map(|(e, (a, b))| {
                let rel = b * a.inverse();
                (
                    e.rotation.angle_to(&rel.rotation).to_degrees(),
                    e.translation_direction_angle_deg_to(&rel),
                )
            })
            .unzip();
        println!(
            "pair {} {} putative {} verified {} true {} (epipolar distance median: true {:.2} px, \
             false {:.2} px) model {:?} rotation error {:?} translation-direction error {:?}",
            p.view1,
            p.view2,
            p.matches.len(),
            v.matches.len(),
            correct,
            epipolar_median(true),
            epipolar_median(false),
            g.model,
            rot_err,
            trans_err,
        );
    }
    Ok(())
}

/// Registration order with each view's rotation error relative to the first view, degrees.
fn print_registration_order(report: &SparseReport, truth: &Reconstruction) {
    // Registration order with each view's rotation error relative to the first view, degrees.
    let rec = &report.reconstruction;
    let truth_of = |v: &sfm_core::ViewId| {
        truth
            .view_by_name(&rec.views[v].name)
            .and_then(|(_, t)| t.cam_from_world)
    };
    let first = report.registration_order.first();
    let order: Vec<String> = report
        .registration_order
        .iter()
        .map(|v| {
            let err = first.and_then(|f| {
                let (ef, ev) = (rec.views[f].cam_from_world?, rec.views[v].cam_from_world?);
                let (tf, tv) = (truth_of(f)?, truth_of(v)?);
                let est = ev.rotation * ef.rotation.inverse();
                let tru = tv.rotation * tf.rotation.inverse();
                Some(est.angle_to(&tru).to_degrees())
            });
            format!("{v}:{:.1}", err.unwrap_or(f64::NAN))
        })
        .collect();
    println!(
        "registration order (view:rotation error deg) {}",
        order.join(" ")
    );
}
