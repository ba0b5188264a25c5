//! `sfm`: structure from motion with learned refinement. This crate composes the stage crates
//! (sfm-features, sfm-init, sfm-deepsfm, sfm-fusion over sfm-core) and holds the `sfm` command's logic;
//! `main.rs` only parses arguments and maps errors to exit codes. The command's front end (`args`, `run`,
//! progress bars) is the default feature `cli`; without it the library needs no clap, indicatif or
//! tracing-subscriber.
//!
//! ```no_run
//! use sfm::{reconstruct, ReconstructOptions};
//!
//! let out = reconstruct("photos".as_ref(), &ReconstructOptions {
//!     outputs: vec!["scene.ply".into(), "scene.glb".into()],
//!     ..Default::default()
//! })?;
//! println!("{} of {} images registered", out.report.registered, out.report.images);
//! # Ok::<(), sfm::Error>(())
//! ```
#![deny(missing_docs)]

#[cfg(feature = "cli")]
pub mod args;
pub mod error;
pub mod eval;
pub mod export;
pub mod georeference;
pub mod known_poses;
pub mod photos;
pub mod progress;
pub mod reconstruct;
#[cfg(feature = "cli")]
pub mod run;
mod runner;
pub mod sparse;
pub mod synth;
pub mod workspace;

pub use error::{Error, Result};
pub use reconstruct::{reconstruct, Outputs, Quality, ReconstructOptions, Refiner, Report, Stage};
pub use sfm_core as core;
