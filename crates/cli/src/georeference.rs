//! Georeferencing from the photos' EXIF GPS: the similarity that best maps the registered cameras' centres
//! onto their GPS positions in a local East-North-Up frame (metres, up = z; `sfm_core::geo`) moves the
//! whole model there, and `georeference.json` in the workspace records the frame's WGS84 origin, the
//! similarity and the fit. Needs three or more registered photos with GPS that are not on one line.

use serde::Serialize;
use sfm_core::alignment::{umeyama, Similarity};
use sfm_core::geo::{EnuFrame, Geodetic};
use sfm_core::Reconstruction;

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
    /// Root-mean-square distance of the fitted cameras from their GPS positions, metres.
    pub rms_m: f64,
}

/// Moves `model` into the ENU frame of its photos' GPS positions; `None` (the model untouched) with
/// fewer than three usable positions or positions on a line.
pub fn georeference(model: &mut Reconstruction, photos: &[Photo]) -> Option<Georeference> {
    let gps_of: std::collections::HashMap<&str, sfm_core::io::exif::GpsPosition> = photos
        .iter()
        .filter_map(|p| Some((p.name.as_str(), p.exif.as_ref()?.gps?)))
        .collect();
    let with_altitude = gps_of.values().all(|g| g.altitude_m.is_some());
    let mut pairs: Vec<(nalgebra::Vector3<f64>, Geodetic)> = Vec::new();
    for (_, view, pose) in model.registered_views() {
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
    if !spans_a_plane(&dst) {
        return None;
    }
    let (fit, kept) = robust_similarity(&src, &dst)?;
    let residuals: Vec<f64> = kept
        .iter()
        .map(|&i| (fit.apply(&src[i]) - dst[i]).norm())
        .collect();
    let rms_m = (residuals.iter().map(|r| r * r).sum::<f64>() / residuals.len() as f64).sqrt();
    model.transform_world(fit.scale, &fit.rigid);
    let q = fit.rigid.rotation.quaternion();
    let t = fit.rigid.translation;
    Some(Georeference {
        origin_latitude_deg: origin.latitude_deg,
        origin_longitude_deg: origin.longitude_deg,
        origin_height_m: origin.height_m,
        scale: fit.scale,
        rotation_wxyz: [q.w, q.i, q.j, q.k],
        translation_m: [t.x, t.y, t.z],
        photos_fitted: kept.len(),
        photos_with_gps: pairs.len(),
        rms_m,
    })
}

/// Whether the positions span more than a line: the second-largest spread is at least 1 % of the
/// largest (a straight walk leaves the rotation about it undetermined).
fn spans_a_plane(points: &[nalgebra::Vector3<f64>]) -> bool {
    let n = points.len() as f64;
    let mean = points.iter().sum::<nalgebra::Vector3<f64>>() / n;
    let cov = points
        .iter()
        .map(|p| (p - mean) * (p - mean).transpose())
        .sum::<nalgebra::Matrix3<f64>>()
        / n;
    let mut s: Vec<f64> = cov
        .symmetric_eigenvalues()
        .iter()
        .map(|v| v.max(0.0).sqrt())
        .collect();
    s.sort_by(|a, b| b.total_cmp(a));
    s[0] > 0.0 && s[1] >= 0.01 * s[0]
}

/// Umeyama on all pairs, then again without those more than three times the median residual (and 1 m)
/// off: a few photos with a bad fix do not tilt the model.
fn robust_similarity(
    src: &[nalgebra::Vector3<f64>],
    dst: &[nalgebra::Vector3<f64>],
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
