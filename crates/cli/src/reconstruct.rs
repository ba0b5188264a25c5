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
use sfm_init::{
    triangulate_known_poses, FocalEstimateOptions, IntrinsicsRefinement, MapperOptions,
};

use crate::error::{Error, Result};
use crate::known_poses::{use_known_cameras, KnownPosesFile, PhotoSize};
use crate::photos::{
    assign_cameras, list_photos, load_photos, prior_focal_cameras, view_stem, CameraOptions, Photo,
};
use crate::progress::{Progress, ProgressMode};
use crate::runner::Run;
use crate::sparse::{
    extract_features, map_views, mapper_input, match_features, match_pairs, matches_of,
    self_calibrate, verify_matches, working_images, FocalLengthEstimate, FurtherRounds, Rematch,
    SparseOptions,
};
use crate::workspace::{check_writable, stage_key, InputRecord, Workspace};

/// Presets of resolution, depth planes and iterations.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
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
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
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
    /// Reading the photos (every run; not cached).
    Load,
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
            Self::Load => "load",
            Self::Features => "features",
            Self::Match => "match",
            Self::Init => "init",
            Self::Refine => "refine",
            Self::Fuse => "fuse",
            Self::Mesh => "mesh",
        }
    }
}

/// Which mapper builds the sparse model (`--mapper`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum Mapper {
    /// Registers one view after another from an initial pair (COLMAP's incremental mapper).
    #[default]
    Incremental,
    /// All rotations at once, then all camera centres, then bundle adjustment
    /// ([`sfm_init::reconstruct_global`]).
    Global,
}

impl Mapper {
    /// The mapper of the init crate.
    pub fn kind(self) -> sfm_init::MapperKind {
        match self {
            Mapper::Incremental => sfm_init::MapperKind::Incremental,
            Mapper::Global => sfm_init::MapperKind::Global,
        }
    }
}

/// Which image pairs are matched (`--matching`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum Matching {
    /// Exhaustive up to 40 photos, retrieval (VLAD top 20) beyond.
    #[default]
    Auto,
    /// Every pair.
    Exhaustive,
    /// Each photo with its 10 neighbours in name order and quadratically spaced ones (video frames).
    Sequential,
    /// Each photo with its 20 most similar by a VLAD global descriptor, whatever the number.
    Retrieval,
    /// Each photo with its 20 nearest by EXIF GPS position, altitude ignored (COLMAP's spatial matcher);
    /// every photo needs GPS.
    Spatial,
}

impl Matching {
    /// The pair selection of the features crate.
    pub fn selection(self) -> sfm_features::PairSelection {
        match self {
            Matching::Auto => sfm_features::PairSelection::Automatic,
            Matching::Exhaustive => sfm_features::PairSelection::Exhaustive,
            Matching::Sequential => sfm_features::PairSelection::Sequential,
            Matching::Retrieval => sfm_features::PairSelection::Retrieval,
            // The pairs come from positions (the match stage); fallbacks re-matching tilted features
            // select as automatic.
            Matching::Spatial => sfm_features::PairSelection::Automatic,
        }
    }
}

/// How the photos' GPS positions weigh once the model is georeferenced.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GpsPrior {
    /// Georeference only (a similarity; the model's shape is SfM's).
    Off,
    /// Then a bundle adjustment with each camera centre pulled to its GPS position, this standard
    /// deviation per axis, metres (Huber beyond 3 deviations).
    StdM(f64),
}

impl Default for GpsPrior {
    /// Off, as COLMAP's mapper: at a phone's 0.5–5 m, on the photoreal tuning scenes, the adjustment did
    /// not move the cameras closer to the truth (`scripts/bench_gps_prior.py`, docs/benchmarks.md).
    fn default() -> Self {
        Self::Off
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
    /// Which pairs are matched (default: exhaustive up to 40 photos, retrieval beyond).
    pub matching: Matching,
    /// Which mapper builds the sparse model (default incremental).
    pub mapper: Mapper,
    /// Only these photos of the folder (names relative to it), as `--image-list` gives them.
    pub image_list: Option<Vec<String>>,
    /// Masks in COLMAP's convention ([`crate::photos::read_masks`]): `DIR/NAME.png` (or `DIR/STEM.png`)
    /// for photo `NAME`, 0 = ignore. Masked pixels get no features, no depth and nothing fused. Every photo
    /// needs one, of its size.
    pub masks: Option<PathBuf>,
    /// The photos' EXIF GPS positions as a prior in a bundle adjustment after georeferencing (default
    /// off; [`crate::georeference`]).
    pub gps_prior: GpsPrior,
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
    /// Focal lengths estimated before mapping, per camera whose focal length was the prior
    /// ([`crate::sparse::self_calibrate`]).
    pub focal_estimates: Vec<FocalLengthEstimate>,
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

/// The learned networks from `path` (an sfm `.safetensors` file) or the embedded default, with a hash of
/// the weights for the workspace key and whether the file's pose subnet was trained (its `trained`
/// metadata names "pose"; files without the entry, such as converted official weights, count as trained).
///
/// # Errors
/// [`Error::DeepSfm`] naming the file when it is unreadable, corrupt or of the wrong shape.
pub fn load_networks(path: Option<&Path>) -> Result<LoadedNetworks> {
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
    Ok(LoadedNetworks {
        nets,
        hash,
        pose_trained,
    })
}

/// The learned refiner's networks as loaded by [`load_networks`].
pub struct LoadedNetworks {
    /// The networks.
    pub nets: Networks,
    /// Hash of the weights file (part of the refine stage's key).
    pub hash: String,
    /// Whether the file's pose subnet was trained.
    pub pose_trained: bool,
}

/// The networks the options ask for, loaded before any work; options that only the learned refiner reads
/// are refused with the classical one rather than ignored.
fn networks_for(options: &ReconstructOptions) -> Result<Option<LoadedNetworks>> {
    match options.refiner {
        Refiner::Learned => {
            let nets = load_networks(options.weights.as_deref())?;
            if options.pose_subnet && !nets.pose_trained {
                tracing::warn!("--pose-subnet: the weights' pose subnet is untrained, so the classical pose search refines the poses");
            }
            Ok(Some(nets))
        }
        Refiner::Classical => {
            if let Some(w) = &options.weights {
                return Err(Error::Input {
                    path: w.clone(),
                    reason: "weights are for the learned refiner: add --refiner learned, or drop --weights"
                        .into(),
                });
            }
            if options.pose_subnet {
                return Err(Error::Input {
                    path: PathBuf::from("--pose-subnet"),
                    reason: "the pose subnet is part of the learned refiner: add --refiner learned"
                        .into(),
                });
            }
            Ok(None)
        }
    }
}

/// The photos as loaded, with their cameras, and what the known poses (if any) bring.
struct Loaded {
    photos: Vec<Photo>,
    cameras: BTreeMap<sfm_core::CameraId, Camera>,
    camera_of: Vec<sfm_core::CameraId>,
    images: Vec<crate::sparse::WorkingImage>,
    poses_file: Option<KnownPosesFile>,
    intrinsics_from_poses: bool,
    intrinsics_known: bool,
    /// Cameras whose focal length is the prior (no intrinsics given, none from EXIF or the known poses).
    uncalibrated: Vec<sfm_core::CameraId>,
    feature_size: u32,
    /// `--masks`, by photo name.
    masks: Option<crate::photos::Masks>,
}

/// Runs the whole pipeline on the photo folder `photos`.
///
/// # Errors
/// [`Error::Input`] for a bad folder, images, intrinsics, poses or weights file (or a flag the chosen
/// refiner does not use); [`Error::Output`] for an output that cannot be written (checked first);
/// [`Error::Stage`] when SfM finds no overlapping pair; I/O errors.
pub fn reconstruct(photos: &Path, options: &ReconstructOptions) -> Result<Outputs> {
    let started = Instant::now();
    let kinds = check_outputs(&options.outputs)?;
    let nets = networks_for(options)?;
    let progress = Progress::new(options.progress);
    let paths = list_photos(photos, options.recursive)?;
    let paths = match &options.image_list {
        Some(names) => crate::photos::listed_photos(photos, &paths, names)?,
        None => paths,
    };
    // Read before the workspace exists: a bad poses file or mask leaves nothing behind.
    let masks = options
        .masks
        .as_deref()
        .map(|dir| crate::photos::read_masks(dir, photos, &paths))
        .transpose()?;
    let poses_file = options
        .poses
        .as_deref()
        .map(KnownPosesFile::read)
        .transpose()?;
    let ws_dir = options
        .workspace
        .clone()
        .unwrap_or_else(|| default_workspace(photos, &options.outputs));
    let ws = Workspace::open(&ws_dir, options.force)?;
    let mut run = Run::new(ws, progress, options.until, started);

    let loaded = load(&mut run, photos, &paths, (poses_file, masks), options)?;
    let sparse_options = sparse_options(&loaded, options);
    let (features, features_key) = features_stage(&mut run, &loaded, &sparse_options, options)?;
    if run.stops_after(Stage::Features) {
        return run.finish(Reconstruction::default(), Vec::new());
    }
    let (verified, match_key) = match_stage(
        &mut run,
        &loaded,
        &features,
        (&sparse_options, options.matching),
        &features_key,
    )?;
    if run.stops_after(Stage::Match) {
        return run.finish(Reconstruction::default(), Vec::new());
    }
    let init = init_stage(
        &mut run,
        &loaded,
        &features,
        verified,
        &sparse_options,
        &match_key,
        options,
    )?;
    if run.stops_after(Stage::Init) {
        return run.finish(init.sparse, Vec::new());
    }
    let (frames, depths, refine_key) =
        refine_stage(&mut run, &loaded, &init, nets.as_ref(), options)?;
    if run.stops_after(Stage::Refine) {
        return run.finish(init.sparse, Vec::new());
    }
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
    fuse_stage(&mut run, &views, &refine_key)?;
    if run.stops_after(Stage::Fuse) {
        return run.finish(init.sparse, Vec::new());
    }
    let mesh = (kinds.contains(&OutputKind::Mesh) || run.stops_after(Stage::Mesh))
        .then(|| mesh_stage(&mut run, &views, &refine_key))
        .transpose()?;
    let written = write_outputs(&run, options, &kinds, &views, mesh)?;
    run.finish(init.sparse, written)
}

/// Reads the photos, assigns cameras (from the known poses' file when it has intrinsics) and records the
/// inputs and options in the manifest.
fn load(
    run: &mut Run,
    photos: &Path,
    paths: &[PathBuf],
    (poses_file, masks): (Option<KnownPosesFile>, Option<crate::photos::Masks>),
    options: &ReconstructOptions,
) -> Result<Loaded> {
    let t = Instant::now();
    let feature_size = options
        .max_image_size
        .unwrap_or(options.quality.feature_size());
    let (photos_loaded, skipped) = load_photos(photos, paths, feature_size, &run.progress);
    for (p, why) in &skipped {
        tracing::warn!("skipping {}: {why}", p.display());
    }
    run.report.skipped = skipped
        .iter()
        .map(|(p, w)| (p.display().to_string(), w.clone()))
        .collect();
    if options.matching == Matching::Spatial {
        // Before any stage runs: the pairs need every photo's position.
        gps_positions(&photos_loaded)?;
    }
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
    run.report.images = photos_loaded.len();
    let (cameras, camera_of) = assign_cameras(&photos_loaded, &options.cameras)?;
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
    let manifest = &mut run.ws.manifest;
    manifest.inputs = photos_loaded
        .iter()
        .map(|p| InputRecord {
            name: p.name.clone(),
            bytes: p.bytes,
            hash: p.hash.clone(),
        })
        .collect();
    manifest.options = serde_json::json!({
        "max_image_size": feature_size,
        "quality": options.quality,
        "refiner": options.refiner,
        "seed": options.seed,
        "camera_model": format!("{:?}", options.cameras.model),
        "intrinsics": options.cameras.intrinsics.map(|k| [k.fx, k.fy, k.cx, k.cy]),
        "intrinsics_from_poses": intrinsics_from_poses,
        "single_camera": options.cameras.single_camera,
        "camera_per_folder": options.cameras.camera_per_folder,
        "poses": options.poses.as_ref().map(|p| p.display().to_string()),
        "fixed_poses": options.fixed_poses,
        "photos_dir": std::path::absolute(photos).unwrap_or_else(|_| photos.to_path_buf()).display().to_string(),
    });
    run.record(Stage::Load, t, false);
    let images = working_images(&photos_loaded, &camera_of, masks.as_ref());
    let uncalibrated = if intrinsics_known {
        Vec::new()
    } else {
        prior_focal_cameras(&photos_loaded, &camera_of)
    };
    Ok(Loaded {
        photos: photos_loaded,
        cameras,
        camera_of,
        images,
        poses_file,
        intrinsics_from_poses,
        intrinsics_known,
        uncalibrated,
        feature_size,
        masks,
    })
}

/// The sparse stages' options: the mapper self-calibrates focal length and distortion unless the
/// intrinsics are known.
fn sparse_options(loaded: &Loaded, options: &ReconstructOptions) -> SparseOptions {
    SparseOptions {
        mapper: MapperOptions {
            seed: options.seed,
            refine_intrinsics: if loaded.intrinsics_known {
                IntrinsicsRefinement::default()
            } else {
                IntrinsicsRefinement::focal_and_distortion()
            },
            ..Default::default()
        },
        pairs: sfm_features::AutomaticPairsOptions {
            selection: options.matching.selection(),
            ..Default::default()
        },
        mapper_kind: options.mapper.kind(),
        ..Default::default()
    }
}

/// Features stage: keypoints and descriptors of every photo (`features/NAME.sift`).
fn features_stage(
    run: &mut Run,
    loaded: &Loaded,
    sparse_options: &SparseOptions,
    options: &ReconstructOptions,
) -> Result<(Vec<Features>, String)> {
    let inputs_text = run
        .ws
        .manifest
        .inputs
        .iter()
        .map(|i| format!("{}:{}", i.name, i.hash))
        .collect::<Vec<_>>()
        .join(",");
    let key = stage_key(
        &inputs_text,
        &format!(
            "{} {:?} {:?} {:?} {}",
            loaded.feature_size,
            sparse_options.features,
            options.cameras,
            loaded.intrinsics_from_poses.then_some(&loaded.cameras),
            loaded.masks.as_ref().map(|m| m.key()).unwrap_or_default()
        ),
    );
    let features = run.stage(
        Stage::Features,
        &key,
        |run| read_all_features(&run.ws, &loaded.photos),
        |run| {
            let f = extract_features(&loaded.images, &sparse_options.features, &run.progress)?;
            for (p, feat) in loaded.photos.iter().zip(&f) {
                write_features(&run.ws.path("features", &feature_file(&p.name))?, feat)?;
            }
            Ok(f)
        },
    )?;
    run.report.keypoints = features.iter().map(|f| f.keypoints.len()).sum();
    Ok((features, key))
}

/// Match stage: putative matches of the selected pairs, verified (`matches/verified.bin`).
fn match_stage(
    run: &mut Run,
    loaded: &Loaded,
    features: &[Features],
    (sparse_options, matching): (&SparseOptions, Matching),
    features_key: &str,
) -> Result<(Vec<VerifiedPair>, String)> {
    let key = stage_key(
        features_key,
        &format!(
            "{:?} {:?} {:?} {:?}",
            sparse_options.pairs, sparse_options.matching, sparse_options.verify, matching
        ),
    );
    // A verified.bin of an older format does not read, so the pairs are verified again.
    let verified = run.stage(
        Stage::Match,
        &key,
        |run| {
            run.report.putative_pairs = run.previous_count("putative_pairs");
            read_verified(&run.ws.dir.join("matches/verified.bin")).ok()
        },
        |run| {
            let putative = match matching {
                Matching::Spatial => {
                    let ids: Vec<ViewId> = (1..=loaded.photos.len() as ViewId).collect();
                    let positions = gps_positions(&loaded.photos)?;
                    let pairs =
                        sfm_features::spatial_pairs(&ids, &positions, sparse_options.pairs.top_k);
                    match_pairs(features, &pairs, sparse_options, &run.progress)
                }
                _ => match_features(features, sparse_options, &run.progress),
            };
            run.report.putative_pairs = putative.len();
            let v = verify_matches(
                &loaded.cameras,
                &loaded.camera_of,
                features,
                &putative,
                sparse_options,
                &run.progress,
            );
            write_verified(&run.ws.path("matches", "verified.bin")?, &v)?;
            Ok(v)
        },
    )?;
    run.report.verified_pairs = verified.len();
    if verified.is_empty() && !run.stops_after(Stage::Match) {
        return Err(Error::Stage {
            stage: Stage::Match.name(),
            reason: format!(
                "no two of the {} images overlap (no pair passed geometric verification)",
                loaded.images.len()
            ),
        });
    }
    Ok((verified, key))
}

/// The init stage's result.
struct Init {
    sparse: Reconstruction,
    key: String,
    /// Whether known poses are refined (bundle adjustment, then the refine stage's pose search).
    refine_known: bool,
}

/// Init stage: the sparse model (`sparse/`), by incremental SfM or by triangulating the known poses. The
/// further matching rounds SfM may run (guided re-matching, simulated tilt) are matching work: what the kept
/// model used is written to `matches/` and `features/` and timed as a match stage of its own.
fn init_stage(
    run: &mut Run,
    loaded: &Loaded,
    features: &[Features],
    verified: Vec<VerifiedPair>,
    sparse_options: &SparseOptions,
    match_key: &str,
    options: &ReconstructOptions,
) -> Result<Init> {
    let known = match &loaded.poses_file {
        Some(file) => {
            let names: Vec<&str> = loaded.photos.iter().map(|p| p.name.as_str()).collect();
            if options.fixed_poses && !loaded.intrinsics_known {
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
    let key = stage_key(
        match_key,
        &format!(
            "{:?} {:?} {refine_known} {:?} {:?} {:?}",
            sparse_options.mapper,
            sparse_options.mapper_kind,
            options.gps_prior,
            (&loaded.uncalibrated, FocalEstimateOptions::default()),
            known.as_ref().map(|k| k
                .iter()
                .map(|(v, p)| (*v, p.to_matrix3x4()))
                .collect::<Vec<_>>())
        ),
    );
    let sparse = run.stage(
        Stage::Init,
        &key,
        |run| {
            run.report.guided_rematch = run.previous_flag("guided_rematch");
            run.report.tilt_rematch = run.previous_flag("tilt_rematch");
            run.report.focal_estimates =
                serde_json::from_value(run.previous["focal_estimates"].clone()).unwrap_or_default();
            read_text_model(&run.ws.dir.join("sparse")).ok()
        },
        |run| {
            let sr = match &known {
                Some(poses) => {
                    let input = mapper_input(
                        &loaded.images,
                        &loaded.cameras,
                        features,
                        matches_of(&verified),
                    );
                    let task = run.progress.stage(Stage::Init.name(), loaded.images.len());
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
                    let (cameras, estimates) = self_calibrate(
                        &loaded.cameras,
                        &loaded.camera_of,
                        &verified,
                        &loaded.uncalibrated,
                    );
                    run.report.focal_estimates = estimates;
                    let (sr, rematch, further) = map_views(
                        &loaded.images,
                        &cameras,
                        features,
                        verified,
                        sparse_options,
                        &run.progress,
                    );
                    record_rematch(run, loaded, rematch, &further)?;
                    let mut sr = sr;
                    georeference_model(
                        run,
                        &mut sr.reconstruction,
                        &loaded.photos,
                        (options.gps_prior, &sparse_options.mapper),
                    )?;
                    sr
                }
            };
            if sr.reconstruction.num_registered() < 2 {
                return Err(Error::Stage {
                    stage: Stage::Init.name(),
                    reason: "no image pair could be reconstructed (too little overlap or parallax)"
                        .into(),
                });
            }
            write_text_model(&sr.reconstruction, &run.ws.dir.join("sparse"))?;
            // Continue from the file, as a resumed run does, so both give bit-identical results (the text
            // round trip renormalises quaternions).
            Ok(read_text_model(&run.ws.dir.join("sparse"))?)
        },
    )?;
    let report = &mut run.report;
    report.registered = sparse.num_registered();
    report.unregistered = loaded
        .photos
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
    Ok(Init {
        sparse,
        key,
        refine_known,
    })
}

/// Writes what SfM's further matching rounds gave the kept model — `matches/verified-guided.bin`, or
/// `features/tilted/NAME.sift` with `matches/verified-tilted.bin` — and reports their time as the
/// `match (further rounds)` stage, apart from init's.
fn record_rematch(
    run: &mut Run,
    loaded: &Loaded,
    rematch: Rematch,
    further: &FurtherRounds,
) -> Result<()> {
    run.report.guided_rematch = rematch.guided;
    run.report.tilt_rematch = rematch.tilted;
    if let Some(v) = &further.verified {
        let name = if rematch.tilted {
            "verified-tilted.bin"
        } else {
            "verified-guided.bin"
        };
        write_verified(&run.ws.path("matches", name)?, v)?;
    }
    if let Some(features) = &further.features {
        for (p, f) in loaded.photos.iter().zip(features) {
            write_features(&run.ws.path("features/tilted", &feature_file(&p.name))?, f)?;
        }
    }
    if further.matching_seconds > 0.0 {
        run.report.stages.push(StageReport {
            name: format!("{} (further rounds)", Stage::Match.name()),
            seconds: further.matching_seconds,
            reused: false,
        });
    }
    Ok(())
}

/// Refine stage: depth maps (`depth/NAME.npy`, previews) and refined poses (`refined/`), by the classical
/// aggregator or the learned networks.
fn refine_stage(
    run: &mut Run,
    loaded: &Loaded,
    init: &Init,
    nets: Option<&LoadedNetworks>,
    options: &ReconstructOptions,
) -> Result<(Vec<Frame>, Vec<DepthMap>, String)> {
    let refine_options = RefineOptions {
        max_size: options.quality.depth_size(),
        iterations: options.iterations.unwrap_or(options.quality.iterations()),
        sweep: sfm_deepsfm::SweepOptions {
            num_planes: options.quality.planes(),
            ..Default::default()
        },
        // Known poses are refined (the classical P-CV search after each depth update; with the learned
        // refiner, its pose subnet instead when trained); our SfM's are already at 0.01-0.09 degrees.
        pose: init
            .refine_known
            .then(sfm_deepsfm::PoseSearchOptions::default),
        min_learned_confidence: options
            .min_confidence
            .unwrap_or(RefineOptions::default().min_learned_confidence),
        ..Default::default()
    };
    let key = stage_key(
        &init.key,
        &format!(
            "{refine_options:?} {:?} {} {}",
            options.refiner,
            options.pose_subnet,
            nets.map_or(String::new(), |n| n.hash.clone())
        ),
    );
    let by_name: BTreeMap<&str, &Photo> =
        loaded.photos.iter().map(|p| (p.name.as_str(), p)).collect();
    let view_images: BTreeMap<ViewId, ImageF32> = init
        .sparse
        .views
        .iter()
        .filter_map(|(&id, v)| by_name.get(v.name.as_str()).map(|p| (id, p.rgb.clone())))
        .collect();
    let (frames, depths) = run.stage(
        Stage::Refine,
        &key,
        |run| {
            run.report.refinement =
                serde_json::from_value(run.previous["refinement"].clone()).unwrap_or_default();
            read_refined(&run.ws, &view_images, &refine_options)
        },
        |run| {
            let frames_count = init
                .sparse
                .registered_views()
                .filter(|(id, _, _)| view_images.contains_key(id))
                .count();
            let task = run.progress.stage(
                Stage::Refine.name(),
                frames_count * (refine_options.iterations + 1),
            );
            let aggregator = match nets {
                // Like the classical search, the pose subnet runs only where poses are refined, and
                // only when asked: on bundle-adjusted poses the search is better.
                Some(n) => Aggregator::Learned {
                    nets: &n.nets,
                    pose: n.pose_trained && options.pose_subnet && refine_options.pose.is_some(),
                },
                None => Aggregator::Classical,
            };
            let view_masks: BTreeMap<ViewId, sfm_core::Mask> = match &loaded.masks {
                Some(masks) => init
                    .sparse
                    .views
                    .iter()
                    .filter_map(|(&id, v)| Some((id, masks.get(&v.name)?.clone())))
                    .collect(),
                None => BTreeMap::new(),
            };
            let out = refine_with(
                &init.sparse,
                &view_images,
                &view_masks,
                &refine_options,
                &aggregator,
                &|| task.inc(),
            )?;
            drop(task);
            write_text_model(&out.reconstruction, &run.ws.dir.join("refined"))?;
            for (f, d) in out.frames.iter().zip(&out.depths) {
                let stem = view_stem(&f.name);
                write_npy_f32(
                    &run.ws.path("depth", &format!("{stem}.npy"))?,
                    d.height as usize,
                    d.width as usize,
                    &d.depth,
                )?;
                write_depth_preview(d, &run.ws.path("depth", &format!("{stem}.png"))?)?;
            }
            run.report.refinement = out.iterations.clone();
            // Continue from the files, as a resumed run does.
            read_refined(&run.ws, &view_images, &refine_options).ok_or_else(|| Error::Stage {
                stage: Stage::Refine.name(),
                reason: format!("cannot read back {}", run.ws.dir.join("refined").display()),
            })
        },
    )?;
    run.ws.manifest.working = serde_json::json!({
        "depth_max_size": refine_options.max_size,
        "depth_cameras": frames.iter().map(|f| serde_json::json!({
            "name": f.name,
            "width": f.camera.width, "height": f.camera.height,
            "fx": f.camera.fx, "fy": f.camera.fy, "cx": f.camera.cx, "cy": f.camera.cy,
        })).collect::<Vec<_>>(),
    });
    Ok((frames, depths, key))
}

/// `--matching spatial`: each photo's GPS position, east and north in the ENU frame of their mean
/// (altitude ignored, as COLMAP's spatial matcher does by default). A photo without GPS is an input error.
fn gps_positions(photos: &[Photo]) -> Result<Vec<[f64; 3]>> {
    let gps: Vec<sfm_core::io::exif::GpsPosition> = photos
        .iter()
        .map(|p| {
            p.exif
                .as_ref()
                .and_then(|e| e.gps)
                .ok_or_else(|| Error::Input {
                    path: p.path.clone(),
                    reason:
                        "no GPS position in its EXIF (--matching spatial needs one in every photo)"
                            .into(),
                })
        })
        .collect::<Result<_>>()?;
    let n = gps.len().max(1) as f64;
    let frame = sfm_core::geo::EnuFrame::new(sfm_core::geo::Geodetic {
        latitude_deg: gps.iter().map(|g| g.latitude_deg).sum::<f64>() / n,
        longitude_deg: gps.iter().map(|g| g.longitude_deg).sum::<f64>() / n,
        height_m: 0.0,
    });
    let positions = gps
        .iter()
        .map(|g| {
            let p = frame.enu(&sfm_core::geo::Geodetic {
                latitude_deg: g.latitude_deg,
                longitude_deg: g.longitude_deg,
                height_m: 0.0,
            });
            [p.x, p.y, 0.0]
        })
        .collect();
    Ok(positions)
}

/// Moves a model SfM made into the ENU frame of its photos' GPS, when they have enough
/// ([`crate::georeference`]), adjusts it with the GPS as a prior unless `prior` is off, and writes
/// `georeference.json`; removes a stale one otherwise.
fn georeference_model(
    run: &Run,
    model: &mut Reconstruction,
    photos: &[Photo],
    (prior, mapper): (GpsPrior, &sfm_init::MapperOptions),
) -> Result<()> {
    let path = run.ws.dir.join(crate::georeference::GEOREFERENCE_FILE);
    match crate::georeference::georeference(model, photos) {
        Some((mut g, positions)) => {
            if let GpsPrior::StdM(std_m) = prior {
                g.adjust_with_prior(model, &positions, std_m, mapper);
            }
            tracing::info!(
                "georeferenced to the GPS of {} of {} photos (RMS {:.2} m)",
                g.photos_fitted,
                g.photos_with_gps,
                g.rms_m
            );
            let json = serde_json::to_vec_pretty(&g).map_err(|e| Error::Output {
                path: path.clone(),
                reason: e.to_string(),
            })?;
            sfm_core::io::write_atomic(&path, &json)?;
        }
        None => {
            let _ = std::fs::remove_file(&path);
        }
    }
    Ok(())
}

/// Fuse stage: the fused point cloud (`points.ply`).
fn fuse_stage(run: &mut Run, views: &[FusionView<'_>], refine_key: &str) -> Result<()> {
    // Two agreeing views suffice: every depth map already passed the multi-view consistency check. Measured
    // on the example orbit: F-score 0.69 with three views, 0.83 with two (precision 0.99 -> 0.92).
    let fusion_options = FusionOptions {
        min_views: 2,
        ..Default::default()
    };
    let key = stage_key(refine_key, &format!("{fusion_options:?}"));
    let ply_path = run.ws.dir.join(CLOUD_FILE);
    run.stage(
        Stage::Fuse,
        &key,
        |run| {
            ply_path.is_file().then(|| {
                run.report.fused_points = run.previous_count("fused_points");
            })
        },
        |run| {
            let task = run.progress.stage(Stage::Fuse.name(), 1);
            let cloud = fuse_depth_maps(views, &fusion_options)?;
            run.report.fused_points = cloud.len();
            write_ply(&ply_path, &cloud, PlyFormat::BinaryLittleEndian)?;
            task.set(1);
            Ok(())
        },
    )
}

/// Mesh stage: the TSDF mesh (`mesh.glb`). Returns the mesh when this run built it (a `.gltf` output needs
/// it, not a copy of the file).
fn mesh_stage(
    run: &mut Run,
    views: &[FusionView<'_>],
    refine_key: &str,
) -> Result<Option<sfm_fusion::TriangleMesh>> {
    let tsdf = mesh_options(views);
    let key = stage_key(refine_key, &format!("{tsdf:?}"));
    let mesh_path = run.ws.dir.join(MESH_FILE);
    run.stage(
        Stage::Mesh,
        &key,
        |run| {
            mesh_path.is_file().then(|| {
                run.report.mesh_triangles = run.previous_count("mesh_triangles");
                None
            })
        },
        |run| {
            let task = run.progress.stage(Stage::Mesh.name(), 1);
            let mesh = mesh_depth_maps(views, &tsdf)?;
            run.report.mesh_triangles = mesh.triangle_count();
            tracing::info!(
                "mesh: {} triangles at voxel {:?}",
                mesh.triangle_count(),
                tsdf.voxel_size
            );
            write_gltf_mesh(&mesh_path, &mesh)?;
            task.set(1);
            Ok(Some(mesh))
        },
    )
}

/// The TSDF options of the mesh stage.
fn mesh_options(views: &[FusionView<'_>]) -> TsdfOptions {
    TsdfOptions {
        voxel_size: mesh_voxel_size(views),
        ..TsdfOptions::default()
    }
}

/// The workspace's cloud and mesh files.
const CLOUD_FILE: &str = "points.ply";
const MESH_FILE: &str = "mesh.glb";

/// Copies the workspace's cloud and mesh to the requested outputs (a `.gltf` is written from the mesh,
/// which is built again only when the mesh stage was reused).
fn write_outputs(
    run: &Run,
    options: &ReconstructOptions,
    kinds: &[OutputKind],
    views: &[FusionView<'_>],
    mesh: Option<Option<sfm_fusion::TriangleMesh>>,
) -> Result<Vec<PathBuf>> {
    let mut mesh_built = mesh.flatten();
    let mut written = Vec::new();
    for (o, kind) in options.outputs.iter().zip(kinds) {
        let is_gltf = o
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("gltf"));
        if *kind == OutputKind::Mesh && is_gltf {
            if mesh_built.is_none() {
                mesh_built = Some(mesh_depth_maps(views, &mesh_options(views))?);
            }
            if let Some(mesh) = &mesh_built {
                write_gltf_mesh(o, mesh)?;
            }
        } else {
            let src = run.ws.dir.join(match kind {
                OutputKind::Cloud => CLOUD_FILE,
                OutputKind::Mesh => MESH_FILE,
            });
            let bytes = std::fs::read(&src).map_err(|e| sfm_core::Error::io(&src, e))?;
            sfm_core::io::write_atomic(o, &bytes)?;
        }
        written.push(o.clone());
    }
    Ok(written)
}

/// The file name of a photo's features.
fn feature_file(name: &str) -> String {
    format!("{}.sift", view_stem(name))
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
        .map(|p| read_features(&ws.dir.join("features").join(feature_file(&p.name))).ok())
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
