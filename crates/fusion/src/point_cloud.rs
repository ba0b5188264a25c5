//! `PointCloud`: positions with normals and colours, the output of fusion.

/// A coloured point cloud with normals (all three vectors have the same length).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    /// Positions, world frame.
    pub positions: Vec<[f32; 3]>,
    /// Unit normals (zero where unknown).
    pub normals: Vec<[f32; 3]>,
    /// RGB colours.
    pub colors: Vec<[u8; 3]>,
}

impl PointCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Whether there are no points.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Appends another cloud.
    pub fn extend(&mut self, other: PointCloud) {
        self.positions.extend(other.positions);
        self.normals.extend(other.normals);
        self.colors.extend(other.colors);
    }

    /// Keeps the points whose flag is true.
    pub fn retain_mask(&mut self, keep: &[bool]) {
        let mut i = 0;
        self.positions.retain(|_| {
            i += 1;
            keep[i - 1]
        });
        i = 0;
        self.normals.retain(|_| {
            i += 1;
            keep[i - 1]
        });
        i = 0;
        self.colors.retain(|_| {
            i += 1;
            keep[i - 1]
        });
    }
}
