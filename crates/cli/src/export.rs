//! `sfm export`: a workspace's model for the tools users run next. At the photos' own resolution
//! (cameras and observations scaled from the working size to each photo's size after EXIF orientation, as
//! COLMAP reads the photos), as a COLMAP text or binary model; and with `--undistorted DIR`, COLMAP's
//! dense-workspace layout (`images/` undistorted to PINHOLE cameras, `sparse/`), which OpenMVS's
//! `InterfaceCOLMAP` and Gaussian-splatting trainers read, with nerfstudio's `transforms.json` beside it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix4, Point2};
use sfm_core::image::{load_image, oriented_dimensions, sample_bilinear};
use sfm_core::io::colmap::write_text_model;
use sfm_core::io::colmap_binary::write_binary_model;
use sfm_core::{Camera, ImageF32, Reconstruction};

use crate::error::{Error, Result};

/// `model` (at the working resolution) scaled to the photos in `photos_dir`: every camera to the size of
/// the photos of its views, their observations with it.
///
/// # Errors
/// [`Error::Input`] naming a photo that cannot be read, or a camera whose views' photos differ in size.
pub fn at_photo_resolution(model: &Reconstruction, photos_dir: &Path) -> Result<Reconstruction> {
    let mut size_of_camera: BTreeMap<u32, (u32, u32)> = BTreeMap::new();
    for view in model.views.values() {
        let path = photos_dir.join(&view.name);
        let size = oriented_dimensions(&path).map_err(|e| Error::Input {
            path: path.clone(),
            reason: format!("cannot read the photo's size ({e})"),
        })?;
        if let Some(&other) = size_of_camera.get(&view.camera_id) {
            if other != size {
                return Err(Error::Input {
                    path,
                    reason: format!(
                        "is {}x{}, other photos of camera {} are {}x{}",
                        size.0, size.1, view.camera_id, other.0, other.1
                    ),
                });
            }
        }
        size_of_camera.insert(view.camera_id, size);
    }
    let mut out = model.clone();
    for (id, camera) in &mut out.cameras {
        if let Some(&(w, h)) = size_of_camera.get(id) {
            *camera = camera.scaled_to(w, h);
        }
    }
    for view in out.views.values_mut() {
        let (Some(from), Some(to)) = (
            model.cameras.get(&view.camera_id),
            out.cameras.get(&view.camera_id),
        ) else {
            continue;
        };
        let ((w0, h0), (w1, h1)) = (from.size(), to.size());
        let (sx, sy) = (
            f64::from(w1) / f64::from(w0.max(1)),
            f64::from(h1) / f64::from(h0.max(1)),
        );
        for o in &mut view.observations {
            o.xy = Point2::new(o.xy.x * sx, o.xy.y * sy);
        }
    }
    // Each point's mean reprojection error, in the pixels of the photos that see it.
    let scale_of_camera: BTreeMap<u32, f64> = out
        .cameras
        .iter()
        .filter_map(|(id, c)| {
            let from = model.cameras.get(id)?;
            Some((*id, f64::from(c.size().0) / f64::from(from.size().0.max(1))))
        })
        .collect();
    for point in out.points.values_mut() {
        let scales: Vec<f64> = point
            .track
            .iter()
            .filter_map(|el| model.views.get(&el.view_id))
            .filter_map(|v| scale_of_camera.get(&v.camera_id).copied())
            .collect();
        if !scales.is_empty() {
            point.error_px *= scales.iter().sum::<f64>() / scales.len() as f64;
        }
    }
    Ok(out)
}

/// `model` with every camera replaced by its undistorted pinhole (the same focal lengths and principal
/// point, [`Camera::pinhole`]) and every observation undistorted.
pub fn undistorted_model(model: &Reconstruction) -> Reconstruction {
    let mut out = model.clone();
    for view in out.views.values_mut() {
        if let Some(camera) = model.cameras.get(&view.camera_id) {
            for o in &mut view.observations {
                o.xy = camera.undistort_pixel(o.xy);
            }
        }
    }
    for camera in out.cameras.values_mut() {
        *camera = Camera::Pinhole(camera.pinhole());
    }
    out
}

/// The photo at `path` (at `camera`'s size) resampled to `camera`'s undistorted pinhole.
fn undistort_photo(path: &Path, camera: &Camera) -> Result<image::RgbImage> {
    let photo = ImageF32::rgb_from_dynamic(&load_image(path)?);
    let pinhole = camera.pinhole();
    let (w, h) = (pinhole.width, pinhole.height);
    let mut out = image::RgbImage::new(w, h);
    for (x, y, px) in out.enumerate_pixels_mut() {
        let n = nalgebra::Vector2::new(
            (f64::from(x) + 0.5 - pinhole.cx) / pinhole.fx,
            (f64::from(y) + 0.5 - pinhole.cy) / pinhole.fy,
        );
        let src = camera.img_from_cam(n);
        for c in 0..3 {
            let v = sample_bilinear(
                &photo.data,
                (photo.width as usize, photo.height as usize),
                3,
                c,
                src.x,
                src.y,
            )
            .unwrap_or(0.0);
            px.0[c] = (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
        }
    }
    Ok(out)
}

/// Encodes `img` by `path`'s extension (JPEG at quality 95, else PNG) and writes it atomically.
fn save_image(img: &image::RgbImage, path: &Path) -> Result<()> {
    let jpeg = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("jpg") || e.eq_ignore_ascii_case("jpeg"));
    let mut bytes = Vec::new();
    let encoded = if jpeg {
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 95).encode_image(img)
    } else {
        img.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
    };
    encoded.map_err(|e| Error::Output {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    Ok(sfm_core::io::write_atomic(path, &bytes)?)
}

/// nerfstudio's `transforms.json` for the undistorted images of `model` (PINHOLE cameras): per frame its
/// camera and camera-to-world matrix in nerfstudio's convention (OpenGL axes, world axes reordered as its
/// `colmap2nerf` does, recorded in `applied_transform`).
pub fn nerfstudio_transforms(model: &Reconstruction) -> serde_json::Value {
    let frames: Vec<serde_json::Value> = model
        .registered_views()
        .filter_map(|(_, view, cam_from_world)| {
            let c = model.cameras.get(&view.camera_id)?.pinhole();
            let mut c2w: Matrix4<f64> = cam_from_world.inverse().to_matrix4();
            // OpenCV camera axes (x right, y down, z forward) to OpenGL's (y up, z back).
            for r in 0..3 {
                c2w[(r, 1)] = -c2w[(r, 1)];
                c2w[(r, 2)] = -c2w[(r, 2)];
            }
            let c2w = applied_transform() * c2w;
            let rows: Vec<Vec<f64>> = (0..4)
                .map(|r| (0..4).map(|k| c2w[(r, k)]).collect())
                .collect();
            Some(serde_json::json!({
                "file_path": format!("images/{}", view.name),
                "fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy,
                "w": c.width, "h": c.height,
                "transform_matrix": rows,
            }))
        })
        .collect();
    let t = applied_transform();
    let applied: Vec<Vec<f64>> = (0..3)
        .map(|r| (0..4).map(|k| t[(r, k)]).collect())
        .collect();
    serde_json::json!({
        "camera_model": "OPENCV",
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "applied_transform": applied,
        "frames": frames,
    })
}

/// nerfstudio's `colmap2nerf` world transform: x and y swapped, z negated.
fn applied_transform() -> Matrix4<f64> {
    Matrix4::new(
        0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
    )
}

/// Writes `model` (at the photos' resolution) to `dir` as COLMAP text, or binary with `binary`.
///
/// # Errors
/// I/O errors naming the file.
pub fn write_model(model: &Reconstruction, dir: &Path, binary: bool) -> Result<()> {
    if binary {
        write_binary_model(model, dir)?;
    } else {
        write_text_model(model, dir)?;
    }
    Ok(())
}

/// COLMAP's dense workspace in `dir`: `images/NAME` (each registered photo undistorted to its camera's
/// pinhole, same name and format), `sparse/` (the undistorted model: PINHOLE cameras, undistorted
/// observations; text, or binary with `binary`) and nerfstudio's `transforms.json`. `model` is at the
/// photos' resolution ([`at_photo_resolution`]). Returns the number of images written.
///
/// # Errors
/// [`Error::Input`] for a photo that cannot be read; I/O errors naming the file written.
pub fn write_undistorted(
    model: &Reconstruction,
    photos_dir: &Path,
    dir: &Path,
    binary: bool,
) -> Result<usize> {
    let images = dir.join("images");
    std::fs::create_dir_all(&images).map_err(|e| Error::Output {
        path: images.clone(),
        reason: e.to_string(),
    })?;
    let mut written = 0;
    for (_, view, _) in model.registered_views() {
        let Some(camera) = model.cameras.get(&view.camera_id) else {
            continue;
        };
        let src: PathBuf = photos_dir.join(&view.name);
        let img = undistort_photo(&src, camera).map_err(|e| Error::Input {
            path: src.clone(),
            reason: e.to_string(),
        })?;
        let out = images.join(&view.name);
        if let Some(parent) = out.parent() {
            std::fs::create_dir_all(parent).map_err(|e| Error::Output {
                path: parent.to_path_buf(),
                reason: e.to_string(),
            })?;
        }
        save_image(&img, &out)?;
        written += 1;
    }
    let undistorted = undistorted_model(model);
    write_model(&undistorted, &dir.join("sparse"), binary)?;
    let json = serde_json::to_vec_pretty(&nerfstudio_transforms(&undistorted)).map_err(|e| {
        Error::Output {
            path: dir.join("transforms.json"),
            reason: e.to_string(),
        }
    })?;
    sfm_core::io::write_atomic(&dir.join("transforms.json"), &json)?;
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};
    use sfm_core::{Observation, Rigid3, View};

    #[test]
    fn undistorting_a_model_keeps_its_projections_and_the_transforms_put_cameras_where_they_are() {
        let camera = Camera::from_colmap(
            "OPENCV",
            640,
            480,
            &[500.0, 505.0, 321.0, 239.0, -0.2, 0.05, 0.001, -0.002],
        )
        .unwrap();
        let pose = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
            Vector3::new(0.5, -0.25, 2.0),
        );
        let point = Vector3::new(0.3, 0.2, 1.0);
        let xy = camera
            .project(&pose.transform_vector_point(&point))
            .unwrap();
        let mut model = Reconstruction::default();
        model.cameras.insert(1, camera);
        model.views.insert(
            1,
            View {
                name: "a.jpg".into(),
                camera_id: 1,
                cam_from_world: Some(pose),
                observations: vec![Observation { xy, point_id: None }],
            },
        );
        let u = undistorted_model(&model);
        let pinhole = u.cameras[&1];
        assert_eq!(pinhole.model_name(), "PINHOLE");
        let want = pinhole
            .project(&pose.transform_vector_point(&point))
            .unwrap();
        assert!((u.views[&1].observations[0].xy - want).norm() < 1e-6);
        // transforms.json: the camera centre, in nerfstudio's world (x, y swapped, z negated).
        let t = nerfstudio_transforms(&u);
        let m = &t["frames"][0]["transform_matrix"];
        let centre = pose.inverse().translation;
        let got = [
            m[0][3].as_f64().unwrap(),
            m[1][3].as_f64().unwrap(),
            m[2][3].as_f64().unwrap(),
        ];
        assert!((got[0] - centre.y).abs() < 1e-12 && (got[1] - centre.x).abs() < 1e-12);
        assert!((got[2] + centre.z).abs() < 1e-12);
        // Its third column is minus the viewing direction (OpenGL cameras look along -z).
        let forward = pose.inverse().rotate_vector(&Vector3::z());
        assert!((m[0][2].as_f64().unwrap() + forward.y).abs() < 1e-12);
    }
}
