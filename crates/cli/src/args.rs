//! Command-line arguments of the `sfm` binary (clap derive), validated into the library's option structs.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

/// sfm: structure from motion with learned refinement.
#[derive(Debug, Parser)]
#[command(name = "sfm", version, about)]
pub struct Cli {
    /// Less output (warnings and errors only).
    #[arg(short, long, global = true)]
    pub quiet: bool,
    /// More output (repeat for more).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    /// Worker threads (default: all cores).
    #[arg(long, global = true)]
    pub threads: Option<usize>,
    /// The command.
    #[command(subcommand)]
    pub command: Command,
}

impl Cli {
    /// Whether the command asked for `--progress json` (then everything it prints on stderr is JSON).
    pub fn json_output(&self) -> bool {
        let pipeline = match &self.command {
            Command::Reconstruct(a) => &a.pipeline,
            Command::Features(a)
            | Command::Match(a)
            | Command::Init(a)
            | Command::Refine(a)
            | Command::Fuse(a)
            | Command::Mesh(a) => &a.pipeline,
            _ => return false,
        };
        pipeline.progress == crate::progress::ProgressMode::Json
    }
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Reconstruct a folder of photos: poses, depth maps, a fused point cloud (.ply) and a mesh (.glb).
    Reconstruct(ReconstructArgs),
    /// Workspace stage: keypoints and descriptors (features/).
    Features(StageArgs),
    /// Workspace stage: putative and verified matches (matches/), after features.
    Match(StageArgs),
    /// Workspace stage: incremental SfM (sparse/), after match.
    Init(StageArgs),
    /// Workspace stage: depth maps and refined poses (depth/, refined/), after init.
    Refine(StageArgs),
    /// Workspace stage: fused point cloud (points.ply), after refine.
    Fuse(StageArgs),
    /// Workspace stage: mesh (mesh.glb), after refine.
    Mesh(StageArgs),
    /// Render a synthetic multi-view data set with exact depth and poses.
    Synth(SynthArgs),
    /// Score a workspace (or a COLMAP model folder, text or binary) against a synthetic ground truth.
    Eval(EvalArgs),
    /// Copy a workspace's model out as a COLMAP model (text, or binary with --binary).
    Export(ExportArgs),
    /// Inspect a weights file, or convert the official DeepSFM checkpoints to one.
    #[command(subcommand)]
    Weights(WeightsCommand),
}

/// `sfm weights`.
#[derive(Debug, Subcommand)]
pub enum WeightsCommand {
    /// Print what a weights file holds (configuration, parameter counts, training metadata); checks every
    /// key and shape.
    Inspect {
        /// An sfm .safetensors weights file.
        file: PathBuf,
    },
    /// Convert the official PSNet and PoseNet checkpoints (PyTorch zip-format files holding
    /// `state_dict`, or safetensors with the bare official keys) into one sfm weights file.
    Convert {
        /// The depth checkpoint (e.g. depth.pth.tar).
        #[arg(long)]
        depth: PathBuf,
        /// The pose checkpoint (e.g. pose.pth.tar).
        #[arg(long)]
        pose: PathBuf,
        /// Output .safetensors.
        #[arg(short, long)]
        output: PathBuf,
    },
}

/// `sfm eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Workspace (its refined/ or sparse/ model and depth/ maps), or a model folder.
    pub workspace: PathBuf,
    /// Ground truth in the `sfm synth` layout.
    #[arg(long)]
    pub gt: PathBuf,
}

/// `sfm export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// Workspace.
    pub workspace: PathBuf,
    /// Output folder for the COLMAP model at the photos' resolution: cameras.txt, images.txt,
    /// points3D.txt (or, with --binary, COLMAP 4.2's cameras.bin, images.bin, points3D.bin, rigs.bin,
    /// frames.bin).
    #[arg(long, required_unless_present = "undistorted")]
    pub colmap: Option<PathBuf>,
    /// Output folder for COLMAP's dense-workspace layout: images/ undistorted to PINHOLE cameras,
    /// sparse/ (their model) and nerfstudio's transforms.json (what OpenMVS's InterfaceCOLMAP and
    /// Gaussian-splatting trainers read).
    #[arg(long, value_name = "DIR")]
    pub undistorted: Option<PathBuf>,
    /// Write COLMAP's binary model instead of the text one.
    #[arg(long)]
    pub binary: bool,
    /// The photo folder (default: the one the workspace's manifest records; without either the model
    /// is exported at its own resolution).
    #[arg(long, value_name = "DIR")]
    pub photos: Option<PathBuf>,
}

/// `sfm reconstruct`.
#[derive(Debug, Args)]
pub struct ReconstructArgs {
    /// Folder of JPEG/PNG photos.
    pub photos: PathBuf,
    /// Output file: .ply (point cloud) or .glb/.gltf (mesh); may be given twice.
    #[arg(short, long = "output")]
    pub output: Vec<PathBuf>,
    /// Workspace folder (default: the first output without extension + .sfm).
    #[arg(long)]
    pub workspace: Option<PathBuf>,
    /// Pipeline options.
    #[command(flatten)]
    pub pipeline: PipelineArgs,
}

/// A stage subcommand (`sfm features|match|init|refine|fuse|mesh`): runs the pipeline on a workspace up to
/// and including that stage, reusing the finished stages whose inputs and options are unchanged.
#[derive(Debug, Args)]
pub struct StageArgs {
    /// Workspace folder.
    pub workspace: PathBuf,
    /// Folder of photos (default: the one recorded in the workspace's manifest).
    #[arg(long)]
    pub photos: Option<PathBuf>,
    /// Pipeline options (use the same as the run that made the workspace to reuse its stages).
    #[command(flatten)]
    pub pipeline: PipelineArgs,
}

/// Options shared by `reconstruct` and the stage subcommands.
#[derive(Debug, Args)]
pub struct PipelineArgs {
    /// Redo every stage instead of resuming.
    #[arg(long)]
    pub force: bool,
    /// Include images in subfolders.
    #[arg(long)]
    pub recursive: bool,
    /// Known pinhole intrinsics of the original images, pixels: fx,fy,cx,cy.
    #[arg(long, allow_hyphen_values = true)]
    pub intrinsics: Option<crate::photos::Intrinsics>,
    /// Camera model when intrinsics are estimated.
    #[arg(long, value_enum, default_value_t = crate::photos::CameraModel::SimpleRadial)]
    pub camera_model: crate::photos::CameraModel,
    /// One camera (shared intrinsics) for all images of the same size.
    #[arg(long)]
    pub single_camera: bool,
    /// One camera per subfolder of the photo folder (with --recursive), as COLMAP's PER_FOLDER.
    #[arg(long)]
    pub camera_per_folder: bool,
    /// Known poses: a COLMAP model folder (text or binary, as COLMAP writes it) or a cameras.json file
    /// ({"images": [{"name", "cam_from_world": 3x4 rows}]}, world to camera); SfM is skipped. The poses are
    /// refined: bundle adjustment after triangulating at them (the first view and the scale held), then
    /// the refine stage's pose search (written to WORKSPACE/sparse/ and refined/). A COLMAP model's
    /// cameras.txt, or an image's optional "intrinsics": [fx, fy, cx, cy] in a cameras.json, gives the
    /// intrinsics (held), unless --intrinsics is given.
    #[arg(long)]
    pub poses: Option<PathBuf>,
    /// Which pairs are matched: auto (exhaustive up to 40 photos, retrieval beyond), exhaustive,
    /// sequential (video frames, in name order), retrieval, or spatial (each photo with its 20 nearest by
    /// EXIF GPS; every photo needs GPS).
    #[arg(long, value_enum, default_value_t = crate::reconstruct::Matching::Auto)]
    pub matching: crate::reconstruct::Matching,
    /// Which mapper builds the sparse model: incremental (one view after another, as COLMAP's mapper) or
    /// global (all rotations at once, then all camera centres, then bundle adjustment, as GLOMAP;
    /// docs/benchmarks.md compares them).
    #[arg(long, value_enum, default_value_t = crate::reconstruct::Mapper::Incremental)]
    pub mapper: crate::reconstruct::Mapper,
    /// A text file naming the photos to use, one per line (relative to the photo folder; blank lines and
    /// lines starting with # skipped).
    #[arg(long, value_name = "FILE")]
    pub image_list: Option<PathBuf>,
    /// Masks, COLMAP's convention: DIR/NAME.png (or DIR/STEM.png) for photo NAME, the photo's size,
    /// 0 = ignore (no features, no depth, nothing fused there). Every photo needs one.
    #[arg(long, value_name = "DIR")]
    pub masks: Option<PathBuf>,
    /// The photos' EXIF GPS: after georeferencing the model (ENU, metres), a bundle adjustment pulls each
    /// camera centre to its GPS position with this standard deviation, metres (RTK: 0.05), or `off` to
    /// georeference only (the default: at a phone's 0.5–5 m the adjustment did not help on our test
    /// scenes). Not used where the positions lie along a line.
    #[arg(long, value_name = "METRES|off", default_value = "off", value_parser = gps_prior)]
    pub gps_prior: crate::reconstruct::GpsPrior,
    /// Hold the `--poses` as given (no bundle adjustment of them, no pose search); with a cameras.json
    /// without intrinsics, give the ones they were made with (`--intrinsics`) too, since held poses cannot
    /// correct a wrong focal length.
    #[arg(long, requires = "poses")]
    pub fixed_poses: bool,
    /// Largest image side for features and SfM, pixels (default: per quality).
    #[arg(long)]
    pub max_image_size: Option<u32>,
    /// Quality preset: feature and depth resolution, depth planes, refinement iterations.
    #[arg(long, value_enum, default_value_t = crate::Quality::Medium)]
    pub quality: crate::Quality,
    /// Refinement iterations (default: per quality; 0 keeps the plane-sweep depth).
    #[arg(long)]
    pub iterations: Option<usize>,
    /// The refinement stage's aggregator: the classical one (no weights) or the learned networks.
    #[arg(long, value_enum, default_value_t = crate::Refiner::Classical)]
    pub refiner: crate::Refiner,
    /// Weights of the learned refiner (.safetensors; default: the embedded `lite` file). Needs
    /// `--refiner learned`.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Learned refiner: leave out depth pixels whose confidence (the probability the net puts within two
    /// hypotheses of its most likely one) is below C, in [0, 1] (default 0.8; 0 keeps every pixel: a more
    /// complete cloud, a less accurate depth).
    #[arg(long, value_name = "C", value_parser = confidence)]
    pub min_confidence: Option<f32>,
    /// Learned refiner with --poses: refine the poses with the weights' pose subnet instead of the
    /// classical pose search on the net's depths. The subnet is for poses about a degree off; after the
    /// bundle adjustment of the known poses (0.04–0.06° on rendered scenes) the search is better
    /// (MODEL.md).
    #[arg(long, requires = "poses")]
    pub pose_subnet: bool,
    /// Seed of every randomised step.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Progress display: bars on a terminal (auto), none, or JSON lines on stderr (json: then every stderr
    /// line is a JSON object, warnings and errors included).
    #[arg(long, value_enum, default_value_t = crate::progress::ProgressMode::Auto)]
    pub progress: crate::progress::ProgressMode,
}

/// `sfm synth`.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Scene preset: room, orbit, facade or terrain.
    #[arg(long, default_value = "room")]
    pub scene: String,
    /// Number of views.
    #[arg(long, default_value_t = 20)]
    pub views: usize,
    /// Image width, pixels.
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    /// Image height, pixels.
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Focal length, pixels (default: 525 at 640 wide, scaled with the width).
    #[arg(long)]
    pub focal: Option<f64>,
    /// Seed of layout, textures and camera shake.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Arc of the orbit path, degrees.
    #[arg(long, default_value_t = 360.0)]
    pub arc: f64,
    /// Subsamples per pixel along each axis (odd).
    #[arg(long, default_value_t = 3)]
    pub supersampling: u32,
    /// Gaussian image noise, standard deviation in 8-bit levels.
    #[arg(long, default_value_t = 0.0)]
    pub noise: f32,
    /// Per-view exposure change, as a fraction (0.1 = +-10 %).
    #[arg(long, default_value_t = 0.0)]
    pub exposure_jitter: f32,
    /// Render view-dependent specular highlights.
    #[arg(long)]
    pub specular: bool,
    /// Output folder.
    #[arg(short, long)]
    pub output: PathBuf,
}

/// A confidence threshold in [0, 1].
fn gps_prior(s: &str) -> std::result::Result<crate::reconstruct::GpsPrior, String> {
    match s {
        "off" => Ok(crate::reconstruct::GpsPrior::Off),
        _ => match s.parse::<f64>() {
            Ok(m) if m > 0.0 && m.is_finite() => Ok(crate::reconstruct::GpsPrior::StdM(m)),
            _ => Err(format!(
                "{s:?} is neither a positive number of metres nor 'off'"
            )),
        },
    }
}

fn confidence(s: &str) -> std::result::Result<f32, String> {
    match s.parse::<f32>() {
        Ok(c) if (0.0..=1.0).contains(&c) => Ok(c),
        _ => Err(format!("{s:?} is not a number in [0, 1]")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `--pose-subnet` needs known poses, and reaches the pipeline options with them.
    #[test]
    fn the_pose_subnet_flag_needs_known_poses() {
        let parse = |extra: &[&str]| {
            let mut argv = vec!["sfm", "reconstruct", "photos", "--refiner", "learned"];
            argv.extend_from_slice(extra);
            Cli::try_parse_from(argv)
        };
        assert!(parse(&["--pose-subnet"]).is_err());
        let cli = parse(&["--poses", "model", "--pose-subnet"]).unwrap_or_else(|e| panic!("{e}"));
        let Command::Reconstruct(r) = cli.command else {
            panic!("not reconstruct");
        };
        assert!(r.pipeline.pose_subnet);
        let cli = parse(&["--poses", "model"]).unwrap_or_else(|e| panic!("{e}"));
        let Command::Reconstruct(r) = cli.command else {
            panic!("not reconstruct");
        };
        assert!(!r.pipeline.pose_subnet);
    }
}
