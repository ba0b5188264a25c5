//! COLMAP's binary model as COLMAP 4.2 writes it (`src/colmap/scene/reconstruction_io_binary.cc`):
//! `cameras.bin`, `images.bin`, `points3D.bin`, and the trivial `rigs.bin` / `frames.bin` of a
//! reconstruction whose every camera is its own rig (one rig per camera, `rig_id = camera_id`; one frame
//! per registered image, `frame_id = image_id`). Little-endian throughout. Only registered views are
//! written, as COLMAP does; on reading, `rigs.bin` and `frames.bin` are not needed (each image's pose is
//! in `images.bin`).
//!
//! The reader never trusts a count: a header that claims more records than the rest of the file can hold
//! is an error naming the file, not an allocation.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Point2, Quaternion, Vector3};

use crate::camera::{Camera, COLMAP_MODELS};
use crate::error::{Error, Result};
use crate::reconstruction::{Observation, Point3D, Reconstruction, TrackElement, View};
use crate::rigid3::Rigid3;

/// COLMAP's `kInvalidPoint3DId` (an observation without a 3D point).
const INVALID_POINT3D_ID: u64 = u64::MAX;
/// COLMAP's `SensorType::CAMERA`.
const SENSOR_CAMERA: i32 = 0;

/// Writes the five files of COLMAP 4.2's binary model into `dir` (created if missing), each atomically.
///
/// # Errors
/// [`Error::Io`] naming the file that could not be written; [`Error::Invalid`] for a camera model COLMAP
/// has no id for.
pub fn write_binary_model(r: &Reconstruction, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    super::write_atomic(&dir.join("cameras.bin"), &cameras_bytes(r)?)?;
    super::write_atomic(&dir.join("images.bin"), &images_bytes(r))?;
    super::write_atomic(&dir.join("points3D.bin"), &points_bytes(r))?;
    super::write_atomic(&dir.join("rigs.bin"), &rigs_bytes(r))?;
    super::write_atomic(&dir.join("frames.bin"), &frames_bytes(r))
}

fn put_u32(b: &mut Vec<u8>, v: u32) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_i32(b: &mut Vec<u8>, v: i32) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_u64(b: &mut Vec<u8>, v: u64) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_f64(b: &mut Vec<u8>, v: f64) {
    b.extend_from_slice(&v.to_le_bytes());
}
fn put_pose(b: &mut Vec<u8>, pose: &Rigid3) {
    let q = pose.rotation.quaternion();
    for v in [q.w, q.i, q.j, q.k] {
        put_f64(b, v);
    }
    for v in pose.translation.iter() {
        put_f64(b, *v);
    }
}

fn cameras_bytes(r: &Reconstruction) -> Result<Vec<u8>> {
    let mut b = Vec::new();
    put_u64(&mut b, r.cameras.len() as u64);
    for (&id, cam) in &r.cameras {
        let model = cam.colmap_model_id();
        if model < 0 {
            return Err(Error::invalid("camera model", cam.model_name()));
        }
        let (w, h) = cam.size();
        put_u32(&mut b, id);
        put_i32(&mut b, model);
        put_u64(&mut b, u64::from(w));
        put_u64(&mut b, u64::from(h));
        for p in cam.params() {
            put_f64(&mut b, p);
        }
    }
    Ok(b)
}

fn images_bytes(r: &Reconstruction) -> Vec<u8> {
    let registered: Vec<_> = r.registered_views().collect();
    let mut b = Vec::new();
    put_u64(&mut b, registered.len() as u64);
    for (id, view, pose) in registered {
        put_u32(&mut b, id);
        put_pose(&mut b, &pose);
        put_u32(&mut b, view.camera_id);
        b.extend_from_slice(view.name.as_bytes());
        b.push(0);
        put_u64(&mut b, view.observations.len() as u64);
        for o in &view.observations {
            put_f64(&mut b, o.xy.x);
            put_f64(&mut b, o.xy.y);
            put_u64(&mut b, o.point_id.unwrap_or(INVALID_POINT3D_ID));
        }
    }
    b
}

fn points_bytes(r: &Reconstruction) -> Vec<u8> {
    let mut b = Vec::new();
    put_u64(&mut b, r.points.len() as u64);
    for (&id, p) in &r.points {
        put_u64(&mut b, id);
        for v in p.position.iter() {
            put_f64(&mut b, *v);
        }
        b.extend_from_slice(&p.color);
        put_f64(&mut b, p.error_px);
        put_u64(&mut b, p.track.len() as u64);
        for el in &p.track {
            put_u32(&mut b, el.view_id);
            put_u32(&mut b, el.observation_idx);
        }
    }
    b
}

/// The cameras that registered views use, each its own one-sensor rig.
fn rig_cameras(r: &Reconstruction) -> Vec<u32> {
    let mut ids: Vec<u32> = r.registered_views().map(|(_, v, _)| v.camera_id).collect();
    ids.sort_unstable();
    ids.dedup();
    ids
}

fn rigs_bytes(r: &Reconstruction) -> Vec<u8> {
    let cameras = rig_cameras(r);
    let mut b = Vec::new();
    put_u64(&mut b, cameras.len() as u64);
    for id in cameras {
        put_u32(&mut b, id); // rig_id
        put_u32(&mut b, 1); // sensors
        put_i32(&mut b, SENSOR_CAMERA); // the reference sensor
        put_u32(&mut b, id);
    }
    b
}

fn frames_bytes(r: &Reconstruction) -> Vec<u8> {
    let registered: Vec<_> = r.registered_views().collect();
    let mut b = Vec::new();
    put_u64(&mut b, registered.len() as u64);
    for (id, view, pose) in registered {
        put_u32(&mut b, id); // frame_id
        put_u32(&mut b, view.camera_id); // rig_id
        put_pose(&mut b, &pose); // rig_from_world = cam_from_world for a one-camera rig
        put_u32(&mut b, 1); // data ids
        put_i32(&mut b, SENSOR_CAMERA);
        put_u32(&mut b, view.camera_id);
        put_u64(&mut b, u64::from(id));
    }
    b
}

/// A bounds-checked little-endian reader over one file's bytes; every error names the file and offset.
struct Reader<'a> {
    path: &'a Path,
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn bad(&self, why: impl std::fmt::Display) -> Error {
        Error::format(self.path, format!("byte {}: {why}", self.at))
    }

    fn take<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        let Some(chunk) = self.bytes.get(self.at..self.at + N) else {
            return Err(self.bad(format!("file ends inside {what}")));
        };
        self.at += N;
        let mut out = [0u8; N];
        out.copy_from_slice(chunk);
        Ok(out)
    }
    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take::<1>(what)?[0])
    }
    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(what)?))
    }
    fn i32(&mut self, what: &str) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take(what)?))
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(what)?))
    }
    fn f64(&mut self, what: &str) -> Result<f64> {
        let v = f64::from_le_bytes(self.take(what)?);
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.bad(format!("non-finite {what}")))
        }
    }

    /// A record count, checked against the bytes left: each record takes at least `min_bytes`.
    fn count(&mut self, what: &str, min_bytes: usize) -> Result<usize> {
        let n = self.u64(what)?;
        let left = (self.bytes.len() - self.at) as u64;
        if n.saturating_mul(min_bytes as u64) > left {
            return Err(self.bad(format!("claims {n} {what}, but only {left} bytes follow")));
        }
        usize::try_from(n).map_err(|_| self.bad(format!("{n} {what}")))
    }

    fn name(&mut self) -> Result<String> {
        let rest = &self.bytes[self.at..];
        let Some(end) = rest.iter().position(|&c| c == 0) else {
            return Err(self.bad("image name without its terminating NUL"));
        };
        let name = std::str::from_utf8(&rest[..end])
            .map_err(|_| self.bad("image name is not UTF-8"))?
            .to_string();
        if name.is_empty() {
            return Err(self.bad("empty image name"));
        }
        self.at += end + 1;
        Ok(name)
    }

    fn pose(&mut self) -> Result<Rigid3> {
        let mut v = [0.0; 7];
        for x in &mut v {
            *x = self.f64("pose")?;
        }
        let q = Quaternion::new(v[0], v[1], v[2], v[3]);
        if q.norm() < 1e-12 {
            return Err(self.bad("zero quaternion"));
        }
        Ok(Rigid3::new(
            super::colmap::unit_quaternion_from_file(q),
            Vector3::new(v[4], v[5], v[6]),
        ))
    }

    fn finish(&self) -> Result<()> {
        if self.at == self.bytes.len() {
            Ok(())
        } else {
            Err(self.bad(format!(
                "{} bytes after the last record",
                self.bytes.len() - self.at
            )))
        }
    }
}

/// Reads a COLMAP binary model (`cameras.bin`, `images.bin`, `points3D.bin`) from `dir`.
///
/// # Errors
/// [`Error::Io`] for a missing file; [`Error::Format`] naming the file and byte offset for truncated or
/// malformed content, a count larger than the file can hold, a camera model sfm does not support, or a
/// reference to a camera, image or observation that does not exist.
pub fn read_binary_model(dir: &Path) -> Result<Reconstruction> {
    type ReadFile = fn(&mut Reader, &mut Reconstruction) -> Result<()>;
    let mut r = Reconstruction::default();
    let files: [(&str, ReadFile); 3] = [
        ("cameras.bin", read_cameras),
        ("images.bin", read_images),
        ("points3D.bin", read_points),
    ];
    for (name, read) in files {
        let path = dir.join(name);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        read(
            &mut Reader {
                path: &path,
                bytes: &bytes,
                at: 0,
            },
            &mut r,
        )?;
    }
    Ok(r)
}

fn read_cameras(rd: &mut Reader, r: &mut Reconstruction) -> Result<()> {
    let n = rd.count("cameras", 24)?;
    for _ in 0..n {
        let id = rd.u32("CAMERA_ID")?;
        let model_id = rd.i32("MODEL_ID")?;
        let Some(&(_, name, num_params)) = COLMAP_MODELS.iter().find(|(m, _, _)| *m == model_id)
        else {
            return Err(rd.bad(format!("unknown camera model id {model_id}")));
        };
        let width = rd.u64("WIDTH")?;
        let height = rd.u64("HEIGHT")?;
        let (Ok(w), Ok(h)) = (u32::try_from(width), u32::try_from(height)) else {
            return Err(rd.bad(format!("image size {width}x{height}")));
        };
        let params = (0..num_params)
            .map(|_| rd.f64("PARAMS"))
            .collect::<Result<Vec<_>>>()?;
        let cam = Camera::from_colmap(name, w, h, &params)
            .map_err(|e| rd.bad(format!("camera {id}: {e}")))?;
        if r.cameras.insert(id, cam).is_some() {
            return Err(rd.bad(format!("camera {id} twice")));
        }
    }
    rd.finish()
}

fn read_images(rd: &mut Reader, r: &mut Reconstruction) -> Result<()> {
    let n = rd.count("images", 4 + 56 + 4 + 2 + 8)?;
    for _ in 0..n {
        let id = rd.u32("IMAGE_ID")?;
        let pose = rd.pose()?;
        let camera_id = rd.u32("CAMERA_ID")?;
        if !r.cameras.contains_key(&camera_id) {
            return Err(rd.bad(format!(
                "image {id}: camera {camera_id} is not in cameras.bin"
            )));
        }
        let name = rd.name()?;
        let num = rd.count("observations", 24)?;
        let mut observations = Vec::with_capacity(num);
        for _ in 0..num {
            let x = rd.f64("X")?;
            let y = rd.f64("Y")?;
            let pid = rd.u64("POINT3D_ID")?;
            observations.push(Observation {
                xy: Point2::new(x, y),
                point_id: (pid != INVALID_POINT3D_ID).then_some(pid),
            });
        }
        let view = View {
            name,
            camera_id,
            cam_from_world: Some(pose),
            observations,
        };
        if r.views.insert(id, view).is_some() {
            return Err(rd.bad(format!("image {id} twice")));
        }
    }
    rd.finish()
}

fn read_points(rd: &mut Reader, r: &mut Reconstruction) -> Result<()> {
    let n = rd.count("points", 8 + 24 + 3 + 8 + 8)?;
    let mut points = BTreeMap::new();
    for _ in 0..n {
        let id = rd.u64("POINT3D_ID")?;
        let mut xyz = [0.0; 3];
        for v in &mut xyz {
            *v = rd.f64("XYZ")?;
        }
        let color = [rd.u8("RGB")?, rd.u8("RGB")?, rd.u8("RGB")?];
        let error_px = rd.f64("ERROR")?;
        let len = rd.count("track elements", 8)?;
        let mut track = Vec::with_capacity(len);
        for _ in 0..len {
            let view_id = rd.u32("IMAGE_ID")?;
            let observation_idx = rd.u32("POINT2D_IDX")?;
            let exists = r
                .views
                .get(&view_id)
                .is_some_and(|v| (observation_idx as usize) < v.observations.len());
            if !exists {
                return Err(rd.bad(format!(
                    "point {id}: track refers to image {view_id} observation {observation_idx}, which does not exist"
                )));
            }
            track.push(TrackElement {
                view_id,
                observation_idx,
            });
        }
        let point = Point3D {
            position: Vector3::new(xyz[0], xyz[1], xyz[2]),
            color,
            error_px,
            track,
        };
        if points.insert(id, point).is_some() {
            return Err(rd.bad(format!("point {id} twice")));
        }
    }
    rd.finish()?;
    r.points = points;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{PinholeCamera, SimpleRadialCamera};
    use nalgebra::UnitQuaternion;

    fn model() -> Reconstruction {
        let mut r = Reconstruction::default();
        r.cameras.insert(
            1,
            Camera::SimpleRadial(SimpleRadialCamera {
                width: 640,
                height: 480,
                f: 512.25,
                cx: 320.0,
                cy: 240.5,
                k1: -0.0125,
            }),
        );
        r.cameras
            .insert(3, Camera::Pinhole(PinholeCamera::centered(320, 240, 300.0)));
        let pose = |a: f64, x: f64| {
            Rigid3::new(
                UnitQuaternion::from_euler_angles(a, 0.5 * a, -a),
                Vector3::new(x, 0.25, -1.5),
            )
        };
        let obs = |n: usize| {
            (0..n)
                .map(|i| Observation {
                    xy: Point2::new(10.5 + i as f64, 20.25),
                    point_id: (i % 2 == 0).then_some(i as u64 / 2 + 7),
                })
                .collect()
        };
        for (id, cam, name, posed) in [
            (1, 1, "a.jpg", true),
            (2, 3, "b c.png", true),
            (5, 1, "d.jpg", false),
        ] {
            r.views.insert(
                id,
                View {
                    name: name.into(),
                    camera_id: cam,
                    cam_from_world: posed.then(|| pose(0.1 * f64::from(id), f64::from(id))),
                    observations: if posed { obs(4) } else { Vec::new() },
                },
            );
        }
        for (pid, idx) in [(7u64, 0u32), (8, 2)] {
            r.points.insert(
                pid,
                Point3D {
                    position: Vector3::new(0.5, -1.25, 4.0 + pid as f64),
                    color: [10, 200, 33],
                    error_px: 0.75,
                    track: vec![
                        TrackElement {
                            view_id: 1,
                            observation_idx: idx,
                        },
                        TrackElement {
                            view_id: 2,
                            observation_idx: idx,
                        },
                    ],
                },
            );
        }
        r
    }

    #[test]
    fn a_model_round_trips_exactly_without_its_unregistered_views() {
        let dir = tempfile::tempdir().unwrap();
        let r = model();
        write_binary_model(&r, dir.path()).unwrap();
        let back = read_binary_model(dir.path()).unwrap();
        let mut want = r.clone();
        want.views.remove(&5);
        assert_eq!(back, want);
        for f in ["rigs.bin", "frames.bin"] {
            assert!(dir.path().join(f).is_file(), "{f}");
        }
        // Two rigs of one camera each (24 + 16 bytes), two frames of 84 bytes.
        assert_eq!(
            std::fs::read(dir.path().join("rigs.bin")).unwrap().len(),
            8 + 2 * 16
        );
        assert_eq!(
            std::fs::read(dir.path().join("frames.bin")).unwrap().len(),
            8 + 2 * 84
        );
    }

    #[test]
    fn every_supported_camera_model_round_trips_through_both_formats() {
        let mut r = model();
        let models: [(&str, &[f64]); 4] = [
            ("SIMPLE_PINHOLE", &[500.0, 320.0, 240.0]),
            ("RADIAL", &[500.0, 320.0, 240.0, -0.1, 0.01]),
            (
                "OPENCV",
                &[500.0, 501.0, 320.0, 240.0, -0.1, 0.01, 0.001, -0.002],
            ),
            (
                "OPENCV_FISHEYE",
                &[300.0, 301.0, 320.0, 240.0, 0.1, -0.01, 0.001, 0.0],
            ),
        ];
        for (k, (name, params)) in models.iter().enumerate() {
            r.cameras.insert(
                10 + k as u32,
                Camera::from_colmap(name, 640, 480, params).unwrap(),
            );
        }
        let dir = tempfile::tempdir().unwrap();
        write_binary_model(&r, &dir.path().join("bin")).unwrap();
        crate::io::colmap::write_text_model(&r, &dir.path().join("txt")).unwrap();
        for sub in ["bin", "txt"] {
            let back = crate::io::colmap::read_model(&dir.path().join(sub)).unwrap();
            assert_eq!(back.cameras, r.cameras, "{sub}");
        }
    }

    #[test]
    fn truncated_padded_and_overclaiming_files_are_errors_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        write_binary_model(&model(), dir.path()).unwrap();
        let images = dir.path().join("images.bin");
        let good = std::fs::read(&images).unwrap();
        for (bytes, want) in [
            (
                good[..good.len() - 3].to_vec(),
                "claims 4 observations, but only 93 bytes follow",
            ),
            ([good.as_slice(), &[0]].concat(), "after the last record"),
            (
                [&10u64.pow(12).to_le_bytes()[..], &good[8..]].concat(),
                "claims 1000000000000 images",
            ),
        ] {
            std::fs::write(&images, &bytes).unwrap();
            let e = read_binary_model(dir.path()).unwrap_err().to_string();
            assert!(e.contains("images.bin") && e.contains(want), "{e}");
        }
        std::fs::write(&images, &good).unwrap();
        let cameras = dir.path().join("cameras.bin");
        let mut bad = std::fs::read(&cameras).unwrap();
        bad[12..16].copy_from_slice(&42i32.to_le_bytes()); // the first camera's model id
        std::fs::write(&cameras, &bad).unwrap();
        let e = read_binary_model(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("cameras.bin") && e.contains("unknown camera model id 42"),
            "{e}"
        );
    }
}
