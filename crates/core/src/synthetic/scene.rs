//! Scene description for the renderer: textured triangle meshes (planes, boxes, spheres, cylinders, rooms,
//! height fields) under one directional light with ambient term. World frame: z up, metres.

use nalgebra::{Rotation3, Vector2, Vector3};

use super::texture::Texture;
use crate::rng::Rng;

/// A mesh vertex.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Vertex {
    /// Position, world frame.
    pub position: Vector3<f64>,
    /// Unit normal, world frame.
    pub normal: Vector3<f64>,
    /// Texture coordinates (1 = one texture tile).
    pub uv: Vector2<f64>,
}

/// A triangle mesh with one texture.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    /// Vertices.
    pub vertices: Vec<Vertex>,
    /// Triangles as vertex indices, counter-clockwise seen from the side the normals point to.
    pub triangles: Vec<[u32; 3]>,
    /// Index into [`Scene::textures`].
    pub texture: usize,
    /// Specular strength (0 = matte). Specular highlights depend on the viewpoint.
    pub specular: f32,
}

/// Lighting: a directional light plus ambient.
#[derive(Clone, Copy, Debug)]
pub struct Light {
    /// Unit direction from the surface toward the light.
    pub direction: Vector3<f64>,
    /// Ambient intensity.
    pub ambient: f32,
    /// Diffuse intensity.
    pub diffuse: f32,
}

impl Default for Light {
    fn default() -> Self {
        Self {
            direction: Vector3::new(0.3, -0.4, 0.866).normalize(),
            ambient: 0.45,
            diffuse: 0.6,
        }
    }
}

/// Everything the renderer draws.
#[derive(Clone, Debug, Default)]
pub struct Scene {
    /// The meshes.
    pub meshes: Vec<Mesh>,
    /// The textures the meshes refer to.
    pub textures: Vec<Texture>,
    /// The light.
    pub light: Light,
    /// Colour where no surface is hit (top of the image; the bottom is a darker shade).
    pub background: [f32; 3],
}

impl Scene {
    /// Adds a texture and returns its index.
    pub fn add_texture(&mut self, texture: Texture) -> usize {
        self.textures.push(texture);
        self.textures.len() - 1
    }

    /// Number of triangles.
    pub fn triangle_count(&self) -> usize {
        self.meshes.iter().map(|m| m.triangles.len()).sum()
    }

    /// Axis-aligned bounds (min, max) of all vertices; `None` for an empty scene.
    pub fn bounding_box(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let mut it = self
            .meshes
            .iter()
            .flat_map(|m| m.vertices.iter().map(|v| v.position));
        let first = it.next()?;
        Some(it.fold((first, first), |(lo, hi), p| (lo.inf(&p), hi.sup(&p))))
    }

    /// `n` points sampled uniformly by area on the scene's surfaces, with their geometric normals: the
    /// "true surface" against which reconstructions are scored.
    pub fn sample_surface(&self, n: usize, seed: u64) -> Vec<(Vector3<f64>, Vector3<f64>)> {
        let tris: Vec<[Vector3<f64>; 3]> = self
            .meshes
            .iter()
            .flat_map(|m| {
                m.triangles
                    .iter()
                    .map(move |t| [0, 1, 2].map(|k| m.vertices[t[k] as usize].position))
            })
            .collect();
        let mut cumulative = Vec::with_capacity(tris.len());
        let mut total = 0.0;
        for t in &tris {
            total += 0.5 * (t[1] - t[0]).cross(&(t[2] - t[0])).norm();
            cumulative.push(total);
        }
        if tris.is_empty() || total <= 0.0 {
            return Vec::new();
        }
        let mut rng = Rng::new(seed);
        (0..n)
            .map(|_| {
                let r = rng.uniform() * total;
                let i = cumulative.partition_point(|&c| c < r).min(tris.len() - 1);
                let t = &tris[i];
                let (mut a, mut b) = (rng.uniform(), rng.uniform());
                if a + b > 1.0 {
                    a = 1.0 - a;
                    b = 1.0 - b;
                }
                let p = t[0] + (t[1] - t[0]) * a + (t[2] - t[0]) * b;
                let nrm = (t[1] - t[0]).cross(&(t[2] - t[0])).normalize();
                (p, nrm)
            })
            .collect()
    }
}

impl Mesh {
    fn push_quad(&mut self, corners: [Vector3<f64>; 4], uvs: [Vector2<f64>; 4]) {
        let normal = (corners[1] - corners[0])
            .cross(&(corners[3] - corners[0]))
            .normalize();
        let base = self.vertices.len() as u32;
        for (position, uv) in corners.into_iter().zip(uvs) {
            self.vertices.push(Vertex {
                position,
                normal,
                uv,
            });
        }
        self.triangles.push([base, base + 1, base + 2]);
        self.triangles.push([base, base + 2, base + 3]);
    }

    /// A parallelogram `origin + s*edge_u + t*edge_v`, s,t in [0,1], facing `edge_u x edge_v`, with the
    /// texture repeated every `tile_m` metres.
    pub fn quad(
        origin: Vector3<f64>,
        edge_u: Vector3<f64>,
        edge_v: Vector3<f64>,
        tile_m: f64,
        texture: usize,
    ) -> Mesh {
        let mut m = Mesh {
            texture,
            ..Mesh::default()
        };
        let (su, sv) = (edge_u.norm() / tile_m, edge_v.norm() / tile_m);
        m.push_quad(
            [
                origin,
                origin + edge_u,
                origin + edge_u + edge_v,
                origin + edge_v,
            ],
            [
                Vector2::new(0.0, sv),
                Vector2::new(su, sv),
                Vector2::new(su, 0.0),
                Vector2::new(0.0, 0.0),
            ],
        );
        m
    }

    /// A box centred at `center` with half extents `half`, rotated by `yaw_rad` about z; faces point outward
    /// (or inward when `inward`, for rooms).
    pub fn cuboid(
        center: Vector3<f64>,
        half: Vector3<f64>,
        yaw_rad: f64,
        tile_m: f64,
        texture: usize,
        inward: bool,
    ) -> Mesh {
        let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_rad);
        let corner = |sx: f64, sy: f64, sz: f64| {
            center + rot * Vector3::new(sx * half.x, sy * half.y, sz * half.z)
        };
        // Each face as (origin corner, u corner, v corner): outward normal = u x v.
        let faces = [
            (
                corner(-1., -1., -1.),
                corner(1., -1., -1.),
                corner(-1., -1., 1.),
            ), // -y
            (
                corner(1., 1., -1.),
                corner(-1., 1., -1.),
                corner(1., 1., 1.),
            ), // +y
            (
                corner(1., -1., -1.),
                corner(1., 1., -1.),
                corner(1., -1., 1.),
            ), // +x
            (
                corner(-1., 1., -1.),
                corner(-1., -1., -1.),
                corner(-1., 1., 1.),
            ), // -x
            (
                corner(-1., -1., 1.),
                corner(1., -1., 1.),
                corner(-1., 1., 1.),
            ), // +z
            (
                corner(-1., 1., -1.),
                corner(1., 1., -1.),
                corner(-1., -1., -1.),
            ), // -z
        ];
        let mut m = Mesh {
            texture,
            ..Mesh::default()
        };
        for (o, u, v) in faces {
            let (eu, ev) = if inward {
                (v - o, u - o)
            } else {
                (u - o, v - o)
            };
            let q = Mesh::quad(o, eu, ev, tile_m, texture);
            m.append(q);
        }
        m
    }

    /// A UV sphere; the texture wraps `tiles` times around the equator.
    pub fn sphere(
        center: Vector3<f64>,
        radius: f64,
        rings: u32,
        tiles: f64,
        texture: usize,
    ) -> Mesh {
        let rings = rings.max(4);
        let segments = rings * 2;
        let mut m = Mesh {
            texture,
            ..Mesh::default()
        };
        for r in 0..=rings {
            let theta = std::f64::consts::PI * f64::from(r) / f64::from(rings);
            for s in 0..=segments {
                let phi = std::f64::consts::TAU * f64::from(s) / f64::from(segments);
                let n = Vector3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                );
                m.vertices.push(Vertex {
                    position: center + n * radius,
                    normal: n,
                    uv: Vector2::new(
                        tiles * f64::from(s) / f64::from(segments),
                        tiles * 0.5 * f64::from(r) / f64::from(rings),
                    ),
                });
            }
        }
        let row = segments + 1;
        for r in 0..rings {
            for s in 0..segments {
                let a = r * row + s;
                let b = a + row;
                if r != 0 {
                    m.triangles.push([a, b, a + 1]);
                }
                if r != rings - 1 {
                    m.triangles.push([a + 1, b, b + 1]);
                }
            }
        }
        m
    }

    /// An upright cylinder standing on `base_center` with end caps.
    pub fn cylinder(
        base_center: Vector3<f64>,
        radius: f64,
        height: f64,
        segments: u32,
        tile_m: f64,
        texture: usize,
    ) -> Mesh {
        let segments = segments.max(3);
        let mut m = Mesh {
            texture,
            ..Mesh::default()
        };
        let circumference = std::f64::consts::TAU * radius;
        for s in 0..=segments {
            let phi = std::f64::consts::TAU * f64::from(s) / f64::from(segments);
            let n = Vector3::new(phi.cos(), phi.sin(), 0.0);
            let u = circumference * f64::from(s) / f64::from(segments) / tile_m;
            for (z, v) in [(0.0, height / tile_m), (height, 0.0)] {
                m.vertices.push(Vertex {
                    position: base_center + n * radius + Vector3::new(0.0, 0.0, z),
                    normal: n,
                    uv: Vector2::new(u, v),
                });
            }
        }
        for s in 0..segments {
            let a = 2 * s;
            m.triangles.push([a, a + 2, a + 1]);
            m.triangles.push([a + 1, a + 2, a + 3]);
        }
        // Caps: triangle fans.
        for (z, up) in [(height, 1.0), (0.0, -1.0)] {
            let normal = Vector3::new(0.0, 0.0, up);
            let c = m.vertices.len() as u32;
            m.vertices.push(Vertex {
                position: base_center + Vector3::new(0.0, 0.0, z),
                normal,
                uv: Vector2::new(0.5, 0.5),
            });
            for s in 0..=segments {
                let phi = std::f64::consts::TAU * f64::from(s) / f64::from(segments);
                let d = Vector3::new(phi.cos(), phi.sin(), 0.0);
                m.vertices.push(Vertex {
                    position: base_center + d * radius + Vector3::new(0.0, 0.0, z),
                    normal,
                    uv: Vector2::new(
                        0.5 + 0.5 * d.x * radius / tile_m,
                        0.5 + 0.5 * d.y * radius / tile_m,
                    ),
                });
            }
            for s in 0..segments {
                let (a, b) = (c + 1 + s, c + 2 + s);
                m.triangles
                    .push(if up > 0.0 { [c, a, b] } else { [c, b, a] });
            }
        }
        m
    }

    /// A height field `z = height(x, y)` over `[x0, x1] x [y0, y1]` sampled on an `n x n` grid, facing up.
    pub fn height_field(
        x_range: (f64, f64),
        y_range: (f64, f64),
        n: u32,
        tile_m: f64,
        texture: usize,
        height: impl Fn(f64, f64) -> f64,
    ) -> Mesh {
        let n = n.max(2);
        let mut m = Mesh {
            texture,
            ..Mesh::default()
        };
        let step_x = (x_range.1 - x_range.0) / f64::from(n - 1);
        let step_y = (y_range.1 - y_range.0) / f64::from(n - 1);
        let h = 1e-3;
        for j in 0..n {
            for i in 0..n {
                let x = x_range.0 + step_x * f64::from(i);
                let y = y_range.0 + step_y * f64::from(j);
                let dzdx = (height(x + h, y) - height(x - h, y)) / (2.0 * h);
                let dzdy = (height(x, y + h) - height(x, y - h)) / (2.0 * h);
                m.vertices.push(Vertex {
                    position: Vector3::new(x, y, height(x, y)),
                    normal: Vector3::new(-dzdx, -dzdy, 1.0).normalize(),
                    uv: Vector2::new(x / tile_m, -y / tile_m),
                });
            }
        }
        for j in 0..n - 1 {
            for i in 0..n - 1 {
                let a = j * n + i;
                m.triangles.push([a, a + 1, a + n + 1]);
                m.triangles.push([a, a + n + 1, a + n]);
            }
        }
        m
    }

    /// Appends another mesh's geometry (its texture index is ignored).
    pub fn append(&mut self, other: Mesh) {
        let base = self.vertices.len() as u32;
        self.vertices.extend(other.vertices);
        self.triangles
            .extend(other.triangles.into_iter().map(|t| t.map(|i| i + base)));
    }

    /// Sets the specular strength.
    pub fn with_specular(mut self, specular: f32) -> Mesh {
        self.specular = specular;
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normals_follow_winding_and_surface_samples_lie_on_surfaces() {
        let cube = Mesh::cuboid(
            Vector3::zeros(),
            Vector3::new(1.0, 2.0, 3.0),
            0.3,
            1.0,
            0,
            false,
        );
        for t in &cube.triangles {
            let [a, b, c] = t.map(|i| cube.vertices[i as usize]);
            let geo = (b.position - a.position).cross(&(c.position - a.position));
            assert!(geo.dot(&a.normal) > 0.0);
            // Outward: the normal points away from the centre.
            assert!(a.position.dot(&a.normal) > 0.0);
        }
        let sphere = Mesh::sphere(Vector3::new(1.0, 0.0, 0.0), 2.0, 24, 2.0, 0);
        let scene = Scene {
            meshes: vec![sphere],
            ..Scene::default()
        };
        for (p, n) in scene.sample_surface(200, 1) {
            let r = (p - Vector3::new(1.0, 0.0, 0.0)).norm();
            assert!((r - 2.0).abs() < 0.02, "{r}");
            assert!(n.dot(&(p - Vector3::new(1.0, 0.0, 0.0))) > 0.0);
        }
        let (lo, hi) = scene.bounding_box().unwrap();
        assert!((hi.x - 3.0).abs() < 1e-9 && (lo.x + 1.0).abs() < 1e-9);
    }
}
