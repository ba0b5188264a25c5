//! Mesh decimation by vertex clustering (Rossignac and Borrel, "Multi-resolution 3D approximations for
//! rendering complex scenes", 1993): vertices in the same cell of a grid of side `cell` merge into their mean,
//! triangles that collapse are dropped. Fast and robust; it does not preserve topology at coarse cells.

use std::collections::HashMap;

use crate::filter::VoxelSum;
use crate::grid::cell_of;
use crate::mesh::TriangleMesh;

/// Decimates `mesh` on a grid of side `cell` (> 0).
pub fn decimate_by_clustering(mesh: &TriangleMesh, cell: f32) -> TriangleMesh {
    let mut cluster_of: HashMap<[i32; 3], u32> = HashMap::new();
    let mut sums: Vec<VoxelSum> = Vec::new();
    let remap: Vec<u32> = mesh
        .positions
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let id = *cluster_of.entry(cell_of(p, cell)).or_insert_with(|| {
                sums.push(VoxelSum::default());
                (sums.len() - 1) as u32
            });
            let normal = mesh.normals.get(i).copied().unwrap_or([0.0; 3]);
            let color = mesh.colors.get(i).copied().unwrap_or([128; 3]);
            sums[id as usize].add(p, &normal, &color);
            id
        })
        .collect();
    let mut out = TriangleMesh::default();
    for s in &sums {
        let (p, n, c) = s.mean();
        out.positions.push(p);
        out.normals.push(n);
        out.colors.push(c);
    }
    let mut seen = std::collections::HashSet::new();
    for t in &mesh.indices {
        let r = t.map(|i| remap[i as usize]);
        if r[0] == r[1] || r[1] == r[2] || r[0] == r[2] {
            continue;
        }
        let mut key = r;
        key.sort_unstable();
        if seen.insert(key) {
            out.indices.push(r);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fine_grid_mesh_is_reduced_and_stays_in_place() {
        let n = 40u32;
        let mut m = TriangleMesh::default();
        for j in 0..n {
            for i in 0..n {
                m.positions
                    .push([i as f32 / (n - 1) as f32, j as f32 / (n - 1) as f32, 0.0]);
                m.normals.push([0.0, 0.0, 1.0]);
                m.colors.push([100, 150, 200]);
            }
        }
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                let a = j * n + i;
                m.indices.push([a, a + 1, a + n + 1]);
                m.indices.push([a, a + n + 1, a + n]);
            }
        }
        let d = decimate_by_clustering(&m, 0.1);
        assert!(
            d.triangle_count() < m.triangle_count() / 10 && d.triangle_count() > 50,
            "{}",
            d.triangle_count()
        );
        assert!(d
            .positions
            .iter()
            .all(|p| p[2] == 0.0 && (0.0..=1.0).contains(&p[0])));
        assert!(d.colors.iter().all(|&c| c == [100, 150, 200]));
        assert!(d
            .indices
            .iter()
            .flatten()
            .all(|&i| (i as usize) < d.vertex_count()));
    }
}
