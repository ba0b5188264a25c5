//! `Reconstruction`: cameras, views (images with optional poses and 2D observations) and 3D points with
//! colours and tracks, as plain data, mirroring COLMAP's sparse model.

use std::collections::BTreeMap;

use nalgebra::{Point2, Vector3};
use serde::{Deserialize, Serialize};

use crate::camera::Camera;
use crate::ids::{CameraId, PointId, ViewId};
use crate::rigid3::Rigid3;

/// A 2D observation in a view: a keypoint position, and the 3D point it belongs to, if any.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Pixel position (COLMAP convention).
    pub xy: Point2<f64>,
    /// The 3D point this observation is part of.
    pub point_id: Option<PointId>,
}

/// One image of the reconstruction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct View {
    /// Image file name (relative to the image folder).
    pub name: String,
    /// Its camera.
    pub camera_id: CameraId,
    /// World-to-camera pose; `None` when the view is not registered.
    pub cam_from_world: Option<Rigid3>,
    /// 2D observations (COLMAP's POINTS2D).
    pub observations: Vec<Observation>,
}

/// One element of a track: observation `observation_idx` of view `view_id` (its keypoint index).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct TrackElement {
    /// The view.
    pub view_id: ViewId,
    /// Index into that view's observations.
    pub observation_idx: u32,
}

/// A triangulated 3D point.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Point3D {
    /// Position in world coordinates.
    pub position: Vector3<f64>,
    /// RGB colour.
    pub color: [u8; 3],
    /// Mean reprojection error, pixels.
    pub error_px: f64,
    /// The observations of this point.
    pub track: Vec<TrackElement>,
}

/// Cameras, views and points: the output of SfM and the input of refinement.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Reconstruction {
    /// Cameras by id.
    pub cameras: BTreeMap<CameraId, Camera>,
    /// Views by id.
    pub views: BTreeMap<ViewId, View>,
    /// 3D points by id.
    pub points: BTreeMap<PointId, Point3D>,
}

impl Reconstruction {
    /// Views that have a pose, with it.
    pub fn registered_views(&self) -> impl Iterator<Item = (ViewId, &View, Rigid3)> {
        self.views
            .iter()
            .filter_map(|(&id, v)| v.cam_from_world.map(|p| (id, v, p)))
    }

    /// Number of registered views.
    pub fn num_registered(&self) -> usize {
        self.registered_views().count()
    }

    /// The view with the given image name.
    pub fn view_by_name(&self, name: &str) -> Option<(ViewId, &View)> {
        self.views
            .iter()
            .find(|(_, v)| v.name == name)
            .map(|(&id, v)| (id, v))
    }

    /// Root-mean-square reprojection error over all track elements of registered views, pixels
    /// (`None` without observations).
    pub fn reprojection_rmse_px(&self) -> Option<f64> {
        let mut sum = 0.0;
        let mut n = 0usize;
        for point in self.points.values() {
            for el in &point.track {
                let Some(view) = self.views.get(&el.view_id) else {
                    continue;
                };
                let (Some(pose), Some(camera), Some(obs)) = (
                    view.cam_from_world,
                    self.cameras.get(&view.camera_id),
                    view.observations.get(el.observation_idx as usize),
                ) else {
                    continue;
                };
                if let Some(px) = camera.project(&pose.transform_vector_point(&point.position)) {
                    sum += (px - obs.xy).norm_squared();
                    n += 1;
                }
            }
        }
        (n > 0).then(|| (sum / n as f64).sqrt())
    }

    /// Applies a similarity `x -> s R x + t` to the world: points move, poses follow so projections are
    /// unchanged. Used to align a reconstruction to ground truth or to rescale it.
    pub fn transform_world(&mut self, scale: f64, new_from_old: &Rigid3) {
        for p in self.points.values_mut() {
            p.position = new_from_old.transform_vector_point(&(p.position * scale));
        }
        let old_from_new = new_from_old.inverse();
        for v in self.views.values_mut() {
            if let Some(cam_from_world) = v.cam_from_world.as_mut() {
                // With x_old = old_from_new(x_new) / s, the camera frame is scaled by s as well so that
                // projections stay the same: new pose = (R R_n^T, s t - R R_n^T t_n).
                let rotation = cam_from_world.rotation * old_from_new.rotation;
                let translation = cam_from_world.rotation * old_from_new.translation
                    + cam_from_world.translation * scale;
                *cam_from_world = Rigid3::new(rotation, translation);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::PinholeCamera;
    use nalgebra::UnitQuaternion;

    fn tiny() -> Reconstruction {
        let mut r = Reconstruction::default();
        r.cameras
            .insert(1, Camera::Pinhole(PinholeCamera::centered(100, 100, 80.0)));
        let pose = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.1, 0.2, -0.1),
            Vector3::new(0.2, 0.0, 3.0),
        );
        let p = Vector3::new(0.1, -0.2, 0.5);
        let px = r.cameras[&1]
            .project(&pose.transform_vector_point(&p))
            .unwrap();
        r.views.insert(
            1,
            View {
                name: "a.png".into(),
                camera_id: 1,
                cam_from_world: Some(pose),
                observations: vec![Observation {
                    xy: px,
                    point_id: Some(7),
                }],
            },
        );
        r.points.insert(
            7,
            Point3D {
                position: p,
                color: [1, 2, 3],
                error_px: 0.0,
                track: vec![TrackElement {
                    view_id: 1,
                    observation_idx: 0,
                }],
            },
        );
        r
    }

    #[test]
    fn similarity_keeps_projections() {
        let mut r = tiny();
        assert!(r.reprojection_rmse_px().unwrap() < 1e-9);
        let t = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.5, -0.3, 1.0),
            Vector3::new(4.0, -2.0, 1.0),
        );
        r.transform_world(10.0, &t);
        assert!(r.reprojection_rmse_px().unwrap() < 1e-9);
        assert_eq!(r.num_registered(), 1);
        assert_eq!(r.view_by_name("a.png").map(|v| v.0), Some(1));
    }
}
