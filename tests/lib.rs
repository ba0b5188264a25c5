//! Shared helpers of the integration tests (the tests themselves are in `integration/`): rendered data sets
//! written once per test process under cargo's target temporary folder.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use sfm_core::synthetic::{write_dataset, SceneKind, SceneOptions, SyntheticScene};

/// A rendered data set in the `sfm synth` layout, created on first use and shared by the tests of one
/// process. `name` must identify the options.
///
/// # Errors
/// Rendering or writing errors.
pub fn dataset(
    root: &Path,
    name: &str,
    kind: SceneKind,
    options: &SceneOptions,
) -> sfm_core::Result<PathBuf> {
    static LOCK: OnceLock<Mutex<()>> = OnceLock::new();
    let _guard = LOCK.get_or_init(|| Mutex::new(())).lock();
    let dir = root.join(format!("dataset-{name}-{}", std::process::id()));
    if !dir.join("sparse").join("images.txt").is_file() {
        let scene = SyntheticScene::preset(kind, options)?;
        write_dataset(&scene, &dir)?;
    }
    Ok(dir)
}

/// The small room walk the pipeline tests use: 8 views at 480x360.
///
/// # Errors
/// As [`dataset`].
pub fn small_room(root: &Path) -> sfm_core::Result<PathBuf> {
    dataset(
        root,
        "room8",
        SceneKind::Room,
        &SceneOptions {
            views: 8,
            width: 480,
            height: 360,
            ..Default::default()
        },
    )
}
