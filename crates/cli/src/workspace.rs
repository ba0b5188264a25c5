//! The workspace folder (layout in `shared/product.md`): `manifest.json` records the inputs (names, sizes,
//! content hashes), and for every stage a key — a hash of its options and of the key of the stage before it —
//! so a rerun redoes only the stages whose inputs or options changed. The manifest is rewritten atomically
//! after each stage; a run killed mid-stage leaves the old key, so that stage runs again.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sfm_core::hash::Fnv64;
use sfm_core::io::write_atomic;

use crate::error::{Error, Result};

/// Manifest format version.
pub const MANIFEST_VERSION: u32 = 1;

/// One input image as recorded.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct InputRecord {
    /// File name.
    pub name: String,
    /// Size, bytes.
    pub bytes: u64,
    /// Content hash (FNV-1a 64).
    pub hash: String,
}

/// One finished stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageRecord {
    /// Hash of its options and upstream key.
    pub key: String,
    /// Wall time of the run that produced it, seconds.
    pub seconds: f64,
}

/// `manifest.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Format version.
    pub version: u32,
    /// The sfm version that wrote it.
    pub tool: String,
    /// Input images.
    pub inputs: Vec<InputRecord>,
    /// Options of the run, for people reading the file.
    pub options: serde_json::Value,
    /// Working resolution facts (scale of the depth maps' intrinsics against the cameras in `sparse/`).
    pub working: serde_json::Value,
    /// Finished stages by name.
    pub stages: BTreeMap<String, StageRecord>,
}

/// An open workspace.
pub struct Workspace {
    /// Its folder.
    pub dir: PathBuf,
    /// The manifest as last written (or read).
    pub manifest: Manifest,
    force: bool,
}

/// Key of a stage: hash of the upstream key and the stage's option text.
pub fn stage_key(upstream: &str, options: &str) -> String {
    let mut h = Fnv64::default();
    h.update(upstream.as_bytes());
    h.update(&[0]);
    h.update(options.as_bytes());
    h.hex()
}

impl Workspace {
    /// Opens (creating) `dir`; an unreadable or old manifest starts fresh. With `force` nothing is reused.
    ///
    /// # Errors
    /// [`Error::Output`] when the folder cannot be created or written.
    pub fn open(dir: &Path, force: bool) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| Error::Output {
            path: dir.to_path_buf(),
            reason: e.to_string(),
        })?;
        check_writable(dir)?;
        let manifest = std::fs::read(dir.join("manifest.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<Manifest>(&b).ok())
            .filter(|m| m.version == MANIFEST_VERSION && !force)
            .unwrap_or_default();
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest,
            force,
        })
    }

    /// Whether `stage` finished with this `key` in an earlier run.
    pub fn is_done(&self, stage: &str, key: &str) -> bool {
        !self.force
            && self
                .manifest
                .stages
                .get(stage)
                .is_some_and(|s| s.key == key)
    }

    /// Records a finished stage and rewrites the manifest.
    ///
    /// # Errors
    /// [`Error::Core`] when the manifest cannot be written.
    pub fn finish(&mut self, stage: &str, key: &str, seconds: f64) -> Result<()> {
        self.manifest.stages.insert(
            stage.to_string(),
            StageRecord {
                key: key.to_string(),
                seconds,
            },
        );
        self.save()
    }

    /// Writes the manifest atomically.
    ///
    /// # Errors
    /// [`Error::Core`] on write failure.
    pub fn save(&mut self) -> Result<()> {
        self.manifest.version = MANIFEST_VERSION;
        self.manifest.tool = format!("sfm {}", env!("CARGO_PKG_VERSION"));
        let bytes = serde_json::to_vec_pretty(&self.manifest).map_err(|e| Error::Output {
            path: self.dir.join("manifest.json"),
            reason: e.to_string(),
        })?;
        write_atomic(&self.dir.join("manifest.json"), &bytes)?;
        Ok(())
    }

    /// A path inside the workspace, its folder created.
    ///
    /// # Errors
    /// [`Error::Output`] when the folder cannot be created.
    pub fn path(&self, sub: &str, file: &str) -> Result<PathBuf> {
        let d = self.dir.join(sub);
        std::fs::create_dir_all(&d).map_err(|e| Error::Output {
            path: d.clone(),
            reason: e.to_string(),
        })?;
        Ok(d.join(file))
    }
}

/// Checks that files can be created in `dir` (by creating and removing a probe).
///
/// # Errors
/// [`Error::Output`] naming `dir`.
pub fn check_writable(dir: &Path) -> Result<()> {
    let probe = dir.join(format!(".sfm-write-probe-{}", std::process::id()));
    std::fs::write(&probe, b"").map_err(|e| Error::Output {
        path: dir.to_path_buf(),
        reason: format!("not writable ({e})"),
    })?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// The photo folder recorded in a workspace's manifest (by an earlier `reconstruct` or stage command).
///
/// # Errors
/// [`Error::Input`] when the workspace has no readable manifest or it records no folder.
pub fn recorded_photos(workspace: &Path) -> Result<PathBuf> {
    let path = workspace.join("manifest.json");
    let bad = |reason: &str| Error::Input {
        path: path.clone(),
        reason: format!("{reason}; pass --photos DIR"),
    };
    let bytes = std::fs::read(&path).map_err(|_| bad("no manifest (not a workspace yet)"))?;
    let m: Manifest = serde_json::from_slice(&bytes).map_err(|_| bad("unreadable manifest"))?;
    m.options
        .get("photos_dir")
        .and_then(|v| v.as_str())
        .map(PathBuf::from)
        .ok_or_else(|| bad("the manifest records no photo folder"))
}
