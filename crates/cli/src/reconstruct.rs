//! `sfm::reconstruct`: photos to poses, depth maps, a fused point cloud and a mesh, through a resumable
//! workspace. Stages: load → features → match (putative + verified) → init (incremental SfM, or
//! triangulation of known poses) → refine (plane sweep + DeepSFM-style iterations) → fuse → mesh → export.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;
use sfm_core::io::colmap::{read_text_model, write_text_model};
use sfm_core::io::depth_png::write_depth_preview;
use sfm_core::io::features::{read_features, read_verified, write_features, write_verified};
use sfm_core::io::npy::{read_depth_npy, write_npy_f32};
use sfm_core::{Camera, DepthMap, Features, ImageF32, Reconstruction, VerifiedPair, ViewId};
use sfm_deepsfm::nn::weights::DEFAULT_WEIGHTS;
use sfm_deepsfm::nn::Networks;
use sfm_deepsfm::{refine_with, Aggregator, Frame, IterationReport, RefineOptions};
use sfm_fusion::{
    fuse_depth_maps, mesh_depth_maps, write_gltf_mesh, write_ply, FusionOptions, FusionView,
    PlyFormat, TsdfOptions,
};
use sfm_init::{triangulate_known_poses, IntrinsicsRefinement, MapperOptions};

use crate::error::{Error, Result};
use crate::known_poses::{use_known_cameras, KnownPosesFile, PhotoSize};
use crate::photos::{assign_cameras, list_photos, load_photos, view_stem, CameraOptions, Photo};
use crate::progress::{Progress, ProgressMode};
use crate::sparse::{
    extract_features, map_views, mapper_input, match_features, matches_of, verify_matches,
    working_images, SparseOptions,
};
use crate::workspace::{check_writable, stage_key, InputRecord, Workspace};

/// Presets of resolution, depth planes and iterations.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub enum Quality {
    /// Fast preview: features at 640 px, depth at 256 px, 48 planes, 1 iteration.
    Draft,
    /// Default: features at 1024 px, depth at 320 px, 64 planes, 2 iterations.
    #[default]
    Medium,
    /// Features at 1600 px, depth at 640 px, 96 planes, 3 iterations.
    High,
}

impl std::str::FromStr for Quality {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "draft" => Ok(Self::Draft),
            "medium" => Ok(Self::Medium),
            "high" => Ok(Self::High),
            _ => Err(format!("unknown quality {s:?} (draft, medium or high)")),
        }
    }
}

impl Quality {
    fn feature_size(self) -> u32 {
        match self {
            Self::Draft => 640,
            Self::Medium => 1024,
            Self::High => 1600,
        }
    }
    fn depth_size(self) -> u32 {
        match self {
            Self::Draft => 256,
            Self::Medium => 320,
            Self::High => 640,
        }
    }
    fn planes(self) -> usize {
        match self {
            Self::Draft => 48,
            Self::Medium => 64,
            Self::High => 96,
        }
    }
    fn iterations(self) -> usize {
        match self {
            Self::Draft => 1,
            Self::Medium => 2,
            Self::High => 3,
        }
    }
}

/// The refinement stage's aggregator.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub enum Refiner {
    /// Fixed ZNCC features and the geometric-consistency term (no weights).
    #[default]
    Classical,
    /// The learned DeepSFM networks (`--weights`, or the embedded `lite` weights).
    Learned,
}

impl std::str::FromStr for Refiner {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "classical" => Ok(Self::Classical),
            "learned" => Ok(Self::Learned),
            _ => Err(format!("unknown refiner {s:?} (learned or classical)")),
        }
    }
}

/// The stages, in order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize)]
pub enum Stage {
    /// Keypoints and descriptors.
    Features,
    /// Putative matching and verification.
    Match,
    /// Incremental SfM.
    Init,
    /// Depth maps (and refined poses).
    Refine,
    /// Fused point cloud.
    Fuse,
    /// Mesh.
    Mesh,
}

impl Stage {
    /// The stage's name (as in `report.json` and the subcommands).
    pub fn name(self) -> &'static str {
        match self {
            Self::Features => "features",
            Self::Match => "match",
            Self::Init => "init",
            Self::Refine => "refine",
            Self::Fuse => "fuse",
            Self::Mesh => "mesh",
        }
    }
}

/// Options of [`reconstruct`]. `Default` is what `sfm reconstruct PHOTOS -o OUT` uses.
#[derive(Clone, Debug, Default)]
pub struct ReconstructOptions {
    /// Outputs, by extension: `.ply` point cloud, `.glb`/`.gltf` mesh (none: only the workspace).
    pub outputs: Vec<PathBuf>,
    /// Workspace folder (default: the first output without extension + `.sfm`, else `PHOTOS.sfm`).
    pub workspace: Option<PathBuf>,
    /// Redo every stage.
    pub force: bool,
    /// Include subfolders of the photo folder.
    pub recursive: bool,
    /// Cameras and intrinsics.
    pub cameras: CameraOptions,
    /// Known poses: a COLMAP text model folder or a `cameras.json` ([`crate::known_poses`]); SfM is
    /// skipped. The points are triangulated at these poses, then (unless `fixed_poses`) a bundle adjustment
    /// moves the poses too (the first view and the scale held) and the refine stage's pose search runs
    /// after each depth update. A COLMAP model's cameras, or a cameras.json's per-image intrinsics (scaled
    /// to the working size), replace the assigned ones unless `cameras.intrinsics` is given, and are held.
    pub poses: Option<PathBuf>,
    /// Hold the known poses as given (default false).
    pub fixed_poses: bool,
    /// Largest image side for features and SfM (default: the quality preset's).
    pub max_image_size: Option<u32>,
    /// Quality preset.
    pub quality: Quality,
    /// Refinement iterations (default: the preset's; 0 keeps the plane-sweep depth).
    pub iterations: Option<usize>,
    /// Refiner.
    pub refiner: Refiner,
    /// Weights for the learned refiner.
    pub weights: Option<PathBuf>,
    /// The learned refiner's confidence threshold (default: `RefineOptions`'s, 0.8; 0 keeps every
    /// pixel).
    pub min_confidence: Option<f32>,
    /// With the learned refiner and known poses refined: the weights' pose subnet refines them instead
    /// of the classical pose search on the net's depths (default false: the search, which is better on
    /// bundle-adjusted poses; the subnet is for poses about a degree off, MODEL.md).
    pub pose_subnet: bool,
    /// Seed of every randomised step.
    pub seed: u64,
    /// Progress display.
    pub progress: ProgressMode,
    /// Stop after this stage (the stage subcommands); `None` runs everything asked by the outputs.
    pub until: Option<Stage>,
}

/// One stage in the report.
#[derive(Clone, Debug, Default, Serialize)]
pub struct StageReport {
    /// Stage name.
    pub name: String,
    /// Wall time of this run, seconds (near zero when reused).
    pub seconds: f64,
    /// Reused from an earlier run.
    pub reused: bool,
}

/// `report.json`: timings and counts.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Report {
    /// Stages in order.
    pub stages: Vec<StageReport>,
    /// Images used.
    pub images: usize,
    /// Files skipped, with the reason.
    pub skipped: Vec<(String, String)>,
    /// Keypoints over all images.
    pub keypoints: usize,
    /// Pairs matched.
    pub putative_pairs: usize,
    /// Pairs that passed verification.
    pub verified_pairs: usize,
    /// Whether the sparse model comes from the mapper's run on guided re-matches (the first left images
    /// unregistered or explained too little; [`crate::sparse::GuidedMatching::WhenUnregistered`]).
    pub guided_rematch: bool,
    /// Whether the sparse model comes from the mapper's run on features with a simulated tilt (the earlier
    /// models left images unregistered or explained too little;
    /// [`crate::sparse::SparseOptions::tilt_when_unregistered`]).
    pub tilt_rematch: bool,
    /// Registered images.
    pub registered: usize,
    /// Images that could not be registered.
    pub unregistered: Vec<String>,
    /// Sparse points.
    pub sparse_points: usize,
    /// Reprojection RMSE of the sparse model, pixels.
    pub reprojection_rmse_px: Option<f64>,
    /// Refinement iterations (the initial sweep first).
    pub refinement: Vec<IterationReport>,
    /// Fused points.
    pub fused_points: usize,
    /// Mesh triangles.
    pub mesh_triangles: usize,
    /// Total wall time, seconds.
    pub total_seconds: f64,
}

/// What a run produced.
#[derive(Clone, Debug)]
pub struct Outputs {
    /// The workspace folder.
    pub workspace: PathBuf,
    /// The report (also in `report.json`).
    pub report: Report,
    /// The sparse model (initial SfM).
    pub sparse: Reconstruction,
    /// The output files written.
    pub written: Vec<PathBuf>,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum OutputKind {
    Cloud,
    Mesh,
}

fn output_kind(path: &Path) -> Result<OutputKind> {
    match path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("ply") => Ok(OutputKind::Cloud),
        Some("glb" | "gltf") => Ok(OutputKind::Mesh),
        _ => Err(Error::Input {
            path: path.to_path_buf(),
            reason: "output must end in .ply (point cloud) or .glb/.gltf (mesh)".into(),
        }),
    }
}

/// Checks the outputs before any work: known extension, an existing writable folder.
fn check_outputs(outputs: &[PathBuf]) -> Result<Vec<OutputKind>> {
    outputs
        .iter()
        .map(|o| {
            let kind = output_kind(o)?;
            let dir = o
                .parent()
                .filter(|d| !d.as_os_str().is_empty())
                .unwrap_or(Path::new("."));
            if !dir.is_dir() {
                return Err(Error::Output {
                    path: o.clone(),
                    reason: format!("folder {} does not exist", dir.display()),
                });
            }
            check_writable(dir).map_err(|_| Error::Output {
                path: o.clone(),
                reason: format!("folder {} is not writable", dir.display()),
            })?;
            Ok(kind)
        })
        .collect()
}

/// The default workspace for `photos` and the outputs.
pub fn default_workspace(photos: &Path, outputs: &[PathBuf]) -> PathBuf {
    match outputs.first() {
        Some(o) => o.with_extension("sfm"),
        None => {
            let mut p = photos.as_os_str().to_owned();
            p.push(".sfm");
            PathBuf::from(p)
        }
    }
}

struct Timer<'a> {
    report: &'a mut Report,
}

impl Timer<'_> {
    fn record(&mut self, name: &str, start: Instant, reused: bool) -> f64 {
        let seconds = start.elapsed().as_secs_f64();
        self.report.stages.push(StageReport {
            name: name.into(),
            seconds,
            reused,
        });
        seconds
    }
}

/// The learned networks from `path` (an sfm `.safetensors` file) or the embedded default, with a hash of
/// the weights for the workspace key and whether the file's pose subnet was trained (its `trained`
/// metadata names "pose"; files without the entry, such as converted official weights, count as trained).
///
/// # Errors
/// [`Error::DeepSfm`] naming the file when it is unreadable, corrupt or of the wrong shape.
pub fn load_networks(path: Option<&Path>) -> Result<(Networks, String, bool)> {
    let device = sfm_deepsfm::nn::default_device();
    let (bytes, label) = match path {
        Some(p) => (
            std::fs::read(p).map_err(|e| Error::Input {
                path: p.to_path_buf(),
                reason: format!("cannot read weights: {e}"),
            })?,
            p.to_path_buf(),
        ),
        None => (
            DEFAULT_WEIGHTS.to_vec(),
            PathBuf::from("<embedded lite weights>"),
        ),
    };
    let hash = sfm_core::hash::hash_hex(&bytes);
    let (nets, info) = Networks::from_safetensors_bytes(&bytes, &label, &device)?;
    let pose_trained = info.trained("pose");
    tracing::info!(
        "refiner weights {} ({} config, {} + {} parameters)",
        label.display(),
        info.config,
        info.depth_parameters,
        info.pose_parameters
    );
    if !pose_trained {
        tracing::info!("the weights' pose subnet is untrained: known poses are refined by the classical pose search");
    }
    Ok((nets, hash, pose_trained))
}

/// Runs the whole pipeline on the photo folder `photos`.
///
/// # Errors
/// [`Error::Input`] for a bad folder, images, intrinsics or poses file; [`Error::Output`] for an output that
/// cannot be written (checked first); [`Error::Stage`] when SfM finds no overlapping pair; I/O errors.
pub fn reconstruct(photos: &Path, options: &ReconstructOptions) -> Result<Outputs> {
    let start = Instant::now();
    let kinds = check_outputs(&options.outputs)?;
    // Weights are checked before any work.
    let nets = match options.refiner {
        Refiner::Learned => {
            let nets = load_networks(options.weights.as_deref())?;
            if options.pose_subnet && !nets.2 {
                tracing::warn!("--pose-subnet: the weights' pose subnet is untrained, so the classical pose search refines the poses");
            }
            Some(nets)
        }
        Refiner::Classical => {
            if let Some(w) = &options.weights {
                tracing::warn!("{}: ignored with --refiner classical", w.display());
            }
            if options.pose_subnet {
                tracing::warn!("--pose-subnet: ignored with --refiner classical");
            }
            None
        }
    };
    let progress = Progress::new(options.progress);
    let paths = list_photos(photos, options.recursive)?;
    let ws_dir = options
        .workspace
        .clone()
        .unwrap_or_else(|| default_workspace(photos, &options.outputs));
    let mut ws = Workspace::open(&ws_dir, options.force)?;
    let mut report = Report::default();
    // Counts of the stages a resumed run reuses come from the previous report.
    let previous: serde_json::Value = std::fs::read(ws.dir.join("report.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default();
    let previous_count = |key: &str| previous[key].as_u64().unwrap_or(0) as usize;

    // Load.
    let t = Instant::now();
    let feature_size = options
        .max_image_size
        .unwrap_or(options.quality.feature_size());
    let (photos_loaded, skipped) = load_photos(photos, &paths, feature_size, &progress);
    for (p, why) in &skipped {
        tracing::warn!("skipping {}: {why}", p.display());
    }
    report.skipped = skipped
        .iter()
        .map(|(p, w)| (p.display().to_string(), w.clone()))
        .collect();
    if photos_loaded.len() < 2 {
        return Err(Error::Input {
            path: photos.to_path_buf(),
            reason: format!(
                "fewer than two readable images ({} of {} files could be read)",
                photos_loaded.len(),
                paths.len()
            ),
        });
    }
    report.images = photos_loaded.len();
    let (cameras, camera_of) = assign_cameras(&photos_loaded, &options.cameras)?;
    let poses_file = options
        .poses
        .as_deref()
        .map(KnownPosesFile::read)
        .transpose()?;
    // Poses given with intrinsics bring them (unless --intrinsics overrides them).
    let known_cameras = match (&poses_file, options.cameras.intrinsics) {
        (Some(file), None) => {
            let sizes: Vec<PhotoSize> = photos_loaded
                .iter()
                .map(|p| PhotoSize {
                    name: &p.name,
                    original: p.original_size,
                    working: (p.rgb.width, p.rgb.height),
                })
                .collect();
            file.cameras(&sizes)?
        }
        _ => Vec::new(),
    };
    let intrinsics_from_poses = known_cameras.iter().any(Option::is_some);
    let (cameras, camera_of) = if intrinsics_from_poses {
        use_known_cameras(&cameras, &camera_of, known_cameras)
    } else {
        (cameras, camera_of)
    };
    let intrinsics_known = options.cameras.intrinsics.is_some() || intrinsics_from_poses;
    ws.manifest.inputs = photos_loaded
        .iter()
        .map(|p| InputRecord {
            name: p.name.clone(),
            bytes: p.bytes,
            hash: p.hash.clone(),
        })
        .collect();
    ws.manifest.options = serde_json::json!({
        "max_image_size": feature_size,
        "quality": options.quality,
        "refiner": options.refiner,
        "seed": options.seed,
        "camera_model": format!("{:?}", options.cameras.model),
        "intrinsics": options.cameras.intrinsics.map(|k| [k.fx, k.fy, k.cx, k.cy]),
        "intrinsics_from_poses": intrinsics_from_poses,
        "single_camera": options.cameras.single_camera,
        "poses": options.poses.as_ref().map(|p| p.display().to_string()),
        "fixed_poses": options.fixed_poses,
        "photos_dir": std::path::absolute(photos).unwrap_or_else(|_| photos.to_path_buf()).display().to_string(),
    });
    Timer {
        report: &mut report,
    }
    .record("load", t, false);
    let images = working_images(&photos_loaded, &camera_of);
    let sparse_options = SparseOptions {
        mapper: MapperOptions {
            seed: options.seed,
            refine_intrinsics: if intrinsics_known {
                IntrinsicsRefinement::default()
            } else {
                IntrinsicsRefinement::focal_and_distortion()
            },
            ..Default::default()
        },
        ..Default::default()
    };

    // Features.
    let inputs_text = ws
        .manifest
        .inputs
        .iter()
        .map(|i| format!("{}:{}", i.name, i.hash))
        .collect::<Vec<_>>()
        .join(",");
    let features_key = stage_key(
        &inputs_text,
        &format!(
            "{feature_size} {:?} {:?} {:?}",
            sparse_options.features,
            options.cameras,
            intrinsics_from_poses.then_some(&cameras)
        ),
    );
    let t = Instant::now();
    let cached = ws.is_done("features", &features_key);
    let features: Vec<Features> = match cached
        .then(|| read_all_features(&ws, &photos_loaded))
        .flatten()
    {
        Some(f) => f,
        None => {
            let f = extract_features(&images, &sparse_options.features, &progress)?;
            for (p, feat) in photos_loaded.iter().zip(&f) {
                write_features(
                    &ws.path("features", &format!("{}.sift", view_stem(&p.name)))?,
                    feat,
                )?;
            }
            f
        }
    };
    report.keypoints = features.iter().map(|f| f.keypoints.len()).sum();
    let secs = Timer {
        report: &mut report,
    }
    .record("features", t, cached);
    ws.finish("features", &features_key, secs)?;
    if options.until == Some(Stage::Features) {
        return finish_run(ws, report, start, Reconstruction::default(), Vec::new());
    }

    // Match and verify.
    let match_key = stage_key(
        &features_key,
        &format!(
            "{:?} {:?} {:?}",
            sparse_options.pairs, sparse_options.matching, sparse_options.verify
        ),
    );
    let t = Instant::now();
    let cached = ws.is_done("match", &match_key);
    if cached {
        report.putative_pairs = previous_count("putative_pairs");
    }
    // A verified.bin of an older format does not read, so the pairs are verified again.
    let verified: Vec<VerifiedPair> = match cached
        .then(|| read_verified(&ws.dir.join("matches/verified.bin")).ok())
        .flatten()
    {
        Some(v) => v,
        None => {
            let putative = match_features(&features, &sparse_options, &progress);
            report.putative_pairs = putative.len();
            let v = verify_matches(
                &cameras,
                &camera_of,
                &features,
                &putative,
                &sparse_options,
                &progress,
            );
            write_verified(&ws.path("matches", "verified.bin")?, &v)?;
            v
        }
    };
    report.verified_pairs = verified.len();
    let secs = Timer {
        report: &mut report,
    }
    .record("match", t, cached);
    ws.finish("match", &match_key, secs)?;
    if options.until == Some(Stage::Match) {
        return finish_run(ws, report, start, Reconstruction::default(), Vec::new());
    }
    if verified.is_empty() {
        return Err(Error::Stage {
            stage: "match",
            reason: format!(
                "no two of the {} images overlap (no pair passed geometric verification)",
                images.len()
            ),
        });
    }

    // Init.
    let known = match &poses_file {
        Some(file) => {
            let names: Vec<&str> = photos_loaded.iter().map(|p| p.name.as_str()).collect();
            if options.fixed_poses && !intrinsics_known {
                // Measured on the example photos with our SfM's own poses: 10938 fused points from the
                // prior focal length (1.2 x width), 196789 with --intrinsics.
                tracing::warn!(
                    "--fixed-poses without intrinsics: the poses are held, so a focal length from EXIF \
                     or the prior that does not match them is not corrected; give --intrinsics, or \
                     \"intrinsics\" per image in the cameras.json"
                );
            }
            Some(file.poses(&names)?)
        }
        None => None,
    };
    let refine_known = known.is_some() && !options.fixed_poses;
    let init_key = stage_key(
        &match_key,
        &format!(
            "{:?} {refine_known} {:?}",
            sparse_options.mapper,
            known.as_ref().map(|k| k
                .iter()
                .map(|(v, p)| (*v, p.to_matrix3x4()))
                .collect::<Vec<_>>())
        ),
    );
    let t = Instant::now();
    let cached = ws.is_done("init", &init_key);
    if cached {
        report.guided_rematch = previous["guided_rematch"].as_bool().unwrap_or(false);
        report.tilt_rematch = previous["tilt_rematch"].as_bool().unwrap_or(false);
    }
    let sparse: Reconstruction = match cached
        .then(|| read_text_model(&ws.dir.join("sparse")).ok())
        .flatten()
    {
        Some(r) => r,
        None => {
            let sr = match &known {
                Some(poses) => {
                    let input = mapper_input(&images, &cameras, &features, matches_of(&verified));
                    let task = progress.stage("init", images.len());
                    let sr = triangulate_known_poses(
                        &input,
                        poses,
                        refine_known,
                        &sparse_options.mapper,
                    );
                    task.set(sr.reconstruction.num_registered());
                    sr
                }
                None => {
                    let (sr, rematch) = map_views(
                        &images,
                        &cameras,
                        &features,
                        verified,
                        &sparse_options,
                        &progress,
                    );
                    report.guided_rematch = rematch.guided;
                    report.tilt_rematch = rematch.tilted;
                    sr
                }
            };
            if sr.reconstruction.num_registered() < 2 {
                return Err(Error::Stage {
                    stage: "init",
                    reason: "no image pair could be reconstructed (too little overlap or parallax)"
                        .into(),
                });
            }
            write_text_model(&sr.reconstruction, &ws.dir.join("sparse"))?;
            // Continue from the file, as a resumed run does, so both give bit-identical results (the text
            // round trip renormalises quaternions).
            read_text_model(&ws.dir.join("sparse"))?
        }
    };
    report.registered = sparse.num_registered();
    report.unregistered = photos_loaded
        .iter()
        .filter(|p| {
            sparse
                .view_by_name(&p.name)
                .is_none_or(|(_, v)| v.cam_from_world.is_none())
        })
        .map(|p| p.name.clone())
        .collect();
    for name in &report.unregistered {
        tracing::warn!("{name}: could not be registered (shares too little with the other images)");
    }
    report.sparse_points = sparse.points.len();
    report.reprojection_rmse_px = sparse.reprojection_rmse_px();
    let secs = Timer {
        report: &mut report,
    }
    .record("init", t, cached);
    ws.finish("init", &init_key, secs)?;
    if options.until == Some(Stage::Init) {
        return finish_run(ws, report, start, sparse, Vec::new());
    }

    // Refine.
    let refine_options = RefineOptions {
        max_size: options.quality.depth_size(),
        iterations: options.iterations.unwrap_or(options.quality.iterations()),
        sweep: sfm_deepsfm::SweepOptions {
            num_planes: options.quality.planes(),
            ..Default::default()
        },
        // Known poses are refined (the classical P-CV search after each depth update; with the learned
        // refiner, its pose subnet instead when trained); our SfM's are already at 0.01-0.09 degrees.
        pose: refine_known.then(sfm_deepsfm::PoseSearchOptions::default),
        min_learned_confidence: options
            .min_confidence
            .unwrap_or(RefineOptions::default().min_learned_confidence),
        ..Default::default()
    };
    let refine_key = stage_key(
        &init_key,
        &format!(
            "{refine_options:?} {:?} {} {}",
            options.refiner,
            options.pose_subnet,
            nets.as_ref()
                .map_or(String::new(), |(_, hash, _)| hash.clone())
        ),
    );
    let t = Instant::now();
    let by_name: BTreeMap<&str, &Photo> =
        photos_loaded.iter().map(|p| (p.name.as_str(), p)).collect();
    let view_images: BTreeMap<ViewId, ImageF32> = sparse
        .views
        .iter()
        .filter_map(|(&id, v)| by_name.get(v.name.as_str()).map(|p| (id, p.rgb.clone())))
        .collect();
    let cached = ws.is_done("refine", &refine_key);
    if cached {
        report.refinement =
            serde_json::from_value(previous["refinement"].clone()).unwrap_or_default();
    }
    let (frames, depths) = match cached
        .then(|| read_refined(&ws, &view_images, &refine_options))
        .flatten()
    {
        Some(x) => x,
        None => {
            let frames_count = sparse
                .registered_views()
                .filter(|(id, _, _)| view_images.contains_key(id))
                .count();
            let task = progress.stage("refine", frames_count * (refine_options.iterations + 1));
            let aggregator = match &nets {
                // Like the classical search, the pose subnet runs only where poses are refined, and
                // only when asked: on bundle-adjusted poses the search is better.
                Some((n, _, trained)) => Aggregator::Learned {
                    nets: n,
                    pose: *trained && options.pose_subnet && refine_options.pose.is_some(),
                },
                None => Aggregator::Classical,
            };
            let out = refine_with(&sparse, &view_images, &refine_options, &aggregator, &|| {
                task.inc()
            })?;
            drop(task);
            write_text_model(&out.reconstruction, &ws.dir.join("refined"))?;
            for (f, d) in out.frames.iter().zip(&out.depths) {
                let stem = view_stem(&f.name);
                write_npy_f32(
                    &ws.path("depth", &format!("{stem}.npy"))?,
                    d.height as usize,
                    d.width as usize,
                    &d.depth,
                )?;
                write_depth_preview(d, &ws.path("depth", &format!("{stem}.png"))?)?;
            }
            report.refinement = out.iterations.clone();
            // Continue from the files, as a resumed run does.
            read_refined(&ws, &view_images, &refine_options).ok_or_else(|| Error::Stage {
                stage: "refine",
                reason: format!("cannot read back {}", ws.dir.join("refined").display()),
            })?
        }
    };
    ws.manifest.working = serde_json::json!({
        "depth_max_size": refine_options.max_size,
        "depth_cameras": frames.iter().map(|f| serde_json::json!({
            "name": f.name,
            "width": f.camera.width, "height": f.camera.height,
            "fx": f.camera.fx, "fy": f.camera.fy, "cx": f.camera.cx, "cy": f.camera.cy,
        })).collect::<Vec<_>>(),
    });
    let secs = Timer {
        report: &mut report,
    }
    .record("refine", t, cached);
    ws.finish("refine", &refine_key, secs)?;
    if options.until == Some(Stage::Refine) {
        return finish_run(ws, report, start, sparse, Vec::new());
    }

    // Fuse and mesh.
    let views: Vec<FusionView<'_>> = frames
        .iter()
        .zip(&depths)
        .map(|(f, d)| FusionView {
            camera: Camera::Pinhole(f.camera),
            cam_from_world: f.cam_from_world,
            depth: d,
            image: Some(&f.rgb),
        })
        .collect();
    // Two agreeing views suffice: every depth map already passed the multi-view consistency check. Measured
    // on the example orbit: F-score 0.69 with three views, 0.83 with two (precision 0.99 -> 0.92).
    let fusion_options = FusionOptions {
        min_views: 2,
        ..Default::default()
    };
    let fuse_key = stage_key(&refine_key, &format!("{fusion_options:?}"));
    let t = Instant::now();
    let ply_path = ws.dir.join("points.ply");
    let cached = ws.is_done("fuse", &fuse_key) && ply_path.is_file();
    if cached {
        report.fused_points = previous_count("fused_points");
    }
    if !cached {
        let task = progress.stage("fuse", 1);
        let cloud = fuse_depth_maps(&views, &fusion_options)?;
        report.fused_points = cloud.len();
        write_ply(&ply_path, &cloud, PlyFormat::BinaryLittleEndian)?;
        task.set(1);
    }
    let secs = Timer {
        report: &mut report,
    }
    .record("fuse", t, cached);
    ws.finish("fuse", &fuse_key, secs)?;
    if options.until == Some(Stage::Fuse) {
        return finish_run(ws, report, start, sparse, Vec::new());
    }
    let mut written = Vec::new();
    let mesh_path = ws.dir.join("mesh.glb");
    let tsdf = TsdfOptions {
        voxel_size: mesh_voxel_size(&views),
        ..TsdfOptions::default()
    };
    // The mesh of this run, kept for a `.gltf` output (which needs its own buffer file, not a copy).
    let mut mesh_built = None;
    if kinds.contains(&OutputKind::Mesh) || options.until == Some(Stage::Mesh) {
        let mesh_key = stage_key(&refine_key, &format!("{tsdf:?}"));
        let t = Instant::now();
        let cached = ws.is_done("mesh", &mesh_key) && mesh_path.is_file();
        if cached {
            report.mesh_triangles = previous_count("mesh_triangles");
        }
        if !cached {
            let task = progress.stage("mesh", 1);
            let mesh = mesh_depth_maps(&views, &tsdf)?;
            report.mesh_triangles = mesh.triangle_count();
            tracing::info!(
                "mesh: {} triangles at voxel {:?}",
                mesh.triangle_count(),
                tsdf.voxel_size
            );
            write_gltf_mesh(&mesh_path, &mesh)?;
            mesh_built = Some(mesh);
            task.set(1);
        }
        let secs = Timer {
            report: &mut report,
        }
        .record("mesh", t, cached);
        ws.finish("mesh", &mesh_key, secs)?;
    }
    for (o, kind) in options.outputs.iter().zip(&kinds) {
        let src = match kind {
            OutputKind::Cloud => &ply_path,
            OutputKind::Mesh => &mesh_path,
        };
        if *kind == OutputKind::Mesh
            && o.extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("gltf"))
        {
            // .gltf wants its own buffer file beside it: write it directly (meshing again only when the
            // mesh stage was reused from an earlier run).
            if mesh_built.is_none() {
                mesh_built = Some(mesh_depth_maps(&views, &tsdf)?);
            }
            if let Some(mesh) = &mesh_built {
                write_gltf_mesh(o, mesh)?;
            }
        } else {
            let bytes = std::fs::read(src).map_err(|e| sfm_core::Error::io(src, e))?;
            sfm_core::io::write_atomic(o, &bytes)?;
        }
        written.push(o.clone());
    }
    finish_run(ws, report, start, sparse, written)
}

/// Writes `report.json` and the manifest, and returns the outputs.
fn finish_run(
    mut ws: Workspace,
    mut report: Report,
    start: Instant,
    sparse: Reconstruction,
    written: Vec<PathBuf>,
) -> Result<Outputs> {
    report.total_seconds = start.elapsed().as_secs_f64();
    let bytes = serde_json::to_vec_pretty(&report).map_err(|e| Error::Output {
        path: ws.dir.join("report.json"),
        reason: e.to_string(),
    })?;
    sfm_core::io::write_atomic(&ws.dir.join("report.json"), &bytes)?;
    ws.save()?;
    Ok(Outputs {
        workspace: ws.dir.clone(),
        report,
        sparse,
        written,
    })
}

/// Voxel side of the mesh: twice the median pixel footprint (the TSDF's own choice), but at least 1/512 of
/// the diagonal of the scene's robust bounding box (2nd-98th percentile of the depth maps' points), which
/// bounds the mesh of a scene with far background (walls, ground) to a few million triangles at most.
fn mesh_voxel_size(views: &[FusionView<'_>]) -> Option<f32> {
    let mut footprints = Vec::new();
    let mut axes: [Vec<f32>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    for v in views {
        let world_from_cam = v.cam_from_world.inverse();
        let (fx, _) = v.camera.focal_lengths();
        let mut depths = Vec::new();
        for y in (0..v.depth.height).step_by(8) {
            for x in (0..v.depth.width).step_by(8) {
                if let Some(p) = v.depth.point_in_cam(x, y, &v.camera) {
                    depths.push(p.z);
                    let w = world_from_cam.transform_vector_point(&p);
                    for k in 0..3 {
                        axes[k].push(w[k] as f32);
                    }
                }
            }
        }
        if !depths.is_empty() {
            footprints.push(sfm_core::alignment::median(&depths) * 2.0 / fx);
        }
    }
    if footprints.is_empty() {
        return None;
    }
    let mut diag2 = 0.0f32;
    for a in &mut axes {
        a.sort_by(f32::total_cmp);
        let lo = a[a.len() * 2 / 100];
        let hi = a[(a.len() * 98 / 100).min(a.len() - 1)];
        diag2 += (hi - lo).powi(2);
    }
    let auto = sfm_core::alignment::median(&footprints) as f32;
    Some(auto.max(diag2.sqrt() / 512.0))
}

fn read_all_features(ws: &Workspace, photos: &[Photo]) -> Option<Vec<Features>> {
    photos
        .iter()
        .map(|p| {
            read_features(
                &ws.dir
                    .join("features")
                    .join(format!("{}.sift", view_stem(&p.name))),
            )
            .ok()
        })
        .collect()
}

/// Frames rebuilt from `refined/` and the images, with the depth maps read back; `None` if anything is
/// missing or does not fit.
fn read_refined(
    ws: &Workspace,
    images: &BTreeMap<ViewId, ImageF32>,
    options: &RefineOptions,
) -> Option<(Vec<Frame>, Vec<DepthMap>)> {
    let model = read_text_model(&ws.dir.join("refined")).ok()?;
    // The refined model's view ids are the sparse model's (both written from the same reconstruction).
    let frames = sfm_deepsfm::frames_from_reconstruction(&model, images, options.max_size).ok()?;
    let depths: Option<Vec<DepthMap>> = frames
        .iter()
        .map(|f| {
            read_depth_npy(
                &ws.dir
                    .join("depth")
                    .join(format!("{}.npy", view_stem(&f.name))),
            )
            .ok()
            .filter(|d| d.width == f.camera.width && d.height == f.camera.height)
        })
        .collect();
    Some((frames, depths?))
}
