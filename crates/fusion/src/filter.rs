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
struct VoxelSum {
    count: usize,
    position: [f64; 3],
    normal: [f64; 3],
    color: [f64; 3],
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
        e.count += 1;
        for k in 0..3 {
            e.position[k] += f64::from(cloud.positions[i][k]);
            e.normal[k] += f64::from(cloud.normals[i][k]);
            e.color[k] += f64::from(cloud.colors[i][k]);
        }
    }
    let mut out = PointCloud::default();
    for key in order {
        let VoxelSum {
            count,
            position: p,
            normal: q,
            color: c,
        } = cells[&key];
        let n = count as f64;
        let norm = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt().max(1e-12);
        out.positions.push(p.map(|v| (v / n) as f32));
        out.normals.push(q.map(|v| (v / norm) as f32));
        out.colors.push(c.map(|v| (v / n).round() as u8));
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
