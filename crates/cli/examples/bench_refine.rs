//! Refinement per iteration on a rendered data set (`sfm synth` layout): depth abs_rel, log-RMSE and
//! delta < 1.25 (per-image median scaling) with coverage, after the initial plane sweep (iteration 0) and
//! after iterations 1, 2, 4 and 6, plus seconds per frame per iteration. The initial poses come from our
//! SfM (`--init sfm`, default) or from the truth perturbed by 1 degree and 5 % of the baseline per view
//! (`--init noisy`, like the paper's noisy ground-truth initialisation), with sparse points triangulated from
//! our matches in both cases (`--noisy-ba`: then bundle-adjusted with the poses free, as `sfm reconstruct
//! --poses` does).
//! With `--refiner learned` the iterations run the learned networks (`--weights FILE`, default the embedded
//! lite weights; the pose subnet only with `--poses`, trained or not (a note says when the file calls it
//! untrained), as `sfm reconstruct --poses FILE --pose-subnet` runs it;
//! `--classical-poses` runs the classical pose search on the net's depths instead). `--poses` with the
//! classical refiner runs its pose search; `--pose-depth-profile STEPS,LOG_RANGE` sets the search's depth
//! scales (`1,0`: the current depth only), `--pose-one-way` scores only the reference's patches,
//! `--pose-no-orbit` leaves out its rotations about the scene point (`PoseSearchOptions::orbit_axes`);
//! `--pose-averaging [PRIOR]` searches each frame against each source alone and averages the pairs over the
//! view graph (`RefineOptions::pose_averaging`, with the prior weight given).
//! Ablations of the classical iteration: `--geo-weight W` (0 = photometric only), `--readout soft` (the
//! soft-argmax readout used before 2026-12-15), `--no-local` (no finer search), `--local-half-range PLANES`,
//! `--local-hypotheses N`. `--pose-rounds N` sets the pose subnet's passes per iteration
//! (`PoseNetConfig::rounds`), `--min-confidence C` the confidence below which the learned output pixels are
//! left out
//! (`RefineOptions::min_learned_confidence`, default 0.8), `--confidence-window N` the half-width in
//! hypotheses of the probability mass that confidence is (`learned_confidence_window`, default 2; 0 with
//! 0.25: the peak probability used before 2026-12-21), `--max-log-change R` the bound on the iterations
//! after the first (`RefineOptions::learned_max_log_change`, default 0.1; `inf`: none).
//! `--edge-split` also scores the pixels near true depth edges apart from the rest. `--per-frame` prints,
//! per frame and iteration, its abs_rel and the mean ZNCC (the sweep's window, photometric only) at its
//! depth against the sources the loop used, the ZNCC at the final poses (like for like only with the
//! poses held).
//! `cargo run --release -p sfm --example bench_refine -- DATASET [--init sfm|noisy] [--size 320] [--sources 2] [--poses|--classical-poses [--pose-depth-profile STEPS,LOG_RANGE] [--pose-one-way]] [--refiner classical|learned] [--weights FILE] [--iterations 6]`

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{UnitQuaternion, Vector3};
use sfm::photos::Photo;
use sfm::photos::{
    assign_cameras, list_photos, load_photos, CameraModel, CameraOptions, Intrinsics,
};
use sfm::progress::Progress;
use sfm::sparse::{
    extract_features, map_views, mapper_input, match_features, matches_of, verify_matches,
    working_images, SparseOptions,
};
use sfm_core::io::colmap::read_text_model;
use sfm_core::io::npy::read_depth_npy;
use sfm_core::rng::Rng;
use sfm_core::{DepthMap, ImageF32, Reconstruction, Rigid3, ViewId};
use sfm_deepsfm::{refine_with, Aggregator, RefineOptions, RefineOutput, SweepOptions};
use sfm_init::triangulate_known_poses;

fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = PathBuf::from(
        args.get(1)
            .ok_or("usage: bench_refine DATASET [--init sfm|noisy]")?,
    );
    let init: String = arg(&args, "--init", "sfm".to_string());
    let size: u32 = arg(&args, "--size", 320);
    let sources: usize = arg(&args, "--sources", 2);
    let iterations: usize = arg(&args, "--iterations", 6);
    let truth = read_text_model(&dir.join("sparse"))?;
    let (sparse, photos) = sparse_model(&args, &dir, &truth)?;
    let view_images: BTreeMap<ViewId, ImageF32> = sparse
        .views
        .iter()
        .filter_map(|(&id, v)| {
            photos
                .iter()
                .find(|p| p.name == v.name)
                .map(|p| (id, p.rgb.clone()))
        })
        .collect();
    let options = refine_options(&args, size, sources, iterations)?;
    let learned = arg(&args, "--refiner", "classical".to_string()) == "learned";
    let (nets, pose_subnet) = networks(&args, learned)?;
    let aggregator = match &nets {
        Some(sfm::reconstruct::LoadedNetworks { nets: n, .. }) => Aggregator::Learned {
            nets: n,
            pose: pose_subnet,
        },
        None => Aggregator::Classical,
    };
    let t = Instant::now();
    let out = refine_with(
        &sparse,
        &view_images,
        &std::collections::BTreeMap::new(),
        &options,
        &aggregator,
        &|| {},
    )?;
    let secs = t.elapsed().as_secs_f64();
    let truths: Vec<DepthMap> = out
        .frames
        .iter()
        .map(|f| {
            let stem = f.name.trim_end_matches(".png");
            Ok(read_depth_npy(
                &dir.join("depth").join(format!("{stem}.npy")),
            )?)
        })
        .collect::<Result<_, Box<dyn std::error::Error>>>()?;
    let n = out.frames.len();
    println!(
        "{} ({n} frames at {}x{}, {sources} sources, init {init}, {} refiner): {:.3} s per frame per iteration",
        dir.display(),
        out.frames[0].camera.width,
        out.frames[0].camera.height,
        if learned { "learned" } else { "classical" },
        secs / (n as f64 * (iterations + 1) as f64)
    );
    let e0 = sfm_core::alignment::pose_errors(&sparse, &truth);
    let e1 = sfm_core::alignment::pose_errors(&out.reconstruction, &truth);
    use sfm_core::alignment::median;
    println!(
        "poses: rotation median {:.3} -> {:.3} deg, pair rotation median {:.3} -> {:.3}, translation-direction median {:.3} -> {:.3} deg",
        median(&e0.rotation_deg),
        median(&e1.rotation_deg),
        median(&e0.pair_rotation_deg),
        median(&e1.pair_rotation_deg),
        median(&e0.pair_translation_deg),
        median(&e1.pair_translation_deg)
    );
    for it in &out.iterations {
        println!("iteration {}: {:?}", it.iteration, it);
    }
    iteration_table(&out, &truths, iterations);
    if args.iter().any(|a| a == "--per-frame") {
        per_frame_table(&out, &sparse, &truths, sources, &options.sweep);
    }
    if args.iter().any(|a| a == "--edge-split") {
        edge_split_table(&out, &truths, iterations);
    }
    Ok(())
}

/// The sparse model the loop starts from (our SfM's, or the truth's poses perturbed, `--init`), and the
/// photos.
fn sparse_model(
    args: &[String],
    dir: &Path,
    truth: &Reconstruction,
) -> Result<(Reconstruction, Vec<Photo>), Box<dyn std::error::Error>> {
    let init: String = arg(args, "--init", "sfm".to_string());
    let cam = truth.cameras.values().next().ok_or("no camera")?.pinhole();
    let progress = Progress::none();
    let paths = list_photos(&dir.join("images"), false)?;
    let (photos, _) = load_photos(&dir.join("images"), &paths, 4096, &progress);
    let (cameras, camera_of) = assign_cameras(
        &photos,
        &CameraOptions {
            intrinsics: Some(Intrinsics {
                fx: cam.fx,
                fy: cam.fy,
                cx: cam.cx,
                cy: cam.cy,
            }),
            model: CameraModel::Pinhole,
            single_camera: true,
            camera_per_folder: false,
        },
    )?;
    let images = working_images(&photos, &camera_of, None);
    let so = SparseOptions::default();
    let features = extract_features(&images, &so.features, &progress)?;
    let putative = match_features(&features, &so, &progress);
    let verified = verify_matches(&cameras, &camera_of, &features, &putative, &so, &progress);
    let sparse = if init == "noisy" {
        let input = mapper_input(&images, &cameras, &features, matches_of(&verified));
        let mut rng = Rng::new(7);
        let poses: BTreeMap<ViewId, Rigid3> = input
            .views
            .iter()
            .filter_map(|(&id, v)| {
                let gt = truth.view_by_name(&v.name)?.1.cam_from_world?;
                let r = UnitQuaternion::from_scaled_axis(
                    Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 1f64.to_radians()
                        / 3f64.sqrt(),
                );
                let t = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.05 * 0.17
                    / 3f64.sqrt();
                Some((id, Rigid3::new(r * gt.rotation, gt.translation + t)))
            })
            .collect();
        let ba = args.iter().any(|a| a == "--noisy-ba");
        triangulate_known_poses(&input, &poses, ba, &so.mapper).reconstruction
    } else {
        map_views(&images, &cameras, &features, verified, &so, &progress)
            .0
            .reconstruction
    };
    Ok((sparse, photos))
}

/// The refinement options the flags ask for.
fn refine_options(
    args: &[String],
    max_size: u32,
    num_sources: usize,
    iterations: usize,
) -> Result<RefineOptions, Box<dyn std::error::Error>> {
    let mut options = RefineOptions {
        max_size,
        num_sources,
        iterations,
        keep_history: true,
        pose: args
            .iter()
            .any(|a| a == "--poses" || a == "--classical-poses")
            .then(sfm_deepsfm::PoseSearchOptions::default),
        ..Default::default()
    };
    // `--pose-averaging [PRIOR]`: each pose search against one source, averaged over the pairs.
    if let Some(i) = args.iter().position(|a| a == "--pose-averaging") {
        let mut a = sfm_deepsfm::PoseAveragingOptions::default();
        if let Some(w) = args.get(i + 1).and_then(|v| v.parse::<f64>().ok()) {
            a.prior_weight = w;
        }
        options.pose_averaging = Some(a);
    }
    // `--min-confidence C`, `--confidence-window N`: the learned output's confidence (RefineOptions).
    if let Some(i) = args.iter().position(|a| a == "--min-confidence") {
        options.min_learned_confidence = args.get(i + 1).map_or("", String::as_str).parse()?;
    }
    if let Some(i) = args.iter().position(|a| a == "--confidence-window") {
        options.learned_confidence_window = args.get(i + 1).map_or("", String::as_str).parse()?;
    }
    // `--max-log-change R`: the bound on the learned iterations after the first (`inf`: none).
    if let Some(i) = args.iter().position(|a| a == "--max-log-change") {
        options.learned_max_log_change = args.get(i + 1).map_or("", String::as_str).parse()?;
    }
    // `--pose-depth-profile STEPS,LOG_RANGE`: score each pose hypothesis at its best depth scale.
    if let (Some(pose), Some(spec)) = (
        options.pose.as_mut(),
        arg(args, "--pose-depth-profile", String::new())
            .split_once(',')
            .and_then(|(n, r)| Some((n.parse::<usize>().ok()?, r.parse::<f64>().ok()?))),
    ) {
        pose.depth_profile = sfm_deepsfm::DepthProfile {
            steps: spec.0,
            log_range: spec.1,
        };
    }
    // `--pose-one-way`: the pose search warps only the sources into the reference; `--pose-no-orbit`: it
    // searches the six axes alone.
    if let Some(pose) = options.pose.as_mut() {
        pose.both_directions = !args.iter().any(|a| a == "--pose-one-way");
        pose.orbit_axes = !args.iter().any(|a| a == "--pose-no-orbit");
        // `--pose-grid HYPOTHESES,ROUNDS,RANGE_DEG`: the search's grid per axis.
        let grid = arg(args, "--pose-grid", String::new());
        let parts: Vec<&str> = grid.split(',').collect();
        match parts[..] {
            [""] => {}
            [h, r, d] => {
                pose.hypotheses = h.parse()?;
                pose.rounds = r.parse()?;
                pose.rotation_range_deg = d.parse()?;
            }
            _ => {
                return Err(
                    format!("--pose-grid {grid}: expected HYPOTHESES,ROUNDS,RANGE_DEG").into(),
                )
            }
        }
    }
    // Ablations of the classical iteration: its geometric weight, and its readout.
    options.sweep.geometric_weight = arg(args, "--geo-weight", options.sweep.geometric_weight);
    if arg(args, "--readout", "wta".to_string()) == "soft" {
        options.refine_readout.soft_temperature = Some(0.05);
    }
    if args.iter().any(|a| a == "--no-local") {
        options.local_search = None;
    }
    options.local_search = options
        .local_search
        .map(|l| sfm_deepsfm::LocalSearchOptions {
            half_range_planes: arg(args, "--local-half-range", l.half_range_planes),
            num_hypotheses: arg(args, "--local-hypotheses", l.num_hypotheses),
        });
    Ok(options)
}

/// The learned networks (with `--refiner learned`) and whether their pose subnet runs (`--poses`).
fn networks(
    args: &[String],
    learned: bool,
) -> Result<(Option<sfm::reconstruct::LoadedNetworks>, bool), Box<dyn std::error::Error>> {
    let weights: Option<PathBuf> = args
        .iter()
        .position(|a| a == "--weights")
        .and_then(|i| args.get(i + 1))
        .map(PathBuf::from);
    let mut nets = if learned {
        Some(sfm::reconstruct::load_networks(weights.as_deref())?)
    } else {
        None
    };
    // `--pose-rounds N`: the pose subnet's passes per iteration (`PoseNetConfig::rounds`).
    if let (Some(sfm::reconstruct::LoadedNetworks { nets: n, .. }), Some(w)) = (
        nets.as_mut(),
        args.iter().position(|a| a == "--pose-rounds"),
    ) {
        let rounds: usize = args.get(w + 1).map_or("", String::as_str).parse()?;
        n.config.pose.rounds = rounds.max(1);
    }
    // `sfm reconstruct --poses FILE --pose-subnet`: the pose subnet runs only where poses are refined.
    let pose_subnet = args.iter().any(|a| a == "--poses");
    if pose_subnet && nets.as_ref().is_some_and(|n| !n.pose_trained) {
        eprintln!("note: the weights' pose subnet is untrained (its `trained` metadata)");
    }
    Ok((nets, pose_subnet))
}

/// Depth scores after the initial sweep and iterations 1, 2, 4, 6: on every pixel, on the pixels shared
/// with the sweep, and against the sweep with its holes filled.
fn iteration_table(out: &RefineOutput, truths: &[DepthMap], iterations: usize) {
    // Like for like: iteration k and the initial sweep scored on the pixels both have (an iteration both
    // adds pixels and drops some).
    let on_common_pixels = |maps: &[DepthMap], other: &[DepthMap]| -> Vec<DepthMap> {
        maps.iter()
            .zip(other)
            .map(|(d, o)| DepthMap {
                depth: d
                    .depth
                    .iter()
                    .zip(&o.depth)
                    .map(|(&x, &y)| if DepthMap::is_valid_value(y) { x } else { 0.0 })
                    .collect(),
                ..d.clone()
            })
            .collect()
    };
    // At equal coverage: the initial sweep with its holes push-pull filled (what the learned net is centred
    // on), scored on iteration k's pixels.
    let filled: Vec<DepthMap> = out.history[0]
        .iter()
        .map(|d| DepthMap {
            depth: sfm_deepsfm::nn::fill::fill_holes(&d.depth, d.width as usize, d.height as usize)
                .unwrap_or_else(|| d.depth.clone()),
            ..d.clone()
        })
        .collect();
    println!("| iteration | abs_rel | log-RMSE | delta < 1.25 | coverage | abs_rel on the pixels it shares with the sweep: it / sweep (coverage) | the sweep with its holes filled, on its pixels |");
    println!("|---|---|---|---|---|---|---|");
    for k in [0usize, 1, 2, 4, 6]
        .into_iter()
        .filter(|k| *k <= iterations)
    {
        let Some(d) = sfm::eval::depth_scores(&out.history[k], truths, 1.0) else {
            continue;
        };
        let s = &d.median_scaled;
        let (hk, h0) = (&out.history[k], &out.history[0]);
        let it = sfm::eval::depth_scores(&on_common_pixels(hk, h0), truths, 1.0);
        let sweep = sfm::eval::depth_scores(&on_common_pixels(h0, hk), truths, 1.0);
        let same = match (it, sweep) {
            (Some(a), Some(b)) => format!(
                "{:.4} / {:.4} ({:.3})",
                a.median_scaled.abs_rel, b.median_scaled.abs_rel, a.coverage
            ),
            _ => "-".to_string(),
        };
        let filled_here = sfm::eval::depth_scores(&on_common_pixels(&filled, hk), truths, 1.0)
            .map_or("-".to_string(), |f| {
                format!("{:.4}", f.median_scaled.abs_rel)
            });
        println!(
            "| {} | {:.4} | {:.4} | {:.4} | {:.3} | {same} | {filled_here} |",
            if k == 0 {
                "initial sweep".to_string()
            } else {
                k.to_string()
            },
            s.abs_rel,
            s.log_rmse,
            s.delta[0],
            d.coverage,
        );
    }
}

/// Per frame and iteration: its abs_rel and the mean ZNCC at its depth against the loop's sources.
fn per_frame_table(
    out: &RefineOutput,
    sparse: &Reconstruction,
    truths: &[DepthMap],
    sources: usize,
    sweep: &SweepOptions,
) {
    println!("| frame | sources | abs_rel per iteration | mean ZNCC at its depth per iteration |");
    println!("|---|---|---|---|");
    for (i, f) in out.frames.iter().enumerate() {
        let source_ids = sfm_deepsfm::select_sources(sparse, f.view_id, sources);
        let srcs: Vec<&sfm_deepsfm::Frame> = source_ids
            .iter()
            .filter_map(|id| out.frames.iter().find(|g| g.view_id == *id))
            .collect();
        let mut errors = Vec::new();
        let mut scores = Vec::new();
        for maps in &out.history {
            let d = &maps[i];
            errors.push(
                sfm::eval::depth_scores(std::slice::from_ref(d), &truths[i..=i], 1.0)
                    .map_or("-".to_string(), |s| {
                        format!("{:.4}", s.median_scaled.abs_rel)
                    }),
            );
            let inverse: Vec<f32> = d
                .depth
                .iter()
                .map(|&z| {
                    if DepthMap::is_valid_value(z) {
                        1.0 / z
                    } else {
                        0.0
                    }
                })
                .collect();
            let volume = sfm_deepsfm::depth_cost_volume(
                f,
                &srcs,
                None,
                sfm_deepsfm::Slices::AroundInverseDepth {
                    base: &inverse,
                    offsets: &[0.0],
                },
                sweep,
            );
            let seen: Vec<f64> = volume
                .scores
                .iter()
                .filter(|x| x.is_finite())
                .map(|&x| f64::from(x))
                .collect();
            scores.push(format!(
                "{:.3}",
                seen.iter().sum::<f64>() / seen.len().max(1) as f64
            ));
        }
        let names: Vec<String> = srcs.iter().map(|g| g.name.clone()).collect();
        println!(
            "| {} | {} | {} | {} |",
            f.name,
            names.join(", "),
            errors.join(" / "),
            scores.join(" / ")
        );
    }
}

/// Depth scores near true depth edges apart from the rest.
fn edge_split_table(out: &RefineOutput, truths: &[DepthMap], iterations: usize) {
    // Pixels within 2 px of a true depth step of more than 2 % against the rest, at the working
    // resolution (every iteration's maps have the initial sweep's size).
    let small_truths: Vec<DepthMap> = out.history[0]
        .iter()
        .zip(truths)
        .map(|(d, t)| t.resized_nearest(d.width, d.height))
        .collect();
    let near_edge: Vec<Vec<bool>> = small_truths
        .iter()
        .map(|g| {
            let (w, h) = (g.width as usize, g.height as usize);
            let at = |x: usize, y: usize| f64::from(g.depth[y * w + x]);
            let mut step = vec![false; w * h];
            for y in 0..h {
                for x in 0..w {
                    let c = at(x, y);
                    let right = (x + 1 < w).then(|| at(x + 1, y));
                    let down = (y + 1 < h).then(|| at(x, y + 1));
                    step[y * w + x] = [right, down]
                        .into_iter()
                        .flatten()
                        .any(|n| c <= 0.0 || n <= 0.0 || (n / c).ln().abs() > 0.02);
                }
            }
            (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as i64, (i / w) as i64);
                    (-2..=2i64).any(|dy| {
                        (-2..=2i64).any(|dx| {
                            let (xx, yy) = (x + dx, y + dy);
                            xx >= 0
                                && yy >= 0
                                && (xx as usize) < w
                                && (yy as usize) < h
                                && step[yy as usize * w + xx as usize]
                        })
                    })
                })
                .collect()
        })
        .collect();
    let masked = |maps: &[DepthMap], keep_edge: bool| -> Vec<DepthMap> {
        maps.iter()
            .zip(&near_edge)
            .map(|(d, m)| DepthMap {
                depth: d
                    .depth
                    .iter()
                    .zip(m)
                    .map(|(&v, &e)| if e == keep_edge { v } else { 0.0 })
                    .collect(),
                ..d.clone()
            })
            .collect()
    };
    let share = near_edge.iter().flatten().filter(|e| **e).count() as f64
        / near_edge.iter().map(Vec::len).sum::<usize>().max(1) as f64;
    println!("| iteration | abs_rel near true depth edges ({:.0} % of pixels) / coverage | elsewhere / coverage |", share * 100.0);
    println!("|---|---|---|");
    for k in [0usize, 1, 2, 4, 6]
        .into_iter()
        .filter(|k| *k <= iterations)
    {
        let cell = |edge: bool| {
            sfm::eval::depth_scores(
                &masked(&out.history[k], edge),
                &masked(&small_truths, edge),
                1.0,
            )
            .map_or("-".to_string(), |d| {
                format!("{:.4} / {:.3}", d.median_scaled.abs_rel, d.coverage)
            })
        };
        println!("| {k} | {} | {} |", cell(true), cell(false));
    }
}
