//! Known poses for `--poses`: a COLMAP model folder (text or binary), or a
//! `cameras.json` file listing each image's world-to-camera transform as a 3x4 (or 4x4) row-major matrix,
//! the same convention as COLMAP's images.txt (`x_cam = R x_world + t`):
//!
//! ```json
//! {"images": [{"name": "IMG_0001.jpg", "cam_from_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]}]}
//! ```
//!
//! A COLMAP model's `cameras.txt` gives the intrinsics too, as does an image's optional `"intrinsics": [fx,
//! fy, cx, cy]` (pixels of the original image) in a cameras.json ([`KnownPosesFile::cameras`]).

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Matrix3, Matrix3x4};
use serde::Deserialize;
use sfm_core::io::colmap::read_model;
use sfm_core::{Camera, CameraId, Rigid3, ViewId};

use crate::error::{Error, Result};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CamerasJson {
    images: Vec<PosedImage>,
}

/// One image of a cameras.json.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PosedImage {
    name: String,
    cam_from_world: Vec<Vec<f64>>,
    /// Pinhole `[fx, fy, cx, cy]` of the original image, pixels (optional).
    #[serde(default)]
    intrinsics: Option<[f64; 4]>,
}

/// Largest deviation of `RᵀR` from the identity accepted as a rotation.
const MAX_ROTATION_ERROR: f64 = 1e-3;

/// A known-poses input, read once: a COLMAP model or a cameras.json.
pub enum KnownPosesFile {
    /// A COLMAP model folder (text or binary).
    Model {
        /// The folder.
        dir: std::path::PathBuf,
        /// Its model.
        model: sfm_core::Reconstruction,
    },
    /// A cameras.json file.
    Json {
        /// The file.
        path: std::path::PathBuf,
        /// Its images.
        images: Vec<PosedImage>,
    },
}

impl KnownPosesFile {
    /// Reads `path` (a COLMAP model folder or a `.json` file).
    ///
    /// # Errors
    /// [`Error::Input`] naming the file when it is unreadable or malformed.
    pub fn read(path: &Path) -> Result<Self> {
        let bad = |reason: String| Error::Input {
            path: path.to_path_buf(),
            reason,
        };
        if path.is_dir() {
            let model =
                read_model(path).map_err(|e| bad(format!("not a readable COLMAP model ({e})")))?;
            return Ok(Self::Model {
                dir: path.to_path_buf(),
                model,
            });
        }
        let text = std::fs::read_to_string(path)
            .map_err(|e| bad(format!("cannot read the poses file ({e})")))?;
        let json: CamerasJson = serde_json::from_str(&text).map_err(|e| {
            bad(format!("not a cameras.json ({e}); expected {{\"images\": [{{\"name\": ..., \"cam_from_world\": 3x4 rows}}]}}"))
        })?;
        Ok(Self::Json {
            path: path.to_path_buf(),
            images: json.images,
        })
    }

    /// The poses by view id (the index in `names`, the photos' names, + 1).
    ///
    /// # Errors
    /// [`Error::Input`] naming the file: a matrix that is not a rigid transform, an image that is not among
    /// `names` or is posed twice, or fewer than two posed images.
    pub fn poses(&self, names: &[&str]) -> Result<BTreeMap<ViewId, Rigid3>> {
        let bad = |file: &Path, reason: String| Error::Input {
            path: file.to_path_buf(),
            reason,
        };
        let (named, file): (Vec<(String, Rigid3)>, _) = match self {
            Self::Model { dir, model } => (
                model
                    .views
                    .values()
                    .filter_map(|v| Some((v.name.clone(), v.cam_from_world?)))
                    .collect(),
                dir.join("images.txt"),
            ),
            Self::Json { path, images } => (
                images
                    .iter()
                    .map(|im| {
                        let pose = rigid_from_rows(&im.cam_from_world)
                            .map_err(|reason| bad(path, format!("image {}: {reason}", im.name)))?;
                        Ok((im.name.clone(), pose))
                    })
                    .collect::<Result<_>>()?,
                path.clone(),
            ),
        };
        let mut poses = BTreeMap::new();
        let mut missing = Vec::new();
        for (name, pose) in named {
            match names.iter().position(|n| *n == name) {
                Some(i) => {
                    if poses.insert(i as ViewId + 1, pose).is_some() {
                        return Err(bad(&file, format!("image {name} is posed twice")));
                    }
                }
                None => missing.push(name),
            }
        }
        if !missing.is_empty() {
            return Err(bad(
                &file,
                format!(
                    "names images that are not in the photo folder: {}",
                    missing.join(", ")
                ),
            ));
        }
        if poses.len() < 2 {
            return Err(bad(&file, "fewer than two posed images".into()));
        }
        Ok(poses)
    }

    /// For each photo, the camera the input gives its image, scaled to the photo's working size, with a
    /// camera id: a COLMAP model's camera and id; a cameras.json image's optional `intrinsics`, one id
    /// per distinct value. `None` for a photo without one.
    ///
    /// # Errors
    /// [`Error::Input`] naming `cameras.txt` when a model camera's aspect ratio differs from its photo's (the
    /// model was made from other images), or the cameras.json when an image's intrinsics do not fit it.
    pub fn cameras(&self, photos: &[PhotoSize]) -> Result<Vec<Option<(CameraId, Camera)>>> {
        match self {
            Self::Model { dir, model } => model_cameras(&dir.join("cameras.txt"), model, photos),
            Self::Json { path, images } => json_cameras(path, images, photos),
        }
    }
}

/// Largest relative difference between a model camera's aspect ratio and its photo's.
const MAX_ASPECT_MISMATCH: f64 = 0.01;

/// One photo as [`KnownPosesFile::cameras`] needs it.
pub struct PhotoSize<'a> {
    /// File name (the view's name).
    pub name: &'a str,
    /// Size before downscaling.
    pub original: (u32, u32),
    /// Working size.
    pub working: (u32, u32),
}

/// The model's camera of each posed photo (see [`KnownPosesFile::cameras`]).
fn model_cameras(
    file: &Path,
    model: &sfm_core::Reconstruction,
    photos: &[PhotoSize],
) -> Result<Vec<Option<(CameraId, Camera)>>> {
    photos
        .iter()
        .map(|p| {
            let Some(view) = model
                .views
                .values()
                .find(|v| v.name == p.name && v.cam_from_world.is_some())
            else {
                return Ok(None);
            };
            let Some(camera) = model.cameras.get(&view.camera_id) else {
                return Ok(None);
            };
            let (cw, ch) = camera.size();
            let (w0, h0) = p.original;
            let aspect = |w: u32, h: u32| f64::from(w) / f64::from(h.max(1));
            if (aspect(cw, ch) / aspect(w0, h0) - 1.0).abs() > MAX_ASPECT_MISMATCH {
                return Err(Error::Input {
                    path: file.to_path_buf(),
                    reason: format!(
                        "camera {} is {cw}x{ch} but image {} is {w0}x{h0}: a different aspect ratio",
                        view.camera_id, p.name
                    ),
                });
            }
            Ok(Some((
                view.camera_id,
                camera.scaled_to(p.working.0, p.working.1),
            )))
        })
        .collect()
}

/// The optional `intrinsics` of a cameras.json's images, one camera id per distinct value.
fn json_cameras(
    path: &Path,
    images: &[PosedImage],
    photos: &[PhotoSize],
) -> Result<Vec<Option<(CameraId, Camera)>>> {
    let bad = |reason: String| Error::Input {
        path: path.to_path_buf(),
        reason,
    };
    let mut distinct: Vec<[f64; 4]> = Vec::new();
    photos
        .iter()
        .map(|p| {
            let Some(k) = images
                .iter()
                .find(|im| im.name == p.name)
                .and_then(|im| im.intrinsics)
            else {
                return Ok(None);
            };
            let [fx, fy, cx, cy] = k;
            let (w0, h0) = p.original;
            let focal_ok = fx > 0.0 && fy > 0.0 && fx.is_finite() && fy.is_finite();
            let centre_ok = cx > 0.0 && cx < f64::from(w0) && cy > 0.0 && cy < f64::from(h0);
            if !(focal_ok && centre_ok) {
                return Err(bad(format!(
                    "image {}: intrinsics {k:?} are not [fx, fy, cx, cy] of its {w0}x{h0} pixels \
                     (positive focal lengths, the principal point inside)",
                    p.name
                )));
            }
            let index = match distinct.iter().position(|d| *d == k) {
                Some(i) => i,
                None => {
                    distinct.push(k);
                    distinct.len() - 1
                }
            };
            let camera = Camera::Pinhole(sfm_core::PinholeCamera {
                width: w0,
                height: h0,
                fx,
                fy,
                cx,
                cy,
            });
            Ok(Some((
                index as CameraId + 1,
                camera.scaled_to(p.working.0, p.working.1),
            )))
        })
        .collect()
}

/// Cameras and each photo's camera id with `known` (from [`KnownPosesFile::cameras`]) in place of the
/// assigned ones: one camera per model camera and working size, the others kept.
pub fn use_known_cameras(
    cameras: &BTreeMap<CameraId, Camera>,
    camera_of: &[CameraId],
    known: Vec<Option<(CameraId, Camera)>>,
) -> (BTreeMap<CameraId, Camera>, Vec<CameraId>) {
    #[derive(PartialEq)]
    enum Key {
        Model(CameraId, (u32, u32)),
        Assigned(CameraId),
    }
    let mut keys: Vec<Key> = Vec::new();
    let mut out = BTreeMap::new();
    let mut ids = Vec::with_capacity(camera_of.len());
    for (&assigned, k) in camera_of.iter().zip(known) {
        let (key, camera) = match k {
            Some((model_id, c)) => (Key::Model(model_id, c.size()), Some(c)),
            None => (Key::Assigned(assigned), cameras.get(&assigned).copied()),
        };
        let id = match keys.iter().position(|x| *x == key) {
            Some(i) => i as CameraId + 1,
            None => {
                keys.push(key);
                let id = keys.len() as CameraId;
                if let Some(c) = camera {
                    out.insert(id, c);
                }
                id
            }
        };
        ids.push(id);
    }
    (out, ids)
}

/// A rigid transform from 3 rows of 4 (or 4 with the last `0 0 0 1`).
fn rigid_from_rows(rows: &[Vec<f64>]) -> std::result::Result<Rigid3, String> {
    let shape_ok = (rows.len() == 3 || rows.len() == 4) && rows.iter().all(|r| r.len() == 4);
    if !shape_ok {
        return Err("cam_from_world must be 3 rows of 4 numbers (or 4 rows ending 0 0 0 1)".into());
    }
    if rows.iter().flatten().any(|v| !v.is_finite()) {
        return Err("cam_from_world has a value that is not finite".into());
    }
    if let Some(last) = rows.get(3) {
        if last
            .iter()
            .zip([0.0, 0.0, 0.0, 1.0])
            .any(|(a, b)| (a - b).abs() > 1e-9)
        {
            return Err("the 4th row of cam_from_world must be 0 0 0 1".into());
        }
    }
    let m = Matrix3x4::from_fn(|i, j| rows[i][j]);
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if err > MAX_ROTATION_ERROR || r.determinant() <= 0.0 {
        return Err(format!(
            "the left 3x3 of cam_from_world is not a rotation (|RᵀR − I| = {err:.2e}, det = {:.3})",
            r.determinant()
        ));
    }
    Ok(Rigid3::from_matrix3x4(&m))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, text: &str) -> std::path::PathBuf {
        let p = dir.join("cameras.json");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn a_cameras_json_gives_the_poses_by_photo_index() {
        let dir = tempfile::tempdir().unwrap();
        let c = 0.6f64;
        let s = 0.8f64;
        let p = write(
            dir.path(),
            &format!(
                r#"{{"images": [
                {{"name": "b.jpg", "cam_from_world": [[{c}, -{s}, 0, 1], [{s}, {c}, 0, 2], [0, 0, 1, 3]]}},
                {{"name": "a.jpg", "cam_from_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}}
            ]}}"#
            ),
        );
        let poses = KnownPosesFile::read(&p)
            .and_then(|f| f.poses(&["a.jpg", "b.jpg", "c.jpg"]))
            .unwrap();
        assert_eq!(poses.len(), 2);
        let b = poses[&2];
        assert!((b.translation - nalgebra::Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-12);
        let r = b.rotation_matrix();
        assert!(
            (r[(0, 0)] - c).abs() < 1e-9 && (r[(1, 0)] - s).abs() < 1e-9,
            "{r}"
        );
        assert!(poses[&1].rotation_angle_deg_to(&Rigid3::identity()) < 1e-9);
    }

    #[test]
    fn bad_cameras_json_files_are_named_with_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let ph = ["a.jpg", "b.jpg"];
        let id = "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]";
        let cases = [
            ("{\"frames\": []}".to_string(), "not a cameras.json"),
            (
                r#"{"images": [{"name": "a.jpg", "cam_from_world": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}]}"#
                    .to_string(),
                "image a.jpg: cam_from_world must be 3 rows of 4",
            ),
            (
                format!(
                    r#"{{"images": [{{"name": "a.jpg", "cam_from_world": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]}}, {{"name": "b.jpg", "cam_from_world": {id}}}]}}"#
                ),
                "image a.jpg: the left 3x3 of cam_from_world is not a rotation",
            ),
            (
                format!(
                    r#"{{"images": [{{"name": "a.jpg", "cam_from_world": {id}}}, {{"name": "z.jpg", "cam_from_world": {id}}}]}}"#
                ),
                "not in the photo folder: z.jpg",
            ),
            (
                format!(r#"{{"images": [{{"name": "a.jpg", "cam_from_world": {id}}}]}}"#),
                "fewer than two posed images",
            ),
            (
                format!(
                    r#"{{"images": [{{"name": "a.jpg", "cam_from_world": {id}}}, {{"name": "a.jpg", "cam_from_world": {id}}}]}}"#
                ),
                "image a.jpg is posed twice",
            ),
        ];
        for (text, expected) in cases {
            let p = write(dir.path(), &text);
            let e = KnownPosesFile::read(&p)
                .and_then(|f| f.poses(&ph))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(expected) && e.contains("cameras.json"),
                "{e} (expected {expected})"
            );
        }
        let e = KnownPosesFile::read(&dir.path().join("none.json"))
            .and_then(|f| f.poses(&ph))
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.json") && e.contains("cannot read"), "{e}");
    }

    fn model_with(camera: Camera, names: &[&str]) -> sfm_core::Reconstruction {
        let mut r = sfm_core::Reconstruction::default();
        r.cameras.insert(7, camera);
        for (i, n) in names.iter().enumerate() {
            r.views.insert(
                i as ViewId + 1,
                sfm_core::View {
                    name: (*n).to_string(),
                    camera_id: 7,
                    cam_from_world: Some(Rigid3::identity()),
                    observations: Vec::new(),
                },
            );
        }
        r
    }

    #[test]
    fn a_colmap_model_gives_its_cameras_scaled_to_the_working_size() {
        let dir = tempfile::tempdir().unwrap();
        let camera =
            Camera::from_colmap("PINHOLE", 1000, 750, &[800.0, 810.0, 500.0, 370.0]).unwrap();
        sfm_core::io::colmap::write_text_model(
            &model_with(camera, &["a.jpg", "b.jpg"]),
            dir.path(),
        )
        .unwrap();
        let photo = |name| PhotoSize {
            name,
            original: (2000, 1500),
            working: (400, 300),
        };
        let photos = [photo("a.jpg"), photo("c.jpg"), photo("b.jpg")];
        let known = KnownPosesFile::read(dir.path())
            .and_then(|f| f.cameras(&photos))
            .unwrap();
        let (id, c) = known[0].unwrap();
        assert_eq!(id, 7);
        assert_eq!(c.size(), (400, 300));
        let (fx, fy) = c.focal_lengths();
        let (cx, cy) = c.principal_point();
        for (got, want) in [(fx, 320.0), (fy, 324.0), (cx, 200.0), (cy, 148.0)] {
            assert!((got - want).abs() < 1e-9, "{got} vs {want}");
        }
        assert!(known[1].is_none() && known[2].is_some());
        // The unposed photo keeps its assigned camera; the two posed ones share the model's.
        let assigned: BTreeMap<CameraId, Camera> = [(
            1,
            Camera::from_colmap("SIMPLE_PINHOLE", 400, 300, &[480.0, 200.0, 150.0]).unwrap(),
        )]
        .into();
        let (cameras, ids) = use_known_cameras(&assigned, &[1, 1, 1], known);
        assert_eq!(ids, vec![1, 2, 1]);
        assert_eq!(cameras.len(), 2);
        assert!((cameras[&1].focal_lengths().0 - 320.0).abs() < 1e-9);
        assert!((cameras[&2].focal_lengths().0 - 480.0).abs() < 1e-9);
        // A cameras.json's optional intrinsics, of the original image.
        let id = "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]";
        let json = write(
            dir.path(),
            &format!(
                r#"{{"images": [{{"name": "a.jpg", "cam_from_world": {id}, "intrinsics": [1600, 1600, 1000, 750]}},
                {{"name": "b.jpg", "cam_from_world": {id}}}]}}"#
            ),
        );
        let known = KnownPosesFile::read(&json)
            .and_then(|f| f.cameras(&photos))
            .unwrap();
        let (_, c) = known[0].unwrap();
        assert!(
            (c.focal_lengths().0 - 320.0).abs() < 1e-9
                && (c.principal_point().1 - 150.0).abs() < 1e-9
        );
        assert!(known[1].is_none() && known[2].is_none());
        let json = write(
            dir.path(),
            &format!(
                r#"{{"images": [{{"name": "a.jpg", "cam_from_world": {id}, "intrinsics": [1600, 1600, 3000, 750]}}]}}"#
            ),
        );
        let e = KnownPosesFile::read(&json)
            .and_then(|f| f.cameras(&photos))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cameras.json") && e.contains("image a.jpg: intrinsics"),
            "{e}"
        );
    }

    #[test]
    fn a_model_camera_of_another_aspect_ratio_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let camera =
            Camera::from_colmap("PINHOLE", 1000, 1000, &[800.0, 800.0, 500.0, 500.0]).unwrap();
        sfm_core::io::colmap::write_text_model(&model_with(camera, &["a.jpg"]), dir.path())
            .unwrap();
        let photos = [PhotoSize {
            name: "a.jpg",
            original: (2000, 1500),
            working: (400, 300),
        }];
        let e = KnownPosesFile::read(dir.path())
            .and_then(|f| f.cameras(&photos))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cameras.txt")
                && e.contains("camera 7 is 1000x1000 but image a.jpg is 2000x1500"),
            "{e}"
        );
    }
}
