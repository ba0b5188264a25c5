//! The learned networks' cost volumes (DeepSFM, Wei et al., ECCV 2020, §3.2–3.3; `architecture.md` §2, §4.3):
//! the D-CV stacks reference features, source features warped through L fronto-parallel planes, the plane
//! depth projected into the source and the source's depth warped the same way (2·C+2 channels); the P-CV does
//! the same over pose hypotheses around the current pose, using the reference's current depth.

use candle_core::{Result, Tensor};
use nalgebra::{Matrix3, Vector3};

use super::ops::{grid_sample, resize_bilinear, SampleMode};

/// A relative pose `source_from_reference` (x_s = R·x_r + t), network units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RelPose {
    /// Rotation.
    pub r: Matrix3<f64>,
    /// Translation.
    pub t: Vector3<f64>,
}

impl RelPose {
    /// The identity.
    pub fn identity() -> Self {
        Self {
            r: Matrix3::identity(),
            t: Vector3::zeros(),
        }
    }
}

/// Intrinsics scaled to a feature map `1/factor` of the input: rows 0 and 1 of K divided by `factor`
/// (no half-pixel correction, as the official code).
pub fn scale_intrinsics(k: &Matrix3<f64>, factor: f64) -> Matrix3<f64> {
    let mut s = *k;
    for c in 0..3 {
        s[(0, c)] /= factor;
        s[(1, c)] /= factor;
    }
    s
}

/// Where the reference pixels land in the source for one set of 3-D points: normalised grid coordinates
/// (outside [−1, 1] set to 2, so zero padding reads 0) and the points' depth in the source camera.
fn project_points(
    points: impl Iterator<Item = Vector3<f64>>,
    k: &Matrix3<f64>,
    pose: &RelPose,
    size: (usize, usize),
    round_half_pixel: bool,
    grid: &mut Vec<[f32; 2]>,
    depth: &mut Vec<f32>,
) {
    let (h, w) = size;
    for x_r in points {
        let x_s = pose.r * x_r + pose.t;
        let p = k * x_s;
        let z = p.z.max(1e-3);
        let (mut x, mut y) = (p.x / z, p.y / z);
        if round_half_pixel {
            x = (2.0 * x).round() / 2.0;
            y = (2.0 * y).round() / 2.0;
        }
        let mut gx = 2.0 * x / (w as f64 - 1.0) - 1.0;
        let mut gy = 2.0 * y / (h as f64 - 1.0) - 1.0;
        if !(-1.0..=1.0).contains(&gx) || gx.is_nan() {
            gx = 2.0;
        }
        if !(-1.0..=1.0).contains(&gy) || gy.is_nan() {
            gy = 2.0;
        }
        grid.push([gx as f32, gy as f32]);
        depth.push(x_s.z as f32);
    }
}

/// The official plane depths d_i = min_depth·L / i (i = 0 is a plane at infinity).
pub fn plane_depths(num_planes: usize, min_depth: f64) -> Vec<f64> {
    (0..num_planes)
        .map(|i| min_depth * num_planes as f64 / (i as f64 + 1e-16))
        .collect()
}

/// The depths a D-CV sweeps: one slice per entry.
#[derive(Clone, Copy, Debug)]
pub enum Sweep<'a> {
    /// Fronto-parallel planes at these depths (the official D-CV).
    Planes(&'a [f64]),
    /// Per pixel, the reference's current depth (`center`, `h x w` at the feature resolution, > 0) times each
    /// of `factors`.
    AroundDepth {
        /// Depth per feature-map pixel, row-major.
        center: &'a [f32],
        /// Multipliers, one slice each.
        factors: &'a [f64],
    },
}

impl Sweep<'_> {
    /// Number of slices.
    pub fn len(&self) -> usize {
        match self {
            Sweep::Planes(p) => p.len(),
            Sweep::AroundDepth { factors, .. } => factors.len(),
        }
    }

    /// Whether there are no slices.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Depth of slice `slice` at feature-map pixel `pixel` (row-major).
    fn depth(&self, slice: usize, pixel: usize) -> f64 {
        match self {
            Sweep::Planes(p) => p[slice],
            Sweep::AroundDepth { center, factors } => f64::from(center[pixel]) * factors[slice],
        }
    }
}

/// Depth cost volume of one source: `1 x (2C+2) x L x h x w`. `ref_feat`, `src_feat` are `1 x C x h x w`;
/// `src_depth` is the source's depth at full resolution (`1 x 1 x H x W`), resized here to `h x w`; `k` is the
/// full-resolution intrinsics and `factor` the feature stride.
#[allow(clippy::too_many_arguments)]
pub fn depth_volume(
    ref_feat: &Tensor,
    src_feat: &Tensor,
    src_depth: &Tensor,
    k: &Matrix3<f64>,
    factor: f64,
    pose: &RelPose,
    sweep: Sweep<'_>,
    mode: SampleMode,
    round_half_pixel: bool,
) -> Result<Tensor> {
    let (_, _, h, w) = ref_feat.dims4()?;
    let l = sweep.len();
    let kf = scale_intrinsics(k, factor);
    let k_inv = kf
        .try_inverse()
        .ok_or_else(|| candle_core::Error::Msg("singular intrinsics".into()))?;
    let rays: Vec<Vector3<f64>> = (0..h)
        .flat_map(|v| (0..w).map(move |u| (u, v)))
        .map(|(u, v)| k_inv * Vector3::new(u as f64, v as f64, 1.0))
        .collect();
    let mut grid = Vec::with_capacity(l * h * w);
    let mut proj = Vec::with_capacity(l * h * w);
    if let Sweep::AroundDepth { center, .. } = sweep {
        if center.len() != h * w {
            candle_core::bail!(
                "depth volume: {} centre depths for a {w}x{h} feature map",
                center.len()
            );
        }
    }
    for slice in 0..l {
        project_points(
            rays.iter()
                .enumerate()
                .map(|(i, r)| r * sweep.depth(slice, i)),
            &kf,
            pose,
            (h, w),
            round_half_pixel,
            &mut grid,
            &mut proj,
        );
    }
    assemble(
        ref_feat,
        src_feat,
        src_depth,
        grid,
        proj,
        (mode, mode),
        ClampScope::PerSlice,
        true,
    )
}

/// Pose cost volume of one source over `hypotheses` (relative poses `source_from_reference`), built
/// from the reference's depth (`1 x 1 x H x W`, resized here), without the reference features: `1 x
/// (C+2) x N x h x w` (warped source features, projected depth, warped source depth). The reference
/// features, the same in every slice, enter through the first convolution's
/// [`super::layers::Conv3dNorm::constant_response`].
#[allow(clippy::too_many_arguments)]
pub fn pose_volume(
    ref_feat: &Tensor,
    ref_depth: &Tensor,
    src_feat: &Tensor,
    src_depth: &Tensor,
    k: &Matrix3<f64>,
    factor: f64,
    hypotheses: &[RelPose],
    depth_mode: SampleMode,
) -> Result<Tensor> {
    let (_, _, h, w) = ref_feat.dims4()?;
    let n = hypotheses.len();
    let kf = scale_intrinsics(k, factor);
    let k_inv = kf
        .try_inverse()
        .ok_or_else(|| candle_core::Error::Msg("singular intrinsics".into()))?;
    let ref_small = resize_bilinear(ref_depth, h, w)?;
    let d_ref = ref_small.flatten_all()?.to_vec1::<f32>()?;
    let points: Vec<Vector3<f64>> = (0..h)
        .flat_map(|v| (0..w).map(move |u| (u, v)))
        .zip(&d_ref)
        .map(|((u, v), &d)| k_inv * Vector3::new(u as f64, v as f64, 1.0) * f64::from(d))
        .collect();
    let mut grid = Vec::with_capacity(n * h * w);
    let mut proj = Vec::with_capacity(n * h * w);
    for pose in hypotheses {
        project_points(
            points.iter().copied(),
            &kf,
            pose,
            (h, w),
            false,
            &mut grid,
            &mut proj,
        );
    }
    assemble(
        ref_feat,
        src_feat,
        src_depth,
        grid,
        proj,
        (SampleMode::Bilinear, depth_mode),
        ClampScope::Whole,
        false,
    )
}

/// Over what the projected depth's upper clamp (max warped depth + 10) is taken.
enum ClampScope {
    /// Each hypothesis slice on its own (the D-CV: one call per plane in the official code).
    PerSlice,
    /// The whole volume (the P-CV).
    Whole,
}

/// The shared tail of both volumes: source features and the source's depth (resized to the feature map)
/// sampled at `grid`, the clamped projected depth, and (`with_reference`) the reference features
/// repeated over the `N` hypothesis slices, stacked as `1 x (2C+2) x N x h x w` (without them `1 x
/// (C+2) x N x h x w`).
#[allow(clippy::too_many_arguments)]
fn assemble(
    ref_feat: &Tensor,
    src_feat: &Tensor,
    src_depth: &Tensor,
    grid: Vec<[f32; 2]>,
    proj: Vec<f32>,
    (feat_mode, depth_mode): (SampleMode, SampleMode),
    clamp: ClampScope,
    with_reference: bool,
) -> Result<Tensor> {
    let (_, c, h, w) = ref_feat.dims4()?;
    let n = grid.len() / (h * w);
    let grid = vec![grid];
    let warped_feat = grid_sample(src_feat, &grid, feat_mode)?.reshape((1, c, n, h, w))?;
    let depth_small = resize_bilinear(src_depth, h, w)?;
    let warped_depth = grid_sample(&depth_small, &grid, depth_mode)?.reshape((1, 1, n, h, w))?;
    let proj = Tensor::from_vec(proj, (1, 1, n, h, w), ref_feat.device())?;
    let proj = match clamp {
        ClampScope::PerSlice => {
            let upper = (warped_depth.flatten_from(3)?.max_keepdim(3)? + 10.0)?.unsqueeze(4)?;
            proj.broadcast_minimum(&upper)?.maximum(1e-3)?
        }
        ClampScope::Whole => {
            let upper = (warped_depth.max_all()?.to_scalar::<f32>()? + 10.0).max(1e-3);
            proj.clamp(1e-3f32, upper)?
        }
    };
    if !with_reference {
        return Tensor::cat(&[&warped_feat, &proj, &warped_depth], 1);
    }
    let ref_rep = ref_feat.unsqueeze(2)?.broadcast_as((1, c, n, h, w))?;
    Tensor::cat(
        &[&ref_rep.contiguous()?, &warped_feat, &proj, &warped_depth],
        1,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn a_sweep_around_a_constant_depth_is_the_plane_sweep() {
        let dev = Device::Cpu;
        let (h, w) = (6, 8);
        let feat = |seed: f32| {
            let v: Vec<f32> = (0..4 * h * w).map(|i| (i as f32 * seed).sin()).collect();
            Tensor::from_vec(v, (1, 4, h, w), &dev).unwrap_or_else(|e| panic!("{e}"))
        };
        let src_depth =
            Tensor::full(3.0f32, (1, 1, 4 * h, 4 * w), &dev).unwrap_or_else(|e| panic!("{e}"));
        let k = Matrix3::new(30.0, 0.0, 15.5, 0.0, 30.0, 11.5, 0.0, 0.0, 1.0);
        let pose = RelPose {
            r: *nalgebra::Rotation3::from_euler_angles(0.01, -0.02, 0.005).matrix(),
            t: Vector3::new(0.3, -0.05, 0.02),
        };
        let centre = vec![2.0f32; h * w];
        let volume = |sweep| {
            depth_volume(
                &feat(0.37),
                &feat(0.91),
                &src_depth,
                &k,
                4.0,
                &pose,
                sweep,
                SampleMode::Bilinear,
                true,
            )
        };
        let planes = volume(Sweep::Planes(&[1.0, 2.0, 4.0])).unwrap_or_else(|e| panic!("{e}"));
        let around = volume(Sweep::AroundDepth {
            center: &centre,
            factors: &[0.5, 1.0, 2.0],
        })
        .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(planes.dims(), &[1, 10, 3, h, w]);
        let diff = (planes - around)
            .and_then(|d| d.abs()?.max_all()?.to_scalar::<f32>())
            .unwrap_or_else(|e| panic!("{e}"));
        assert!(diff < 1e-5, "{diff}");
        // A centre map of the wrong size is refused.
        let err = volume(Sweep::AroundDepth {
            center: &centre[1..],
            factors: &[1.0],
        });
        assert!(err.is_err());
    }
}
