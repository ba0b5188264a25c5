//! Georeferencing from the photos' EXIF GPS: the similarity that best maps the registered cameras' centres
//! onto their GPS positions in a local East-North-Up frame (metres, up = z; `sfm_core::geo`) moves the
//! whole model there, and `georeference.json` in the workspace records the frame's WGS84 origin, the
//! similarity and the fit. Needs three or more registered photos with GPS spread wider than the GPS
//! errors. Where the positions lie along a line (a walk down a street), GPS cannot say how the model turns
//! about it; that roll is then taken from the cameras, assumed upright on average (as handheld photos,
//! EXIF orientation applied, are), and the file says so.

use std::collections::BTreeMap;

use nalgebra::Vector3;
use serde::Serialize;
use sfm_core::alignment::{umeyama, Similarity};
use sfm_core::geo::{EnuFrame, Geodetic};
use sfm_core::{Reconstruction, Rigid3, ViewId};

use crate::photos::Photo;

/// The file in the workspace.
pub const GEOREFERENCE_FILE: &str = "georeference.json";

/// What `georeference.json` holds.
#[derive(Clone, Debug, Serialize)]
pub struct Georeference {
    /// The ENU frame's origin: the mean of the fitted photos' GPS positions (WGS84 degrees, metres).
    pub origin_latitude_deg: f64,
    /// Longitude of the origin.
    pub origin_longitude_deg: f64,
    /// Height of the origin (0 where the photos record no altitude).
    pub origin_height_m: f64,
    /// `enu = scale * R * x + t` for a point `x` of the model as SfM made it.
    pub scale: f64,
    /// R as a quaternion (w, x, y, z).
    pub rotation_wxyz: [f64; 4],
    /// t, metres.
    pub translation_m: [f64; 3],
    /// Photos whose GPS the similarity was fitted to (after dropping outliers), of those with GPS.
    pub photos_fitted: usize,
    /// Registered photos with a GPS position.
    pub photos_with_gps: usize,
    /// Root-mean-square distance of the fitted cameras from their GPS positions, metres (after the
    /// adjustment with the GPS prior when it ran).
    pub rms_m: f64,
    /// The same after the similarity alone.
    pub similarity_rms_m: f64,
    /// What fixed the rotation about the positions' main direction.
    pub roll_from: RollFrom,
    /// The standard deviation the GPS prior was given in the bundle adjustment after the similarity,
    /// metres (`null`: no such adjustment).
    pub prior_std_m: Option<f64>,
}

/// What fixed the georeference's rotation about the GPS positions' main direction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum RollFrom {
    /// The positions themselves (`"gps"`).
    #[serde(rename = "gps")]
    Gps,
    /// The cameras, taken as upright, where the positions lie too close to a line (`"upright cameras"`).
    #[serde(rename = "upright cameras")]
    UprightCameras,
}

impl Georeference {
    /// Bundle adjustment of the georeferenced `model` with each fitted photo's camera centre pulled to
    /// its GPS `positions` (ENU, metres) within `std_m`, refining what the mapper's global adjustments
    /// refine; `rms_m` and `prior_std_m` are updated. Not where the roll came from the cameras (the
    /// positions along a line leave it free in the adjustment).
    pub fn adjust_with_prior(
        &mut self,
        model: &mut Reconstruction,
        positions: &BTreeMap<ViewId, Vector3<f64>>,
        std_m: f64,
        mapper: &sfm_init::MapperOptions,
    ) {
        if self.roll_from != RollFrom::Gps {
            tracing::warn!("the GPS positions lie along a line: not used as a prior");
            return;
        }
        if sfm_init::adjust_with_position_priors(
            model,
            positions,
            std_m,
            mapper.refine_intrinsics,
            &mapper.ba,
        )
        .is_some()
        {
            self.rms_m = rms_from(model, positions);
            self.prior_std_m = Some(std_m);
        }
    }
}

/// RMS distance of the views' camera centres from `positions`.
fn rms_from(model: &Reconstruction, positions: &BTreeMap<ViewId, Vector3<f64>>) -> f64 {
    let squares: Vec<f64> = positions
        .iter()
        .filter_map(|(v, p)| {
            let pose = model.views.get(v)?.cam_from_world?;
            Some((pose.inverse().translation - p).norm_squared())
        })
        .collect();
    (squares.iter().sum::<f64>() / squares.len().max(1) as f64).sqrt()
}

/// Moves `model` into the ENU frame of its photos' GPS positions; with the georeference, the ENU
/// position of each view the similarity was fitted to. `None` (the model untouched) with fewer than
/// three usable positions, positions spread within the fit's errors, or a line of them that the upright
/// cameras cannot orient either.
pub fn georeference(
    model: &mut Reconstruction,
    photos: &[Photo],
) -> Option<(Georeference, BTreeMap<ViewId, Vector3<f64>>)> {
    let gps_of: std::collections::HashMap<&str, sfm_core::io::exif::GpsPosition> = photos
        .iter()
        .filter_map(|p| Some((p.name.as_str(), p.exif.as_ref()?.gps?)))
        .collect();
    let with_altitude = gps_of.values().all(|g| g.altitude_m.is_some());
    let mut pairs: Vec<(Vector3<f64>, Geodetic)> = Vec::new();
    let mut ids: Vec<ViewId> = Vec::new();
    for (id, view, pose) in model.registered_views() {
        let Some(&gps) = gps_of.get(view.name.as_str()) else {
            continue;
        };
        let height_m = if with_altitude {
            gps.altitude_m.unwrap_or(0.0)
        } else {
            0.0
        };
        pairs.push((
            pose.inverse().translation,
            Geodetic {
                latitude_deg: gps.latitude_deg,
                longitude_deg: gps.longitude_deg,
                height_m,
            },
        ));
        ids.push(id);
    }
    if pairs.len() < 3 {
        return None;
    }
    let n = pairs.len() as f64;
    let origin = Geodetic {
        latitude_deg: pairs.iter().map(|p| p.1.latitude_deg).sum::<f64>() / n,
        longitude_deg: pairs.iter().map(|p| p.1.longitude_deg).sum::<f64>() / n,
        height_m: pairs.iter().map(|p| p.1.height_m).sum::<f64>() / n,
    };
    let frame = EnuFrame::new(origin);
    let src: Vec<_> = pairs.iter().map(|p| p.0).collect();
    let dst: Vec<_> = pairs.iter().map(|p| frame.enu(&p.1)).collect();
    let (mut fit, kept) = robust_similarity(&src, &dst)?;
    let rms = |fit: &Similarity| {
        let sq: f64 = kept
            .iter()
            .map(|&i| (fit.apply(&src[i]) - dst[i]).norm_squared())
            .sum();
        (sq / kept.len() as f64).sqrt()
    };
    let kept_dst: Vec<Vector3<f64>> = kept.iter().map(|&i| dst[i]).collect();
    let spread = Spread::of(&kept_dst);
    let fit_rms = rms(&fit);
    // Positions within their own errors of each other say nothing of the scale or the rotation.
    if spread.sigma[0] <= 3.0 * fit_rms {
        return None;
    }
    let mut roll_from = RollFrom::Gps;
    if spread.sigma[1] < (3.0 * fit_rms).max(0.01 * spread.sigma[0]) {
        // The cameras' summed x (right) and −y (up) axes in the model, then in ENU.
        let axes = model.registered_views().fold(
            (Vector3::zeros(), Vector3::zeros()),
            |(x, up), (_, _, pose)| {
                let r = pose.rotation_matrix();
                (x + r.row(0).transpose(), up - r.row(1).transpose())
            },
        );
        let to_enu = fit.rigid.rotation;
        let roll = upright_roll((to_enu * axes.0, to_enu * axes.1), &spread)?;
        fit = Similarity {
            scale: fit.scale,
            rigid: roll * fit.rigid,
        };
        roll_from = RollFrom::UprightCameras;
    }
    let rms_m = rms(&fit);
    model.transform_world(fit.scale, &fit.rigid);
    let q = fit.rigid.rotation.quaternion();
    let t = fit.rigid.translation;
    let positions = kept.iter().map(|&i| (ids[i], dst[i])).collect();
    let georeference = Georeference {
        origin_latitude_deg: origin.latitude_deg,
        origin_longitude_deg: origin.longitude_deg,
        origin_height_m: origin.height_m,
        scale: fit.scale,
        rotation_wxyz: [q.w, q.i, q.j, q.k],
        translation_m: [t.x, t.y, t.z],
        photos_fitted: kept.len(),
        photos_with_gps: pairs.len(),
        rms_m,
        similarity_rms_m: rms_m,
        roll_from,
        prior_std_m: None,
    };
    Some((georeference, positions))
}

/// The principal spreads (standard deviations, largest first) of points, their directions and centroid.
struct Spread {
    sigma: [f64; 3],
    axes: [Vector3<f64>; 3],
    centroid: Vector3<f64>,
}

impl Spread {
    fn of(points: &[Vector3<f64>]) -> Self {
        let n = points.len().max(1) as f64;
        let centroid = points.iter().sum::<Vector3<f64>>() / n;
        let cov = points
            .iter()
            .map(|p| (p - centroid) * (p - centroid).transpose())
            .sum::<nalgebra::Matrix3<f64>>()
            / n;
        let eig = cov.symmetric_eigen();
        let mut order = [0, 1, 2];
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        Self {
            sigma: order.map(|k| eig.eigenvalues[k].max(0.0).sqrt()),
            axes: order.map(|k| eig.eigenvectors.column(k).into_owned()),
            centroid,
        }
    }
}

/// The rotation about the positions' main direction `d` (through their centroid) that makes the cameras
/// upright on average, from their summed right (`x`) and up (`up`) axes in ENU: where the right axes cross
/// the line (a forward walk), they are made horizontal (the up axes choosing between the two ways);
/// where they run along it (a sideways walk, where that says nothing), the up axes are turned into the
/// vertical plane through `d`. `None` when the line is near vertical.
fn upright_roll((x, up): (Vector3<f64>, Vector3<f64>), spread: &Spread) -> Option<Rigid3> {
    let d = spread.axes[0];
    let across = |v: Vector3<f64>| v - d * v.dot(&d);
    let z = Vector3::z();
    let z_across = across(z);
    if z_across.norm() < 0.2 || x.norm() == 0.0 || up.norm() == 0.0 {
        return None;
    }
    // A basis of the plane across the line: e1 towards up, e2 = d x e1 (a turn by θ takes e1 towards e2).
    let e1 = z_across.normalize();
    let e2 = d.cross(&e1);
    let about_d = |angle: f64| {
        nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(d), angle)
    };
    let (x, up) = (x.normalize(), up.normalize());
    let x_across = across(x);
    let angle = if x_across.norm() > 0.5 {
        // (turned x)·z = (x·d)(d·z) + |x_across||z_across| cos φ = 0, φ the turned x_across's angle from e1.
        let c = (-(x.dot(&d) * d.dot(&z)) / (x_across.norm() * z_across.norm())).clamp(-1.0, 1.0);
        let alpha = x_across.dot(&e2).atan2(x_across.dot(&e1));
        let (a, b) = (c.acos() - alpha, -c.acos() - alpha);
        if (about_d(a) * up).z >= (about_d(b) * up).z {
            a
        } else {
            b
        }
    } else {
        let a = across(up);
        if a.norm() < 0.2 {
            return None;
        }
        d.dot(&a.cross(&z_across)).atan2(a.dot(&z_across))
    };
    let q = about_d(angle);
    let c = spread.centroid;
    Some(Rigid3::new(q, c - q * c))
}

/// Umeyama on all pairs, then again without those more than three times the median residual (and 1 m)
/// off: a few photos with a bad fix do not tilt the model.
fn robust_similarity(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
) -> Option<(Similarity, Vec<usize>)> {
    let all: Vec<usize> = (0..src.len()).collect();
    let first = umeyama(src, dst)?;
    let residuals: Vec<f64> = all
        .iter()
        .map(|&i| (first.apply(&src[i]) - dst[i]).norm())
        .collect();
    let median = sfm_core::alignment::median(&residuals);
    let kept: Vec<usize> = all
        .into_iter()
        .filter(|&i| residuals[i] <= (3.0 * median).max(1.0))
        .collect();
    if kept.len() < 3 || kept.len() == src.len() {
        return Some((first, (0..src.len()).collect()));
    }
    let s: Vec<_> = kept.iter().map(|&i| src[i]).collect();
    let d: Vec<_> = kept.iter().map(|&i| dst[i]).collect();
    Some((umeyama(&s, &d)?, kept))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, UnitQuaternion};
    use sfm_core::io::exif::{ExifCamera, GpsPosition};
    use sfm_core::rng::Rng;
    use sfm_core::{ImageF32, View};

    /// Eight upright cameras along the east axis of an ENU frame near Zurich (walking east, or sideways
    /// facing north), seen by SfM in a frame turned, scaled and shifted; GPS 0.3 m off per axis.
    fn walk(forward: bool) -> (Reconstruction, Vec<Photo>, Vec<Rotation3<f64>>) {
        let frame = EnuFrame::new(Geodetic {
            latitude_deg: 47.0,
            longitude_deg: 8.0,
            height_m: 400.0,
        });
        // Camera axes in ENU: x right, y down, z forward.
        let (right, forward_axis) = if forward {
            (-Vector3::y(), Vector3::x())
        } else {
            (Vector3::x(), Vector3::y())
        };
        let world_from_cam = Rotation3::from_basis_unchecked(&[right, -Vector3::z(), forward_axis]);
        let sfm_from_enu = Similarity {
            scale: 0.3,
            rigid: Rigid3::new(
                UnitQuaternion::from_euler_angles(0.4, -1.1, 2.0),
                Vector3::new(1.0, 2.0, 3.0),
            ),
        };
        let mut model = Reconstruction::default();
        let (mut photos, mut truth) = (Vec::new(), Vec::new());
        let mut rng = Rng::new(3);
        for i in 0..8u32 {
            // A slight, varying heading and pitch, as a handheld walk has.
            let wobble =
                Rotation3::from_euler_angles(0.02 * rng.normal(), 0.02 * rng.normal(), 0.0);
            let r_enu = world_from_cam * wobble;
            let c_enu = Vector3::new(2.0 * f64::from(i), 0.0, 1.6);
            truth.push(r_enu);
            let c = sfm_from_enu.apply(&c_enu);
            let r = sfm_from_enu.rigid.rotation.to_rotation_matrix() * r_enu;
            let cam_from_world = Rigid3::new(
                UnitQuaternion::from_rotation_matrix(&r.inverse()),
                -(r.inverse() * c),
            );
            let name = format!("{i}.jpg");
            model.views.insert(
                i + 1,
                View {
                    name: name.clone(),
                    camera_id: 1,
                    cam_from_world: Some(cam_from_world),
                    observations: Vec::new(),
                },
            );
            let noisy = c_enu + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.3;
            let g = frame.geodetic(&noisy);
            photos.push(Photo {
                path: name.clone().into(),
                name,
                bytes: 0,
                hash: String::new(),
                original_size: (640, 480),
                rgb: ImageF32 {
                    width: 0,
                    height: 0,
                    channels: 3,
                    data: Vec::new(),
                },
                exif: Some(ExifCamera {
                    gps: Some(GpsPosition {
                        latitude_deg: g.latitude_deg,
                        longitude_deg: g.longitude_deg,
                        altitude_m: Some(g.height_m),
                    }),
                    ..Default::default()
                }),
            });
        }
        (model, photos, truth)
    }

    #[test]
    fn a_walk_along_a_line_takes_its_roll_from_the_upright_cameras() {
        for forward in [true, false] {
            let (mut model, photos, truth) = walk(forward);
            let (g, positions) = georeference(&mut model, &photos).unwrap();
            assert_eq!(g.roll_from, RollFrom::UprightCameras);
            assert_eq!(positions.len(), 8);
            // The GPS frame's origin is the photos' mean position, so compare rotations only. The
            // line's direction is known to ~0.3 m over 14 m (1-2°), the roll to the cameras' wobble.
            let worst = model
                .views
                .values()
                .zip(&truth)
                .map(|(v, r)| {
                    let ours = v
                        .cam_from_world
                        .unwrap()
                        .rotation
                        .to_rotation_matrix()
                        .inverse();
                    (ours.inverse() * r).angle().to_degrees()
                })
                .fold(0.0, f64::max);
            assert!(worst < 3.0, "forward {forward}: a camera {worst:.2}° off");
            assert!(g.rms_m < 0.6, "{}", g.rms_m);
        }
    }
}
