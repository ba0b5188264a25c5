//! Textures for the synthetic renderer: procedural patterns (fractal noise, marble, stripes, bricks,
//! gradients, checkers, near-uniform low-texture patches) and real photographs (CC0 / public-domain images
//! shipped by scikit-image, see `assets/textures/README.md`), each with a mip-map pyramid for trilinear
//! filtering (Williams, "Pyramidal parametrics", SIGGRAPH 1983).

use crate::error::{Error, Result};
use crate::rng::Rng;

/// An RGB texture with its mip-map levels (level 0 = full resolution), sampled with wrap-around.
#[derive(Clone, Debug)]
pub struct Texture {
    levels: Vec<Level>,
}

#[derive(Clone, Debug)]
struct Level {
    size: usize,
    rgb: Vec<[f32; 3]>,
}

/// Where a texture comes from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TextureKind {
    /// Fractal value noise between two colours.
    Noise {
        /// Colour at 0.
        a: [f32; 3],
        /// Colour at 1.
        b: [f32; 3],
        /// Base frequency in cycles per texture.
        frequency: f32,
    },
    /// Marble veins: a sine of a noise-perturbed coordinate.
    Marble {
        /// Vein colour.
        vein: [f32; 3],
        /// Base colour.
        base: [f32; 3],
    },
    /// Parallel stripes with slight noise.
    Stripes {
        /// First colour.
        a: [f32; 3],
        /// Second colour.
        b: [f32; 3],
        /// Stripes per texture.
        count: u32,
    },
    /// Running-bond bricks with mortar, per-brick colour variation and grain.
    Bricks {
        /// Mean brick colour.
        brick: [f32; 3],
        /// Mortar colour.
        mortar: [f32; 3],
    },
    /// A smooth gradient with faint grain.
    Gradient {
        /// Colour at the left edge.
        a: [f32; 3],
        /// Colour at the right edge.
        b: [f32; 3],
    },
    /// A checkerboard.
    Checker {
        /// First colour.
        a: [f32; 3],
        /// Second colour.
        b: [f32; 3],
        /// Squares per side.
        count: u32,
    },
    /// A nearly uniform patch (amplitude in intensity units, e.g. 0.01): the low-texture case.
    LowTexture {
        /// Base colour.
        color: [f32; 3],
        /// Noise amplitude.
        amplitude: f32,
    },
    /// One of the shipped photographs.
    Photo(Photo),
}

/// The shipped photographs (256x256 crops), see `crates/core/assets/textures/README.md`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Photo {
    /// Brick wall (CC0).
    Brick,
    /// Grass (CC0).
    Grass,
    /// Gravel (CC0).
    Gravel,
    /// Coffee cup on wood (CC0).
    Coffee,
    /// Chelsea the cat (CC0).
    Chelsea,
    /// Astronaut Eileen Collins (NASA, public domain).
    Astronaut,
    /// Falcon 9 launch (SpaceX, public domain).
    Rocket,
}

impl Photo {
    /// All photographs.
    pub const ALL: [Photo; 7] = [
        Photo::Brick,
        Photo::Grass,
        Photo::Gravel,
        Photo::Coffee,
        Photo::Chelsea,
        Photo::Astronaut,
        Photo::Rocket,
    ];

    fn jpeg(self) -> &'static [u8] {
        match self {
            Photo::Brick => include_bytes!("../../assets/textures/brick.jpg"),
            Photo::Grass => include_bytes!("../../assets/textures/grass.jpg"),
            Photo::Gravel => include_bytes!("../../assets/textures/gravel.jpg"),
            Photo::Coffee => include_bytes!("../../assets/textures/coffee.jpg"),
            Photo::Chelsea => include_bytes!("../../assets/textures/chelsea.jpg"),
            Photo::Astronaut => include_bytes!("../../assets/textures/astronaut.jpg"),
            Photo::Rocket => include_bytes!("../../assets/textures/rocket.jpg"),
        }
    }
}

const PROCEDURAL_SIZE: usize = 256;

impl Texture {
    /// Builds a texture (procedural ones are generated from `seed`).
    ///
    /// # Errors
    /// [`Error::Invalid`] if a shipped photograph fails to decode (a broken build).
    pub fn generate(kind: TextureKind, seed: u64) -> Result<Texture> {
        let n = PROCEDURAL_SIZE;
        let mut rng = Rng::new(seed);
        let noise = ValueNoise::new(&mut rng);
        let pixels: Vec<[f32; 3]> = match kind {
            TextureKind::Photo(photo) => return Texture::from_photo(photo),
            _ => (0..n * n)
                .map(|i| {
                    let u = (i % n) as f32 / n as f32;
                    let v = (i / n) as f32 / n as f32;
                    procedural(&kind, &noise, u, v)
                })
                .collect(),
        };
        Ok(Texture::from_level0(n, pixels))
    }

    fn from_photo(photo: Photo) -> Result<Texture> {
        let img = image::load_from_memory(photo.jpeg())
            .map_err(|e| Error::invalid("embedded texture", e.to_string()))?
            .to_rgb8();
        let (w, h) = img.dimensions();
        let size = w.min(h) as usize;
        let pixels = (0..size * size)
            .map(|i| {
                let p = img.get_pixel((i % size) as u32, (i / size) as u32).0;
                // sRGB-ish bytes to linear-ish [0, 1]; the renderer works in display space throughout.
                [p[0], p[1], p[2]].map(|c| f32::from(c) / 255.0)
            })
            .collect();
        Ok(Texture::from_level0(size, pixels))
    }

    /// A texture from a square level-0 image (`size` must be a power of two for a full pyramid; other sizes
    /// stop halving at the first odd size).
    pub fn from_level0(size: usize, rgb: Vec<[f32; 3]>) -> Texture {
        let mut levels = vec![Level { size, rgb }];
        while let Some(last) = levels.last() {
            if last.size < 2 || last.size % 2 != 0 {
                break;
            }
            let s = last.size / 2;
            let mut next = vec![[0.0f32; 3]; s * s];
            for y in 0..s {
                for x in 0..s {
                    let mut acc = [0.0f32; 3];
                    for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let p = last.rgb[(2 * y + dy) * last.size + 2 * x + dx];
                        for c in 0..3 {
                            acc[c] += 0.25 * p[c];
                        }
                    }
                    next[y * s + x] = acc;
                }
            }
            levels.push(Level { size: s, rgb: next });
        }
        Texture { levels }
    }

    /// Side length of level 0 in texels.
    pub fn size(&self) -> usize {
        self.levels[0].size
    }

    /// Trilinear sample at texture coordinates (u, v) (1 = one texture width, wrapping), for a footprint of
    /// `texels_per_sample` level-0 texels per sample.
    pub fn sample(&self, u: f64, v: f64, texels_per_sample: f64) -> [f32; 3] {
        let lod = texels_per_sample.max(1e-9).log2().max(0.0);
        let max_level = (self.levels.len() - 1) as f64;
        let lod = lod.min(max_level);
        let l0 = lod.floor() as usize;
        let l1 = (l0 + 1).min(self.levels.len() - 1);
        let t = (lod - l0 as f64) as f32;
        let a = self.levels[l0].bilinear(u, v);
        if t <= 0.0 || l1 == l0 {
            return a;
        }
        let b = self.levels[l1].bilinear(u, v);
        [0, 1, 2].map(|c| a[c] * (1.0 - t) + b[c] * t)
    }
}

impl Level {
    fn bilinear(&self, u: f64, v: f64) -> [f32; 3] {
        let n = self.size as f64;
        let x = u.rem_euclid(1.0) * n - 0.5;
        let y = v.rem_euclid(1.0) * n - 0.5;
        let x0 = x.floor();
        let y0 = y.floor();
        let fx = (x - x0) as f32;
        let fy = (y - y0) as f32;
        let s = self.size as i64;
        let wrap = |i: f64| (i as i64).rem_euclid(s) as usize;
        let (xa, xb, ya, yb) = (wrap(x0), wrap(x0 + 1.0), wrap(y0), wrap(y0 + 1.0));
        let p = |xx: usize, yy: usize| self.rgb[yy * self.size + xx];
        let (p00, p10, p01, p11) = (p(xa, ya), p(xb, ya), p(xa, yb), p(xb, yb));
        [0, 1, 2].map(|c| {
            let top = p00[c] * (1.0 - fx) + p10[c] * fx;
            let bottom = p01[c] * (1.0 - fx) + p11[c] * fx;
            top * (1.0 - fy) + bottom * fy
        })
    }
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [0, 1, 2].map(|c| a[c] * (1.0 - t) + b[c] * t)
}

fn procedural(kind: &TextureKind, noise: &ValueNoise, u: f32, v: f32) -> [f32; 3] {
    match *kind {
        TextureKind::Noise { a, b, frequency } => mix(a, b, noise.fbm(u, v, frequency, 6)),
        TextureKind::Marble { vein, base } => {
            let turb = noise.fbm(u, v, 4.0, 6);
            let s = (((u + v) * 6.0 + turb * 6.0) * std::f32::consts::PI).sin();
            let t = (1.0 - s.abs()).powf(6.0);
            let grain = 0.06 * (noise.fbm(u, v, 32.0, 3) - 0.5);
            mix(base, vein, t).map(|c| c + grain)
        }
        TextureKind::Stripes { a, b, count } => {
            let s = (u * count as f32 * std::f32::consts::TAU).sin() * 0.5 + 0.5;
            let grain = 0.08 * (noise.fbm(u, v, 24.0, 4) - 0.5);
            mix(a, b, s).map(|c| c + grain)
        }
        TextureKind::Bricks { brick, mortar } => {
            // 4 courses and 4 bricks per course per texture tile, odd courses offset by half a brick.
            let rows = 8.0;
            let cols = 4.0;
            let row = (v * rows).floor();
            let shift = if row as i32 % 2 == 1 { 0.5 } else { 0.0 };
            let col = (u * cols + shift).floor();
            let fu = (u * cols + shift).fract();
            let fv = (v * rows).fract();
            let m = 0.06;
            let grain = noise.fbm(u, v, 48.0, 4) - 0.5;
            if fu < m || fv < m * 2.0 {
                return mortar.map(|c| c + 0.1 * grain);
            }
            let id = (row * 31.0 + col * 17.0).rem_euclid(97.0);
            let tint = noise.lattice(id as i32, row as i32) - 0.5;
            brick.map(|c| c * (1.0 + 0.35 * tint) + 0.12 * grain)
        }
        TextureKind::Gradient { a, b } => {
            let grain = 0.03 * (noise.fbm(u, v, 40.0, 3) - 0.5);
            mix(a, b, u).map(|c| c + grain)
        }
        TextureKind::Checker { a, b, count } => {
            let cx = (u * count as f32).floor() as i32;
            let cy = (v * count as f32).floor() as i32;
            if (cx + cy) % 2 == 0 {
                a
            } else {
                b
            }
        }
        TextureKind::LowTexture { color, amplitude } => {
            let g = noise.fbm(u, v, 8.0, 4) - 0.5;
            color.map(|c| c + amplitude * g)
        }
        TextureKind::Photo(_) => [0.5; 3],
    }
    .map(|c| c.clamp(0.0, 1.0))
}

/// Tileable value noise on a 256-periodic lattice with smooth interpolation.
struct ValueNoise {
    table: Vec<f32>,
}

const LATTICE: i32 = 256;

impl ValueNoise {
    fn new(rng: &mut Rng) -> Self {
        Self {
            table: (0..LATTICE * LATTICE)
                .map(|_| rng.uniform() as f32)
                .collect(),
        }
    }

    fn lattice(&self, x: i32, y: i32) -> f32 {
        self.table[(y.rem_euclid(LATTICE) * LATTICE + x.rem_euclid(LATTICE)) as usize]
    }

    /// Noise at (u, v) in [0, 1)^2 with `period` cells per texture (period divides 256, so the texture
    /// tiles seamlessly).
    fn at(&self, u: f32, v: f32, period: i32) -> f32 {
        let x = u * period as f32;
        let y = v * period as f32;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let s = |t: f32| t * t * (3.0 - 2.0 * t);
        let (sx, sy) = (s(fx), s(fy));
        let (xi, yi) = (x0 as i32, y0 as i32);
        let wrap = |i: i32| i.rem_euclid(period);
        let g = |a: i32, b: i32| self.lattice(wrap(a), wrap(b));
        let top = g(xi, yi) * (1.0 - sx) + g(xi + 1, yi) * sx;
        let bottom = g(xi, yi + 1) * (1.0 - sx) + g(xi + 1, yi + 1) * sx;
        top * (1.0 - sy) + bottom * sy
    }

    /// Fractal sum of `octaves` octaves starting at `frequency` cells per texture, normalised to [0, 1].
    fn fbm(&self, u: f32, v: f32, frequency: f32, octaves: u32) -> f32 {
        let mut sum = 0.0;
        let mut amp = 1.0;
        let mut norm = 0.0;
        let mut period = (frequency.round() as i32).clamp(1, LATTICE);
        for _ in 0..octaves {
            sum += amp * self.at(u, v, period);
            norm += amp;
            amp *= 0.5;
            period = (period * 2).min(LATTICE);
        }
        sum / norm
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_photo_decodes_and_has_a_full_pyramid() {
        for p in Photo::ALL {
            let t = Texture::generate(TextureKind::Photo(p), 0).unwrap();
            assert_eq!(t.size(), 256);
            assert_eq!(t.levels.len(), 9);
        }
    }

    #[test]
    fn mip_levels_average_and_far_samples_blur() {
        let t = Texture::generate(
            TextureKind::Checker {
                a: [0.0; 3],
                b: [1.0; 3],
                count: 64,
            },
            0,
        )
        .unwrap();
        // Seen from far away (many texels per sample) a fine checker is its mean, grey.
        let far = t.sample(0.3, 0.7, 64.0);
        assert!((far[0] - 0.5).abs() < 0.02, "{far:?}");
        // Up close it is black or white.
        let near = t.sample(1.0 / 128.0, 1.0 / 128.0, 0.5);
        assert!(near[0] < 0.05 || near[0] > 0.95, "{near:?}");
    }

    #[test]
    fn procedural_textures_are_deterministic_and_textured() {
        let kind = TextureKind::Noise {
            a: [0.1, 0.2, 0.3],
            b: [0.9, 0.8, 0.7],
            frequency: 8.0,
        };
        let a = Texture::generate(kind, 3).unwrap();
        let b = Texture::generate(kind, 3).unwrap();
        assert_eq!(a.levels[0].rgb, b.levels[0].rgb);
        let vals: Vec<f32> = a.levels[0].rgb.iter().map(|p| p[0]).collect();
        let mean = vals.iter().sum::<f32>() / vals.len() as f32;
        let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / vals.len() as f32;
        assert!(
            var.sqrt() > 0.03,
            "noise texture should vary: std {}",
            var.sqrt()
        );
    }
}
