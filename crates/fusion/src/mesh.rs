//! `TriangleMesh`: indexed triangles with per-vertex normals and colours, the output of meshing.

/// An indexed triangle mesh (positions, normals and colours have one entry per vertex).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriangleMesh {
    /// Vertex positions, world frame.
    pub positions: Vec<[f32; 3]>,
    /// Unit vertex normals.
    pub normals: Vec<[f32; 3]>,
    /// Vertex colours.
    pub colors: Vec<[u8; 3]>,
    /// Triangles as vertex indices, counter-clockwise seen from outside (the side the normals face).
    pub indices: Vec<[u32; 3]>,
}

impl TriangleMesh {
    /// Number of vertices.
    pub fn vertex_count(&self) -> usize {
        self.positions.len()
    }

    /// Number of triangles.
    pub fn triangle_count(&self) -> usize {
        self.indices.len()
    }
}
