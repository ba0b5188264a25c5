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

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Render a synthetic multi-view data set with exact depth and poses.
    Synth(SynthArgs),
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
