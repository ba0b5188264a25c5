//! A uniform hash grid over 3D points for fixed-radius neighbour queries (cell size = query radius, so a
//! query visits the 27 cells around the point). Used by the outlier filter, voxel down-sampling and the
//! accuracy/completeness metric.

use std::collections::HashMap;

/// Points bucketed by cell.
pub struct HashGrid<'a> {
    points: &'a [[f32; 3]],
    cell: f32,
    cells: HashMap<[i32; 3], Vec<u32>>,
}

/// The integer cell of a point.
pub fn cell_of(p: &[f32; 3], cell: f32) -> [i32; 3] {
    [
        (p[0] / cell).floor() as i32,
        (p[1] / cell).floor() as i32,
        (p[2] / cell).floor() as i32,
    ]
}

fn dist2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

impl<'a> HashGrid<'a> {
    /// Buckets `points` into cells of side `cell` (> 0).
    pub fn new(points: &'a [[f32; 3]], cell: f32) -> Self {
        let mut cells: HashMap<[i32; 3], Vec<u32>> = HashMap::new();
        for (i, p) in points.iter().enumerate() {
            cells.entry(cell_of(p, cell)).or_default().push(i as u32);
        }
        Self {
            points,
            cell,
            cells,
        }
    }

    /// Distance from `q` to the nearest point if it is within the cell size, else `None`.
    pub fn nearest_within(&self, q: &[f32; 3]) -> Option<f32> {
        let mut best = f32::INFINITY;
        self.for_each_near(q, |_, d2| best = best.min(d2));
        (best <= self.cell * self.cell).then(|| best.sqrt())
    }

    /// Squared distances of up to `k` nearest points within the cell size, ascending (the query point
    /// itself, if stored, included).
    pub fn k_nearest_within(&self, q: &[f32; 3], k: usize) -> Vec<f32> {
        let mut d = Vec::new();
        let r2 = self.cell * self.cell;
        self.for_each_near(q, |_, d2| {
            if d2 <= r2 {
                d.push(d2);
            }
        });
        d.sort_by(f32::total_cmp);
        d.truncate(k);
        d
    }

    fn for_each_near(&self, q: &[f32; 3], mut f: impl FnMut(u32, f32)) {
        let c = cell_of(q, self.cell);
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    if let Some(ids) = self.cells.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) {
                        for &i in ids {
                            f(i, dist2(q, &self.points[i as usize]));
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn radius_queries() {
        let pts = vec![[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [3.0, 0.0, 0.0]];
        let g = HashGrid::new(&pts, 1.0);
        assert!((g.nearest_within(&[0.4, 0.0, 0.0]).unwrap() - 0.1).abs() < 1e-6);
        assert!(g.nearest_within(&[1.8, 0.0, 0.0]).is_none());
        assert_eq!(g.k_nearest_within(&[0.0, 0.0, 0.0], 5).len(), 2);
    }
}
