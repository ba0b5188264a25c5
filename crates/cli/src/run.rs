//! Runs a parsed command line: sets up threads and logging, dispatches to the library, prints summaries.

use crate::args::{Cli, Command};
use crate::error::Result;
use crate::synth::{prepare_output, render_options, synth, SynthOptions};
use sfm_core::synthetic::SceneOptions;

/// Runs the command.
///
/// # Errors
/// The command's error; the binary prints it once and exits with [`crate::Error::exit_code`].
pub fn run(cli: Cli) -> Result<()> {
    if let Some(n) = cli.threads {
        // Fails only if a pool was already built (e.g. twice in one process); the first one stays.
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global();
    }
    match cli.command {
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
