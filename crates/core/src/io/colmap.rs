//! COLMAP's text model: `cameras.txt`, `images.txt`, `points3D.txt` (format of COLMAP 3.x,
//! `src/colmap/scene/reconstruction_io.cc`). Only registered views are written, as COLMAP does.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Write;
use std::path::Path;

use nalgebra::{Point2, Quaternion, UnitQuaternion, Vector3};

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::reconstruction::{Observation, Point3D, Reconstruction, TrackElement, View};
use crate::rigid3::Rigid3;

/// Writes `cameras.txt`, `images.txt` and `points3D.txt` into `dir` (created if missing), each atomically.
///
/// # Errors
/// [`Error::Io`] naming the file that could not be written.
pub fn write_text_model(reconstruction: &Reconstruction, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    super::write_atomic(
        &dir.join("cameras.txt"),
        cameras_text(reconstruction).as_bytes(),
    )?;
    super::write_atomic(
        &dir.join("images.txt"),
        images_text(reconstruction).as_bytes(),
    )?;
    let path = dir.join("points3D.txt");
    super::write_atomic_with(&path, |w| write_points(reconstruction, w))
}

fn cameras_text(r: &Reconstruction) -> String {
    let mut s = String::from(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n",
    );
    let _ = writeln!(s, "# Number of cameras: {}", r.cameras.len());
    for (id, cam) in &r.cameras {
        let (w, h) = cam.size();
        let _ = write!(s, "{id} {} {w} {h}", cam.model_name());
        for p in cam.params() {
            let _ = write!(s, " {}", fmt_f64(p));
        }
        s.push('\n');
    }
    s
}

fn images_text(r: &Reconstruction) -> String {
    let registered: Vec<_> = r.registered_views().collect();
    let obs: usize = registered
        .iter()
        .map(|(_, v, _)| v.observations.len())
        .sum();
    let mean = if registered.is_empty() {
        0.0
    } else {
        obs as f64 / registered.len() as f64
    };
    let mut s = String::from(
        "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    let _ = writeln!(
        s,
        "# Number of images: {}, mean observations per image: {mean}",
        registered.len()
    );
    for (id, view, pose) in registered {
        let q = pose.rotation.quaternion();
        let t = pose.translation;
        let _ = writeln!(
            s,
            "{id} {} {} {} {} {} {} {} {} {}",
            fmt_f64(q.w),
            fmt_f64(q.i),
            fmt_f64(q.j),
            fmt_f64(q.k),
            fmt_f64(t.x),
            fmt_f64(t.y),
            fmt_f64(t.z),
            view.camera_id,
            view.name
        );
        let mut first = true;
        for o in &view.observations {
            if !first {
                s.push(' ');
            }
            first = false;
            let pid = o.point_id.map_or(-1i64, |p| p as i64);
            let _ = write!(s, "{} {} {pid}", fmt_f64(o.xy.x), fmt_f64(o.xy.y));
        }
        s.push('\n');
    }
    s
}

fn write_points(r: &Reconstruction, w: &mut impl Write) -> std::io::Result<()> {
    let track_sum: usize = r.points.values().map(|p| p.track.len()).sum();
    let mean = if r.points.is_empty() {
        0.0
    } else {
        track_sum as f64 / r.points.len() as f64
    };
    writeln!(w, "# 3D point list with one line of data per point:")?;
    writeln!(
        w,
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"
    )?;
    writeln!(
        w,
        "# Number of points: {}, mean track length: {mean}",
        r.points.len()
    )?;
    for (id, p) in &r.points {
        write!(
            w,
            "{id} {} {} {} {} {} {} {}",
            fmt_f64(p.position.x),
            fmt_f64(p.position.y),
            fmt_f64(p.position.z),
            p.color[0],
            p.color[1],
            p.color[2],
            fmt_f64(p.error_px)
        )?;
        for el in &p.track {
            write!(w, " {} {}", el.view_id, el.observation_idx)?;
        }
        writeln!(w)?;
    }
    Ok(())
}

/// Shortest representation that reads back to the same f64.
fn fmt_f64(v: f64) -> String {
    format!("{v:?}")
}

/// Reads the COLMAP model in `dir` as COLMAP does: the binary files when `cameras.bin`, `images.bin` and
/// `points3D.bin` are all there, else the text files.
///
/// # Errors
/// As [`read_text_model`] or [`super::colmap_binary::read_binary_model`].
pub fn read_model(dir: &Path) -> Result<Reconstruction> {
    let binary = ["cameras.bin", "images.bin", "points3D.bin"]
        .iter()
        .all(|f| dir.join(f).is_file());
    if binary {
        super::colmap_binary::read_binary_model(dir)
    } else {
        read_text_model(dir)
    }
}

/// Reads a COLMAP text model from `dir`.
///
/// # Errors
/// [`Error::Io`] for a missing file, [`Error::Format`] naming the file and line for malformed content or
/// references to cameras, images or points that do not exist.
pub fn read_text_model(dir: &Path) -> Result<Reconstruction> {
    let mut r = Reconstruction::default();
    let cameras_path = dir.join("cameras.txt");
    for (line_no, line) in data_lines(&cameras_path)? {
        let bad = |why: &str| Error::format(&cameras_path, format!("line {line_no}: {why}"));
        let tok: Vec<&str> = line.split_whitespace().collect();
        if tok.len() < 4 {
            return Err(bad("expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..."));
        }
        let id: u32 = tok[0].parse().map_err(|_| bad("bad CAMERA_ID"))?;
        let w: u32 = tok[2].parse().map_err(|_| bad("bad WIDTH"))?;
        let h: u32 = tok[3].parse().map_err(|_| bad("bad HEIGHT"))?;
        let params = tok[4..]
            .iter()
            .map(|t| t.parse::<f64>())
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|_| bad("bad parameter"))?;
        let cam = Camera::from_colmap(tok[1], w, h, &params).map_err(|e| bad(&e.to_string()))?;
        r.cameras.insert(id, cam);
    }

    let images_path = dir.join("images.txt");
    let lines = data_lines_keep_empty(&images_path)?;
    let mut it = lines.into_iter();
    while let Some((line_no, line)) = it.next() {
        if line.trim().is_empty() {
            continue;
        }
        let bad = |why: &str| Error::format(&images_path, format!("line {line_no}: {why}"));
        let tok: Vec<&str> = line.split_whitespace().collect();
        if tok.len() < 10 {
            return Err(bad("expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"));
        }
        let id: u32 = tok[0].parse().map_err(|_| bad("bad IMAGE_ID"))?;
        let nums = tok[1..8]
            .iter()
            .map(|t| t.parse::<f64>())
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|_| bad("bad pose number"))?;
        if nums.iter().any(|v| !v.is_finite()) {
            return Err(bad("non-finite pose"));
        }
        let q = Quaternion::new(nums[0], nums[1], nums[2], nums[3]);
        if q.norm() < 1e-12 {
            return Err(bad("zero quaternion"));
        }
        let camera_id: u32 = tok[8].parse().map_err(|_| bad("bad CAMERA_ID"))?;
        if !r.cameras.contains_key(&camera_id) {
            return Err(bad(&format!("camera {camera_id} is not in cameras.txt")));
        }
        let name = tok[9..].join(" ");
        let pose = Rigid3::new(
            unit_quaternion_from_file(q),
            Vector3::new(nums[4], nums[5], nums[6]),
        );
        let (points_line_no, points_line) = it.next().unwrap_or((line_no + 1, String::new()));
        let pbad = |why: &str| Error::format(&images_path, format!("line {points_line_no}: {why}"));
        let ptok: Vec<&str> = points_line.split_whitespace().collect();
        if ptok.len() % 3 != 0 {
            return Err(pbad("POINTS2D must be triples X Y POINT3D_ID"));
        }
        let mut observations = Vec::with_capacity(ptok.len() / 3);
        for t in ptok.chunks_exact(3) {
            let x: f64 = t[0].parse().map_err(|_| pbad("bad X"))?;
            let y: f64 = t[1].parse().map_err(|_| pbad("bad Y"))?;
            let pid: i64 = t[2].parse().map_err(|_| pbad("bad POINT3D_ID"))?;
            observations.push(Observation {
                xy: Point2::new(x, y),
                point_id: u64::try_from(pid).ok(),
            });
        }
        r.views.insert(
            id,
            View {
                name,
                camera_id,
                cam_from_world: Some(pose),
                observations,
            },
        );
    }

    let points_path = dir.join("points3D.txt");
    for (line_no, line) in data_lines(&points_path)? {
        let bad = |why: &str| Error::format(&points_path, format!("line {line_no}: {why}"));
        let tok: Vec<&str> = line.split_whitespace().collect();
        if tok.len() < 8 || (tok.len() - 8) % 2 != 0 {
            return Err(bad(
                "expected POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)...",
            ));
        }
        let id: u64 = tok[0].parse().map_err(|_| bad("bad POINT3D_ID"))?;
        let xyz = tok[1..4]
            .iter()
            .map(|t| t.parse::<f64>())
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|_| bad("bad coordinate"))?;
        let mut color = [0u8; 3];
        for (c, t) in color.iter_mut().zip(&tok[4..7]) {
            *c = t.parse().map_err(|_| bad("bad colour (0-255)"))?;
        }
        let error_px: f64 = tok[7].parse().map_err(|_| bad("bad ERROR"))?;
        let mut track = Vec::with_capacity((tok.len() - 8) / 2);
        for t in tok[8..].chunks_exact(2) {
            let view_id: u32 = t[0].parse().map_err(|_| bad("bad IMAGE_ID in track"))?;
            let observation_idx: u32 = t[1].parse().map_err(|_| bad("bad POINT2D_IDX in track"))?;
            let ok = r
                .views
                .get(&view_id)
                .is_some_and(|v| (observation_idx as usize) < v.observations.len());
            if !ok {
                return Err(bad(&format!(
                    "track refers to image {view_id} observation {observation_idx}, which does not exist"
                )));
            }
            track.push(TrackElement {
                view_id,
                observation_idx,
            });
        }
        r.points.insert(
            id,
            Point3D {
                position: Vector3::new(xyz[0], xyz[1], xyz[2]),
                color,
                error_px,
                track,
            },
        );
    }
    Ok(r)
}

fn read_text(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    String::from_utf8(bytes).map_err(|_| Error::format(path, "not UTF-8 text"))
}

/// Non-comment, non-empty lines with their 1-based numbers.
fn data_lines(path: &Path) -> Result<Vec<(usize, String)>> {
    Ok(data_lines_keep_empty(path)?
        .into_iter()
        .filter(|(_, l)| !l.trim().is_empty())
        .collect())
}

/// Non-comment lines with their 1-based numbers; empty lines are kept (an image without observations has
/// an empty POINTS2D line).
fn data_lines_keep_empty(path: &Path) -> Result<Vec<(usize, String)>> {
    let text = read_text(path)?;
    Ok(text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.starts_with('#'))
        .map(|(i, l)| (i + 1, l.to_string()))
        .collect())
}

/// The rotation of a quaternion read from a model file: kept bit for bit when it is already unit to
/// rounding (so that reading and writing a model is the identity; renormalising is not idempotent in
/// floating point), normalised otherwise. The caller has rejected a zero quaternion.
pub(crate) fn unit_quaternion_from_file(q: Quaternion<f64>) -> UnitQuaternion<f64> {
    if (q.norm_squared() - 1.0).abs() < 1e-14 {
        UnitQuaternion::new_unchecked(q)
    } else {
        UnitQuaternion::from_quaternion(q)
    }
}

/// Views of `r` keyed by image name (the join key between models).
pub fn views_by_name(r: &Reconstruction) -> BTreeMap<&str, &View> {
    r.views.values().map(|v| (v.name.as_str(), v)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{PinholeCamera, SimpleRadialCamera};

    fn sample() -> Reconstruction {
        let mut r = Reconstruction::default();
        r.cameras
            .insert(1, Camera::Pinhole(PinholeCamera::centered(640, 480, 525.0)));
        r.cameras.insert(
            2,
            Camera::SimpleRadial(SimpleRadialCamera {
                width: 320,
                height: 240,
                f: 300.1234567,
                cx: 160.5,
                cy: 119.25,
                k1: -0.0123,
            }),
        );
        for (id, cam) in [(1u32, 1u32), (2, 2), (3, 1)] {
            r.views.insert(
                id,
                View {
                    name: format!("img_{id}.png"),
                    camera_id: cam,
                    cam_from_world: Some(Rigid3::new(
                        UnitQuaternion::from_euler_angles(0.1 * f64::from(id), -0.2, 0.3),
                        Vector3::new(f64::from(id), 0.5, -1.0 / 3.0),
                    )),
                    observations: if id == 3 {
                        vec![]
                    } else {
                        vec![
                            Observation {
                                xy: Point2::new(10.25, 20.5),
                                point_id: Some(5),
                            },
                            Observation {
                                xy: Point2::new(1.0, 2.0),
                                point_id: None,
                            },
                        ]
                    },
                },
            );
        }
        r.views.insert(
            4,
            View {
                name: "unregistered.png".into(),
                camera_id: 1,
                cam_from_world: None,
                observations: vec![],
            },
        );
        r.points.insert(
            5,
            Point3D {
                position: Vector3::new(0.1, 0.2, 0.3),
                color: [255, 0, 7],
                error_px: 0.5,
                track: vec![
                    TrackElement {
                        view_id: 1,
                        observation_idx: 0,
                    },
                    TrackElement {
                        view_id: 2,
                        observation_idx: 0,
                    },
                ],
            },
        );
        r
    }

    #[test]
    fn text_model_round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let mut r = sample();
        write_text_model(&r, dir.path()).unwrap();
        let back = read_text_model(dir.path()).unwrap();
        r.views.remove(&4); // unregistered views are not part of a COLMAP model
        assert_eq!(back.cameras, r.cameras);
        assert_eq!(back.points, r.points);
        for (id, v) in &r.views {
            let b = &back.views[id];
            assert_eq!(
                (&b.name, b.camera_id, &b.observations),
                (&v.name, v.camera_id, &v.observations)
            );
            let (p, q) = (b.cam_from_world.unwrap(), v.cam_from_world.unwrap());
            assert!(p.rotation.angle_to(&q.rotation) < 1e-12);
            assert!((p.translation - q.translation).norm() < 1e-12);
        }
    }

    #[test]
    fn malformed_models_give_errors_naming_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        write_text_model(&sample(), dir.path()).unwrap();
        let images = std::fs::read_to_string(dir.path().join("images.txt")).unwrap();
        std::fs::write(
            dir.path().join("images.txt"),
            images.replace(" 1 img_1.png", " 9 img_1.png"),
        )
        .unwrap();
        let err = read_text_model(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("images.txt") && err.contains("line 5") && err.contains("camera 9"),
            "{err}"
        );

        std::fs::write(
            dir.path().join("cameras.txt"),
            "1 PINHOLE 640 480 500 nan 1\n",
        )
        .unwrap();
        let err = read_text_model(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("cameras.txt") && err.contains("line 1"),
            "{err}"
        );
        std::fs::remove_file(dir.path().join("cameras.txt")).unwrap();
        assert!(read_text_model(dir.path())
            .unwrap_err()
            .to_string()
            .contains("cameras.txt"));
    }

    #[test]
    fn garbage_never_panics() {
        let dir = tempfile::tempdir().unwrap();
        let junk: &[&[u8]] = &[
            b"",
            b"\xff\xfe\x00",
            b"1 2 3 4 5 6 7 8 9 10 11 12 13",
            b"1 PINHOLE",
            b"#\n\n\n",
        ];
        for (i, a) in junk.iter().enumerate() {
            for b in junk {
                std::fs::write(dir.path().join("cameras.txt"), a).unwrap();
                std::fs::write(dir.path().join("images.txt"), b).unwrap();
                std::fs::write(dir.path().join("points3D.txt"), junk[(i + 1) % junk.len()])
                    .unwrap();
                let _ = read_text_model(dir.path());
            }
        }
    }
}
