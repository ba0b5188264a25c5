//! `sfm synth`: render a synthetic data set (images, exact depth, true poses) for testing and scoring.

use std::path::Path;

use sfm_core::synthetic::{write_dataset, RenderOptions, SceneKind, SceneOptions, SyntheticScene};

use crate::error::{Error, Result};

/// What `synth` renders.
#[derive(Clone, Debug)]
pub struct SynthOptions {
    /// Preset name (room, orbit, facade, terrain).
    pub scene: String,
    /// Capture options.
    pub capture: SceneOptions,
}

/// Summary of a rendered data set.
#[derive(Clone, Debug)]
pub struct SynthSummary {
    /// Views written.
    pub views: usize,
    /// Triangles in the scene.
    pub triangles: usize,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// Renders the preset and writes it to `output` (`images/`, `depth/`, `sparse/`, `surface.npy`).
///
/// # Errors
/// [`Error::Core`] for an unknown scene, bad options, or a file that cannot be written.
pub fn synth(options: &SynthOptions, output: &Path) -> Result<SynthSummary> {
    let start = std::time::Instant::now();
    let kind = SceneKind::from_name(&options.scene)?;
    let scene = SyntheticScene::preset(kind, &options.capture)?;
    write_dataset(&scene, output)?;
    Ok(SynthSummary {
        views: scene.cam_from_world.len(),
        triangles: scene.scene.triangle_count(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Default render options with the given supersampling, noise (8-bit levels) and specular switch.
pub fn render_options(supersampling: u32, noise_levels: f32, specular: bool) -> RenderOptions {
    RenderOptions {
        supersampling,
        noise_sigma: noise_levels / 255.0,
        specular,
        ..RenderOptions::default()
    }
}

/// Checks the output folder can be created before rendering.
///
/// # Errors
/// [`Error::Output`] when it cannot.
pub fn prepare_output(output: &Path) -> Result<()> {
    std::fs::create_dir_all(output).map_err(|e| Error::Output {
        path: output.to_path_buf(),
        reason: e.to_string(),
    })
}
