//! Runs a parsed command line: sets up threads and logging, dispatches to the library, prints summaries.

use std::io::Write;

use crate::args::{Cli, Command, PipelineArgs, StageArgs};
use crate::error::Result;
use crate::photos::CameraOptions;
use crate::progress::ProgressMode;
use crate::reconstruct::{reconstruct, ReconstructOptions, Stage};
use crate::synth::{prepare_output, render_options, synth, SynthOptions};
use sfm_core::synthetic::SceneOptions;

/// Runs the command.
///
/// # Errors
/// The command's error; the binary prints it once and exits with [`crate::Error::exit_code`].
pub fn run(cli: Cli) -> Result<()> {
    let level = if cli.quiet {
        tracing::Level::ERROR
    } else {
        match cli.verbose {
            0 => tracing::Level::WARN,
            1 => tracing::Level::INFO,
            _ => tracing::Level::DEBUG,
        }
    };
    // Fails only when a subscriber is already installed (tests calling `run` twice): keep that one.
    let json = cli.json_output();
    let log = tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_max_level(level)
        .with_target(false)
        .without_time();
    let _ = if json {
        // {"level":"WARN","message":"..."}: one object per line, as the progress lines are.
        log.json().flatten_event(true).try_init()
    } else {
        log.try_init()
    };
    if let Some(n) = cli.threads {
        // Fails only if a pool was already built (e.g. twice in one process); the first one stays.
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global();
    }
    match cli.command {
        Command::Reconstruct(a) => {
            let mut options = pipeline_options(&a.pipeline, cli.quiet)?;
            options.outputs = a.output;
            options.workspace = a.workspace;
            let out = reconstruct(&a.photos, &options)?;
            if json {
                print_json_summary("reconstruct", &out);
            } else if !cli.quiet {
                let r = &out.report;
                eprintln!(
                    "sfm reconstruct: {}/{} images registered, {} sparse points, {} fused points in {:.1} s; workspace {}",
                    r.registered,
                    r.images,
                    r.sparse_points,
                    r.fused_points,
                    r.total_seconds,
                    out.workspace.display()
                );
                if !r.skipped.is_empty() || !r.unregistered.is_empty() {
                    let count = |n: usize, what: &str| {
                        format!("{n} {what}{}", if n == 1 { "" } else { "s" })
                    };
                    eprintln!(
                        "  {} skipped, {} not registered (warnings above; report.json lists them)",
                        count(r.skipped.len(), "file"),
                        count(r.unregistered.len(), "image")
                    );
                }
                for w in &out.written {
                    eprintln!("  wrote {}", w.display());
                }
            }
            Ok(())
        }
        Command::Features(a) => stage(a, Stage::Features, cli.quiet, json),
        Command::Match(a) => stage(a, Stage::Match, cli.quiet, json),
        Command::Init(a) => stage(a, Stage::Init, cli.quiet, json),
        Command::Refine(a) => stage(a, Stage::Refine, cli.quiet, json),
        Command::Fuse(a) => stage(a, Stage::Fuse, cli.quiet, json),
        Command::Mesh(a) => stage(a, Stage::Mesh, cli.quiet, json),
        Command::Eval(a) => {
            let e = crate::eval::evaluate(&a.workspace, &a.gt)?;
            let json = serde_json::to_string_pretty(&e).map_err(|err| crate::Error::Output {
                path: "stdout".into(),
                reason: err.to_string(),
            })?;
            // A closed pipe (`| head`) is not an error worth a panic.
            let _ = writeln!(std::io::stdout(), "{json}");
            Ok(())
        }
        Command::Export(a) => export_command(&a, cli.quiet),
        Command::Weights(w) => weights_command(w),
        Command::Synth(a) => {
            prepare_output(&a.output)?;
            let options = SynthOptions {
                scene: a.scene,
                capture: SceneOptions {
                    views: a.views,
                    width: a.width,
                    height: a.height,
                    focal_px: a.focal,
                    seed: a.seed,
                    orbit_arc_deg: a.arc,
                    render: render_options(a.supersampling, a.noise, a.specular),
                    exposure_jitter: a.exposure_jitter,
                },
            };
            let s = synth(&options, &a.output)?;
            if !cli.quiet {
                eprintln!(
                    "sfm synth: {} views of {} ({} triangles) written to {} in {:.2} s",
                    s.views,
                    options.scene,
                    s.triangles,
                    a.output.display(),
                    s.seconds
                );
            }
            Ok(())
        }
    }
}

fn pipeline_options(a: &PipelineArgs, quiet: bool) -> Result<ReconstructOptions> {
    Ok(ReconstructOptions {
        force: a.force,
        recursive: a.recursive,
        cameras: CameraOptions {
            intrinsics: a.intrinsics,
            model: a.camera_model,
            single_camera: a.single_camera,
            camera_per_folder: a.camera_per_folder,
        },
        poses: a.poses.clone(),
        fixed_poses: a.fixed_poses,
        masks: a.masks.clone(),
        gps_prior: a.gps_prior,
        matching: a.matching,
        mapper: a.mapper,
        image_list: a.image_list.as_deref().map(read_image_list).transpose()?,
        max_image_size: a.max_image_size,
        quality: a.quality,
        iterations: a.iterations,
        refiner: a.refiner,
        weights: a.weights.clone(),
        min_confidence: a.min_confidence,
        pose_subnet: a.pose_subnet,
        seed: a.seed,
        progress: if quiet && a.progress == ProgressMode::Auto {
            ProgressMode::None
        } else {
            a.progress
        },
        ..Default::default()
    })
}

/// The photo names of an `--image-list` file: one per line, blank lines and `#` comments skipped.
fn read_image_list(path: &std::path::Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(path).map_err(|e| crate::Error::Input {
        path: path.to_path_buf(),
        reason: format!("cannot read the image list ({e})"),
    })?;
    let names: Vec<String> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(String::from)
        .collect();
    if names.is_empty() {
        return Err(crate::Error::Input {
            path: path.to_path_buf(),
            reason: "the image list names no photo".into(),
        });
    }
    Ok(names)
}

/// Prints the command's error once: `error: ...`, or with `--progress json` a JSON line
/// `{"level":"ERROR","message":"...","exit_code":N}`.
pub fn print_error(e: &crate::Error, json: bool) {
    if json {
        let line = serde_json::json!({
            "level": "ERROR",
            "message": e.to_string(),
            "exit_code": e.exit_code(),
        });
        eprintln!("{line}");
    } else {
        eprintln!("error: {e}");
    }
}

/// The last line of a `--progress json` run: `{"done":"reconstruct","registered":..,"images":..,
/// "sparse_points":..,"fused_points":..,"seconds":..,"workspace":..,"written":[..]}`.
fn print_json_summary(command: &str, out: &crate::reconstruct::Outputs) {
    let r = &out.report;
    let line = serde_json::json!({
        "done": command,
        "registered": r.registered,
        "images": r.images,
        "sparse_points": r.sparse_points,
        "fused_points": r.fused_points,
        "seconds": (r.total_seconds * 10.0).round() / 10.0,
        "workspace": out.workspace.display().to_string(),
        "written": out.written.iter().map(|w| w.display().to_string()).collect::<Vec<_>>(),
    });
    eprintln!("{line}");
}

/// Runs a stage subcommand: the pipeline on the workspace up to `until`.
fn stage(a: StageArgs, until: Stage, quiet: bool, json: bool) -> Result<()> {
    let photos = match a.photos {
        Some(p) => p,
        None => crate::workspace::recorded_photos(&a.workspace)?,
    };
    let mut options = pipeline_options(&a.pipeline, quiet)?;
    options.workspace = Some(a.workspace.clone());
    options.until = Some(until);
    let out = reconstruct(&photos, &options)?;
    if json {
        print_json_summary(until.name(), &out);
    } else if !quiet {
        let done: Vec<String> = out
            .report
            .stages
            .iter()
            .map(|s| format!("{}{}", s.name, if s.reused { " (reused)" } else { "" }))
            .collect();
        eprintln!(
            "sfm {}: {} in {}",
            until.name(),
            done.join(", "),
            out.workspace.display()
        );
    }
    Ok(())
}

fn weights_command(command: crate::args::WeightsCommand) -> Result<()> {
    use crate::args::WeightsCommand;
    use sfm_deepsfm::nn::weights::save_weights;
    use sfm_deepsfm::nn::Networks;
    let device = candle_core::Device::Cpu;
    match command {
        WeightsCommand::Inspect { file } => {
            let (_, info) = Networks::load(&file, &device)?;
            let json = serde_json::to_string_pretty(&info).map_err(|e| crate::Error::Output {
                path: file.clone(),
                reason: e.to_string(),
            })?;
            // A closed pipe (`| head`) is not an error worth a panic.
            let _ = writeln!(std::io::stdout(), "{json}");
            Ok(())
        }
        WeightsCommand::Convert {
            depth,
            pose,
            output,
        } => {
            let nets = Networks::load_official(&depth, &pose, &device)?;
            // Re-read the checked tensors under their sfm names and write them with the configuration.
            let mut tensors = std::collections::BTreeMap::new();
            for (prefix, path) in [("depth", &depth), ("pose", &pose)] {
                for (k, v) in sfm_deepsfm::nn::weights::read_state_dict(path, &device)? {
                    if k.ends_with("num_batches_tracked") {
                        continue;
                    }
                    let k = k.strip_prefix("module.").unwrap_or(&k).to_string();
                    let v =
                        v.to_dtype(candle_core::DType::F32)
                            .map_err(|e| crate::Error::Input {
                                path: path.clone(),
                                reason: e.to_string(),
                            })?;
                    tensors.insert(format!("{prefix}.{k}"), v);
                }
            }
            let mut meta = std::collections::BTreeMap::new();
            meta.insert(
                "converted_from".into(),
                format!("{} + {}", depth.display(), pose.display()),
            );
            save_weights(&output, &tensors, &nets.config, &meta)?;
            eprintln!(
                "wrote {} ({} + {} parameters, official configuration)",
                output.display(),
                nets.depth_parameters(),
                nets.pose_parameters()
            );
            Ok(())
        }
    }
}

/// `sfm export`: the workspace's model at the photos' resolution, as COLMAP text or binary, and/or
/// COLMAP's undistorted dense workspace.
fn export_command(a: &crate::args::ExportArgs, quiet: bool) -> Result<()> {
    let dir = crate::eval::model_dir(&a.workspace);
    let model = sfm_core::io::colmap::read_model(&dir).map_err(|e| crate::Error::Input {
        path: dir.clone(),
        reason: format!("no readable model in the workspace ({e})"),
    })?;
    let photos = a
        .photos
        .clone()
        .or_else(|| crate::workspace::recorded_photos(&a.workspace).ok());
    let model = match &photos {
        Some(p) => crate::export::at_photo_resolution(&model, p)?,
        None => model,
    };
    if let Some(out) = &a.colmap {
        crate::export::write_model(&model, out, a.binary)?;
    }
    let mut undistorted = 0;
    if let Some(out) = &a.undistorted {
        let Some(p) = &photos else {
            return Err(crate::Error::Input {
                path: a.workspace.clone(),
                reason: "--undistorted needs the photos: the workspace records no photo folder; pass --photos DIR".into(),
            });
        };
        undistorted = crate::export::write_undistorted(&model, p, out, a.binary)?;
    }
    if !quiet {
        eprintln!(
            "sfm export: {} images, {} points from {}{}{}",
            model.num_registered(),
            model.points.len(),
            dir.display(),
            match (&photos, &a.colmap) {
                (Some(_), Some(c)) => format!(", at the photos' resolution, to {}", c.display()),
                (None, Some(c)) => format!(
                    ", at the model's resolution (no photo folder known), to {}",
                    c.display()
                ),
                (_, None) => String::new(),
            },
            a.undistorted
                .as_ref()
                .map(|u| format!("; {undistorted} undistorted images to {}", u.display()))
                .unwrap_or_default()
        );
    }
    Ok(())
}
