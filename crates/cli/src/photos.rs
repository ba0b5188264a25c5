//! The photo folder: listing, loading (EXIF orientation applied, downscaled to the working size), content
//! hashes for the workspace, and the cameras: one per distinct (size, EXIF camera) unless a single camera is
//! asked for, with intrinsics from the user, from the EXIF 35 mm-equivalent focal length, or COLMAP's prior
//! f = 1.2 max(width, height).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use sfm_core::hash::hash_hex;
use sfm_core::image::size_within;
use sfm_core::io::exif::{read_exif_camera, ExifCamera};
use sfm_core::{default_focal_length_px, Camera, CameraId, ImageF32, Mask, PinholeCamera};

use crate::error::{Error, Result};
use crate::progress::Progress;

/// A photo loaded at the working resolution.
#[derive(Clone, Debug)]
pub struct Photo {
    /// Path of the file.
    pub path: PathBuf,
    /// File name (the view's name); relative path when listed recursively.
    pub name: String,
    /// File size, bytes.
    pub bytes: u64,
    /// Content hash (FNV-1a 64, hex).
    pub hash: String,
    /// Size after EXIF orientation, before downscaling.
    pub original_size: (u32, u32),
    /// RGB in [0, 1] at the working resolution.
    pub rgb: ImageF32,
    /// EXIF camera facts.
    pub exif: Option<ExifCamera>,
}

/// The camera model to estimate.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum CameraModel {
    /// One focal length, no distortion (COLMAP's SIMPLE_PINHOLE).
    SimplePinhole,
    /// No distortion (COLMAP's PINHOLE: fx, fy; bundle adjustment holds their ratio).
    Pinhole,
    /// One radial coefficient (COLMAP's SIMPLE_RADIAL); the default for photos.
    #[default]
    SimpleRadial,
    /// Two radial coefficients (COLMAP's RADIAL).
    Radial,
    /// Two radial and two tangential coefficients (COLMAP's OPENCV).
    Opencv,
    /// An equidistant fisheye with four coefficients (COLMAP's OPENCV_FISHEYE).
    OpencvFisheye,
}

impl CameraModel {
    /// COLMAP's name of the model.
    pub fn colmap_name(self) -> &'static str {
        match self {
            Self::SimplePinhole => "SIMPLE_PINHOLE",
            Self::Pinhole => "PINHOLE",
            Self::SimpleRadial => "SIMPLE_RADIAL",
            Self::Radial => "RADIAL",
            Self::Opencv => "OPENCV",
            Self::OpencvFisheye => "OPENCV_FISHEYE",
        }
    }
}

impl std::str::FromStr for CameraModel {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let all = [
            Self::SimplePinhole,
            Self::Pinhole,
            Self::SimpleRadial,
            Self::Radial,
            Self::Opencv,
            Self::OpencvFisheye,
        ];
        let wanted = s.to_ascii_uppercase().replace('-', "_");
        all.into_iter()
            .find(|m| m.colmap_name() == wanted)
            .ok_or_else(|| {
                format!("unknown camera model {s:?} (simple-pinhole, pinhole, simple-radial, radial, opencv or opencv-fisheye)")
            })
    }
}

/// Known pinhole intrinsics of the original images, pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Focal length x.
    pub fx: f64,
    /// Focal length y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
}

impl std::str::FromStr for Intrinsics {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let v: Vec<f64> = s
            .split(',')
            .map(|p| p.trim().parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| format!("intrinsics {s:?}: expected four numbers fx,fy,cx,cy"))?;
        let [fx, fy, cx, cy] = v[..] else {
            return Err(format!(
                "intrinsics {s:?}: expected four numbers fx,fy,cx,cy, got {}",
                v.len()
            ));
        };
        if !(fx > 0.0
            && fy > 0.0
            && fx.is_finite()
            && fy.is_finite()
            && cx.is_finite()
            && cy.is_finite())
        {
            return Err(format!(
                "intrinsics {s:?}: focal lengths must be positive and finite"
            ));
        }
        if fx / fy > 4.0 || fy / fx > 4.0 {
            return Err(format!(
                "intrinsics {s:?}: fx and fy differ by more than 4x"
            ));
        }
        Ok(Self { fx, fy, cx, cy })
    }
}

/// How cameras are assigned.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CameraOptions {
    /// Known intrinsics of the original images (then held fixed), if any.
    pub intrinsics: Option<Intrinsics>,
    /// Model to estimate when intrinsics are unknown.
    pub model: CameraModel,
    /// One camera for all images of the same size, whatever their EXIF camera.
    pub single_camera: bool,
    /// One camera per subfolder (COLMAP's PER_FOLDER, with `--recursive`: a folder per camera of a rig
    /// or a capture), besides size and EXIF camera.
    pub camera_per_folder: bool,
}

const EXTENSIONS: [&str; 6] = ["jpg", "jpeg", "png", "tif", "tiff", "webp"];

/// Image files of `dir` (by extension, sorted by name; subfolders when `recursive`).
///
/// # Errors
/// [`Error::Input`] when the folder is missing, not a folder, unreadable, or has fewer than two images.
pub fn list_photos(dir: &Path, recursive: bool) -> Result<Vec<PathBuf>> {
    let bad = |reason: String| Error::Input {
        path: dir.to_path_buf(),
        reason,
    };
    if !dir.exists() {
        return Err(bad("no such folder".into()));
    }
    if !dir.is_dir() {
        return Err(bad("not a folder".into()));
    }
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries = std::fs::read_dir(&d).map_err(|e| bad(format!("cannot read folder: {e}")))?;
        for entry in entries.flatten() {
            let p = entry.path();
            if p.is_dir() {
                if recursive {
                    stack.push(p);
                }
                continue;
            }
            let ext = p
                .extension()
                .and_then(|e| e.to_str())
                .map(str::to_ascii_lowercase)
                .unwrap_or_default();
            if EXTENSIONS.contains(&ext.as_str()) {
                out.push(p);
            }
        }
    }
    out.sort();
    match out.len() {
        0 => Err(bad(
            "no images (.jpg, .jpeg, .png, .tif, .tiff, .webp) in the folder".into(),
        )),
        1 => Err(bad(format!(
            "only one image ({}); structure from motion needs at least two overlapping photos",
            out[0].display()
        ))),
        _ => Ok(out),
    }
}

/// Loads every file, skipping (with the reason) those that cannot be decoded; downscales to `max_size`.
pub fn load_photos(
    root: &Path,
    paths: &[PathBuf],
    max_size: u32,
    progress: &Progress,
) -> (Vec<Photo>, Vec<(PathBuf, String)>) {
    let task = progress.stage("load", paths.len());
    let results: Vec<std::result::Result<Photo, (PathBuf, String)>> = paths
        .par_iter()
        .map(|p| {
            let r = load_one(root, p, max_size);
            task.inc();
            r.map_err(|e| (p.clone(), e))
        })
        .collect();
    let mut photos = Vec::new();
    let mut skipped = Vec::new();
    let mut stems = std::collections::HashSet::new();
    for r in results {
        match r {
            Ok(photo) => {
                let stem = view_stem(&photo.name);
                if stems.insert(stem.clone()) {
                    photos.push(photo);
                } else {
                    skipped.push((
                        photo.path.clone(),
                        format!(
                            "another image is also named {stem} (depth maps are named by the stem)"
                        ),
                    ));
                }
            }
            Err(e) => skipped.push(e),
        }
    }
    (photos, skipped)
}

/// The image name without extension (`NAME` of `depth/NAME.npy`); subfolders joined with `_`.
pub fn view_stem(name: &str) -> String {
    let p = Path::new(name);
    let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or(name);
    match p
        .parent()
        .and_then(|d| d.to_str())
        .filter(|d| !d.is_empty())
    {
        Some(dir) => format!("{}_{stem}", dir.replace(['/', '\\'], "_")),
        None => stem.to_string(),
    }
}

fn load_one(root: &Path, path: &Path, max_size: u32) -> std::result::Result<Photo, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read: {e}"))?;
    let img = sfm_core::image::load_image(path).map_err(|e| match e {
        sfm_core::Error::Image { source, .. } => format!("not a readable image ({source})"),
        other => other.to_string(),
    })?;
    let (w, h) = (img.width(), img.height());
    if w < 16 || h < 16 {
        return Err(format!("image too small ({w}x{h})"));
    }
    let rgb = ImageF32::rgb_from_dynamic(&img);
    drop(img);
    let (tw, th) = size_within(w, h, max_size);
    let rgb = if (tw, th) != (w, h) {
        rgb.resized(tw, th)
    } else {
        rgb
    };
    Ok(Photo {
        path: path.to_path_buf(),
        name: photo_name(root, path),
        bytes: bytes.len() as u64,
        hash: hash_hex(&bytes),
        original_size: (w, h),
        rgb,
        exif: read_exif_camera(path),
    })
}

/// A photo's name: its path relative to the photo folder, with `/` separators (the view's name).
fn photo_name(root: &Path, path: &Path) -> String {
    path.strip_prefix(root)
        .unwrap_or(path)
        .to_string_lossy()
        .replace('\\', "/")
}

/// The photos among `paths` (the folder's listing) that `names` lists, in the list's order; names are
/// relative to `root`, as `--image-list` gives them (blank lines and `#` comments skipped by the caller).
///
/// # Errors
/// [`Error::Input`] naming the first listed photo that is not in the folder.
pub fn listed_photos(root: &Path, paths: &[PathBuf], names: &[String]) -> Result<Vec<PathBuf>> {
    let by_name: BTreeMap<String, &PathBuf> = paths
        .iter()
        .map(|p| {
            let name = photo_name(root, p);
            (name, p)
        })
        .collect();
    names
        .iter()
        .map(|n| {
            by_name
                .get(n.as_str())
                .map(|p| (*p).clone())
                .ok_or_else(|| Error::Input {
                    path: root.join(n),
                    reason: "listed in --image-list but not a photo of the folder".into(),
                })
        })
        .collect()
}

/// The masks of a photo folder ([`read_masks`]), by photo name, each with the hash of its file.
#[derive(Clone, Debug, Default)]
pub struct Masks {
    /// Mask and file hash by photo name.
    pub by_name: BTreeMap<String, (Mask, String)>,
}

impl Masks {
    /// The mask of photo `name`.
    pub fn get(&self, name: &str) -> Option<&Mask> {
        self.by_name.get(name).map(|(m, _)| m)
    }

    /// Every mask's name and hash, for a stage key.
    pub fn key(&self) -> String {
        self.by_name
            .iter()
            .map(|(n, (_, h))| format!("{n}:{h}"))
            .collect::<Vec<_>>()
            .join(",")
    }
}

/// Reads the masks in `dir` for the photos `paths` under `root`, in COLMAP's convention: photo `NAME`
/// (its path relative to `root`) takes `dir/NAME.png`, else `dir/STEM.png` (`IMG_1.jpg` → `IMG_1.png`);
/// 0 = ignore. Files that are not readable images are left to the photo loader, which skips them.
///
/// # Errors
/// [`Error::Input`] naming the file: a photo without a mask, a mask that does not decode, or one whose
/// size is not its photo's.
pub fn read_masks(dir: &Path, root: &Path, paths: &[PathBuf]) -> Result<Masks> {
    if !dir.is_dir() {
        return Err(Error::Input {
            path: dir.to_path_buf(),
            reason: "no such mask folder".into(),
        });
    }
    let mut masks = Masks::default();
    for path in paths {
        let Ok((w, h)) = sfm_core::image::oriented_dimensions(path) else {
            continue;
        };
        let name = photo_name(root, path);
        let stem = Path::new(&name).with_extension("png");
        let candidates = [dir.join(format!("{name}.png")), dir.join(stem)];
        let Some(file) = candidates.iter().find(|c| c.is_file()) else {
            return Err(Error::Input {
                path: candidates[0].clone(),
                reason: format!(
                    "no mask for photo {name} (expected {name}.png or {})",
                    candidates[1]
                        .file_name()
                        .map_or_else(String::new, |f| f.to_string_lossy().into_owned())
                ),
            });
        };
        let bad = |reason: String| Error::Input {
            path: file.clone(),
            reason,
        };
        let bytes = std::fs::read(file).map_err(|e| bad(format!("cannot read: {e}")))?;
        let mask =
            Mask::decode(&bytes, file).map_err(|e| bad(format!("not a readable mask ({e})")))?;
        // The photo's size after EXIF orientation, as it is loaded.
        if (mask.width, mask.height) != (w, h) {
            return Err(bad(format!(
                "mask is {}x{}, its photo {name} is {w}x{h}",
                mask.width, mask.height
            )));
        }
        masks.by_name.insert(name, (mask, hash_hex(&bytes)));
    }
    Ok(masks)
}

/// Cameras for the photos (at their working resolution) and the camera id of each photo.
///
/// # Errors
/// [`Error::Input`] when given intrinsics do not fit an image (principal point outside it).
pub fn assign_cameras(
    photos: &[Photo],
    options: &CameraOptions,
) -> Result<(BTreeMap<CameraId, Camera>, Vec<CameraId>)> {
    let mut keys: Vec<(u32, u32, String)> = Vec::new();
    let mut ids = Vec::with_capacity(photos.len());
    let mut cameras = BTreeMap::new();
    for p in photos {
        let make = p
            .exif
            .as_ref()
            .map(|e| e.make_model.clone())
            .unwrap_or_default();
        // One camera per image size at least: intrinsics in pixels cannot be shared across sizes.
        let make = if options.single_camera {
            String::new()
        } else {
            make
        };
        let folder = if options.camera_per_folder {
            Path::new(&p.name)
                .parent()
                .map(|f| f.to_string_lossy().into_owned())
                .unwrap_or_default()
        } else {
            String::new()
        };
        let key = (
            p.original_size.0,
            p.original_size.1,
            format!("{make}\u{0}{folder}"),
        );
        let idx = match keys.iter().position(|k| *k == key) {
            Some(i) => i,
            None => {
                keys.push(key);
                let id = keys.len() as CameraId;
                cameras.insert(id, camera_for(p, options)?);
                keys.len() - 1
            }
        };
        ids.push(idx as CameraId + 1);
    }
    Ok((cameras, ids))
}

/// The photo's focal length in pixels of its original size from EXIF, if it has one.
fn exif_focal_px(p: &Photo) -> Option<f64> {
    let (w0, h0) = p.original_size;
    p.exif.as_ref().and_then(|e| e.focal_px(w0, h0))
}

/// The cameras of [`assign_cameras`] (without given intrinsics) whose focal length is the prior: each
/// camera takes its focal length from its first photo's EXIF, or the prior without one.
pub fn prior_focal_cameras(photos: &[Photo], camera_of: &[CameraId]) -> Vec<CameraId> {
    let mut seen = Vec::new();
    let mut prior = Vec::new();
    for (p, &id) in photos.iter().zip(camera_of) {
        if !seen.contains(&id) {
            seen.push(id);
            if exif_focal_px(p).is_none() {
                prior.push(id);
            }
        }
    }
    prior.sort_unstable();
    prior
}

fn camera_for(p: &Photo, options: &CameraOptions) -> Result<Camera> {
    let (w0, h0) = p.original_size;
    let (w, h) = (p.rgb.width, p.rgb.height);
    let (sx, sy) = (f64::from(w) / f64::from(w0), f64::from(h) / f64::from(h0));
    if let Some(k) = options.intrinsics {
        if !(k.cx > 0.0 && k.cx < f64::from(w0) && k.cy > 0.0 && k.cy < f64::from(h0)) {
            return Err(Error::Input {
                path: p.path.clone(),
                reason: format!(
                    "--intrinsics principal point ({}, {}) lies outside this {w0}x{h0} image",
                    k.cx, k.cy
                ),
            });
        }
        return Ok(Camera::Pinhole(PinholeCamera {
            width: w,
            height: h,
            fx: k.fx * sx,
            fy: k.fy * sy,
            cx: k.cx * sx,
            cy: k.cy * sy,
        }));
    }
    let f0 = exif_focal_px(p).unwrap_or_else(|| default_focal_length_px(w0, h0));
    let f = f0 * 0.5 * (sx + sy);
    let (cx, cy) = (f64::from(w) / 2.0, f64::from(h) / 2.0);
    // The prior: focal length f, the principal point at the centre, no distortion.
    let model = options.model.colmap_name();
    let params: Vec<f64> = match options.model {
        CameraModel::SimplePinhole => vec![f, cx, cy],
        CameraModel::Pinhole => vec![f, f, cx, cy],
        CameraModel::SimpleRadial => vec![f, cx, cy, 0.0],
        CameraModel::Radial => vec![f, cx, cy, 0.0, 0.0],
        CameraModel::Opencv | CameraModel::OpencvFisheye => vec![f, f, cx, cy, 0.0, 0.0, 0.0, 0.0],
    };
    Camera::from_colmap(model, w, h, &params).map_err(|e| Error::Input {
        path: p.path.clone(),
        reason: format!("cannot make a {model} camera for it ({e})"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn photo(name: &str, size: (u32, u32)) -> Photo {
        Photo {
            path: PathBuf::from(name),
            name: name.into(),
            bytes: 0,
            hash: String::new(),
            original_size: size,
            rgb: ImageF32 {
                width: size.0,
                height: size.1,
                channels: 3,
                data: vec![0.0; (size.0 * size.1 * 3) as usize],
            },
            exif: None,
        }
    }

    #[test]
    fn cameras_are_shared_by_size_and_split_by_folder_when_asked() {
        let photos = [
            photo("left/a.jpg", (64, 48)),
            photo("left/b.jpg", (64, 48)),
            photo("right/a.jpg", (64, 48)),
            photo("c.jpg", (48, 64)),
        ];
        let (cameras, of) = assign_cameras(&photos, &CameraOptions::default()).unwrap();
        assert_eq!((cameras.len(), of), (2, vec![1, 1, 1, 2]));
        let per_folder = CameraOptions {
            camera_per_folder: true,
            ..Default::default()
        };
        let (cameras, of) = assign_cameras(&photos, &per_folder).unwrap();
        assert_eq!((cameras.len(), of), (3, vec![1, 1, 2, 3]));
    }

    #[test]
    fn an_image_list_keeps_its_order_and_names_what_is_missing() {
        let root = Path::new("/photos");
        let paths = vec![
            root.join("a.jpg"),
            root.join("sub/b.jpg"),
            root.join("c.jpg"),
        ];
        let names = vec!["c.jpg".to_string(), "sub/b.jpg".to_string()];
        assert_eq!(
            listed_photos(root, &paths, &names).unwrap(),
            vec![root.join("c.jpg"), root.join("sub/b.jpg")]
        );
        let e = listed_photos(root, &paths, &["d.jpg".to_string()]).unwrap_err();
        assert!(e.to_string().contains("d.jpg"), "{e}");
    }
}
