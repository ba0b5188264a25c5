//! Point-cloud clean-up: voxel-grid down-sampling (one averaged point per occupied voxel) and statistical
//! outlier removal (Rusu et al., "Towards 3D point cloud based object maps for household environments",
//! RAS 2008): a point whose mean distance to its k nearest neighbours exceeds the global mean by more than
//! `std_ratio` standard deviations is removed. Neighbours are searched within `search_radius` (a point with
//! fewer than k neighbours there counts the missing ones at that radius).

use std::collections::HashMap;

use rayon::prelude::*;

use crate::grid::{cell_of, HashGrid};
use crate::point_cloud::PointCloud;

/// Running sums of one voxel: count, position, normal, colour.
#[derive(Clone, Copy, Default)]
pub(crate) struct VoxelSum {
    pub(crate) count: usize,
    pub(crate) position: [f64; 3],
    pub(crate) normal: [f64; 3],
    pub(crate) color: [f64; 3],
}

impl VoxelSum {
    pub(crate) fn add(&mut self, position: &[f32; 3], normal: &[f32; 3], color: &[u8; 3]) {
        self.count += 1;
        for k in 0..3 {
            self.position[k] += f64::from(position[k]);
            self.normal[k] += f64::from(normal[k]);
            self.color[k] += f64::from(color[k]);
        }
    }

    /// Mean position, unit mean normal ((0, 0, 1) if they cancel) and mean colour.
    pub(crate) fn mean(&self) -> ([f32; 3], [f32; 3], [u8; 3]) {
        let n = self.count.max(1) as f64;
        let q = self.normal;
        let l = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
        let normal = if l > 1e-12 {
            q.map(|v| (v / l) as f32)
        } else {
            [0.0, 0.0, 1.0]
        };
        (
            self.position.map(|v| (v / n) as f32),
            normal,
            self.color.map(|v| (v / n).round() as u8),
        )
    }
}

/// One point per occupied voxel of side `voxel` (> 0): mean position, colour and normal of its points.
pub fn voxel_downsample(cloud: &PointCloud, voxel: f32) -> PointCloud {
    let mut cells: HashMap<[i32; 3], VoxelSum> = HashMap::new();
    let mut order = Vec::new();
    for i in 0..cloud.len() {
        let key = cell_of(&cloud.positions[i], voxel);
        let e = cells.entry(key).or_insert_with(|| {
            order.push(key);
            VoxelSum::default()
        });
        e.add(&cloud.positions[i], &cloud.normals[i], &cloud.colors[i]);
    }
    let mut out = PointCloud::default();
    for key in order {
        let (p, q, c) = cells[&key].mean();
        out.positions.push(p);
        out.normals.push(q);
        out.colors.push(c);
    }
    out
}

/// Removes statistical outliers in place; returns how many were removed.
pub fn remove_statistical_outliers(
    cloud: &mut PointCloud,
    k: usize,
    std_ratio: f64,
    search_radius: f32,
) -> usize {
    if cloud.len() < 2 || k == 0 {
        return 0;
    }
    let grid = HashGrid::new(&cloud.positions, search_radius);
    let mean_dist: Vec<f64> = cloud
        .positions
        .par_iter()
        .map(|p| {
            // The point itself is among its neighbours: skip it.
            let d = grid.k_nearest_within(p, k + 1);
            let found: f64 = d.iter().skip(1).map(|v| f64::from(v.sqrt())).sum();
            let missing = (k + 1).saturating_sub(d.len().max(1)) as f64;
            (found + missing * f64::from(search_radius)) / k as f64
        })
        .collect();
    let n = mean_dist.len() as f64;
    let mean = mean_dist.iter().sum::<f64>() / n;
    let std = (mean_dist.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / n).sqrt();
    let limit = mean + std_ratio * std;
    let keep: Vec<bool> = mean_dist.iter().map(|&d| d <= limit).collect();
    let removed = keep.iter().filter(|&&k| !k).count();
    cloud.retain_mask(&keep);
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane_with_outliers() -> PointCloud {
        let mut c = PointCloud::default();
        for j in 0..50 {
            for i in 0..50 {
                c.positions.push([i as f32 * 0.02, j as f32 * 0.02, 0.0]);
            }
        }
        let n_plane = c.positions.len();
        let mut rng = sfm_core::rng::Rng::new(3);
        for _ in 0..50 {
            c.positions.push([
                rng.range(0.0, 1.0) as f32,
                rng.range(0.0, 1.0) as f32,
                rng.range(0.2, 1.0) as f32,
            ]);
        }
        c.normals = vec![[0.0, 0.0, 1.0]; c.positions.len()];
        c.colors = vec![[10, 20, 30]; c.positions.len()];
        assert_eq!(c.positions.len(), n_plane + 50);
        c
    }

    #[test]
    fn outliers_off_the_plane_are_removed() {
        let mut c = plane_with_outliers();
        let removed = remove_statistical_outliers(&mut c, 8, 2.0, 0.1);
        assert!((45..=60).contains(&removed), "{removed}");
        assert!(c.positions.iter().filter(|p| p[2] > 0.1).count() <= 2);
        assert_eq!(c.normals.len(), c.positions.len());
    }

    #[test]
    fn voxel_grid_merges_points() {
        let c = plane_with_outliers();
        let d = voxel_downsample(&c, 0.1);
        assert!(d.len() < c.len() / 5);
        assert!(d.colors.iter().all(|&c| c == [10, 20, 30]));
    }
}
