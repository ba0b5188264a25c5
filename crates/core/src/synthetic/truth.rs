//! Ground-truth correspondences between rendered views: where a pixel of one view lands in another, using the
//! exact depth and poses, with an occlusion check against the other view's depth.

use nalgebra::{Point2, Vector3};

use super::render::RenderedView;

/// Depth of `view` at continuous pixel position (x, y), interpolating inverse depth bilinearly (exact on
/// planes); `None` if any of the four neighbours is invalid or they straddle a depth edge (> 5 %).
pub fn depth_at(view: &RenderedView, x: f64, y: f64) -> Option<f64> {
    let (u, v) = (x - 0.5, y - 0.5);
    let (x0, y0) = (u.floor(), v.floor());
    if x0 < 0.0
        || y0 < 0.0
        || x0 + 1.0 >= f64::from(view.depth.width)
        || y0 + 1.0 >= f64::from(view.depth.height)
    {
        return None;
    }
    let (fx, fy) = (u - x0, v - y0);
    let (x0, y0) = (x0 as u32, y0 as u32);
    let inv = |xx, yy| view.depth.get(xx, yy).map(|d| 1.0 / f64::from(d));
    let (a, b, c, d) = (
        inv(x0, y0)?,
        inv(x0 + 1, y0)?,
        inv(x0, y0 + 1)?,
        inv(x0 + 1, y0 + 1)?,
    );
    let (lo, hi) = (a.min(b).min(c).min(d), a.max(b).max(c).max(d));
    if hi > 1.05 * lo {
        return None;
    }
    let top = a * (1.0 - fx) + b * fx;
    let bottom = c * (1.0 - fx) + d * fx;
    Some(1.0 / (top * (1.0 - fy) + bottom * fy))
}

/// The world point seen at continuous pixel position (x, y) of `view`.
pub fn point_at(view: &RenderedView, x: f64, y: f64) -> Option<Vector3<f64>> {
    let d = depth_at(view, x, y)?;
    let p = view.camera.ray_in_cam(Point2::new(x, y)) * d;
    Some(view.cam_from_world.inverse().transform_vector_point(&p))
}

/// Where pixel (x, y) of `a` appears in `b`: `None` if it has no depth, projects outside `b`, or is hidden
/// there (relative depth disagreement above 1 %).
pub fn corresponding_pixel(
    a: &RenderedView,
    b: &RenderedView,
    x: f64,
    y: f64,
) -> Option<Point2<f64>> {
    let world = point_at(a, x, y)?;
    let pb = b.cam_from_world.transform_vector_point(&world);
    let px = b.camera.project(&pb)?;
    let db = depth_at(b, px.x, px.y)?;
    (((db - pb.z) / pb.z).abs() < 0.01).then_some(px)
}
