//! Gaussian scale space and difference-of-Gaussians for SIFT (Lowe, "Distinctive image features from
//! scale-invariant keypoints", IJCV 2004, §3). Separable Gaussian blur written as row-wise multiply-adds so
//! the compiler vectorises it, parallel over rows.
//!
//! Sample convention: sample `i` of octave `o` covers original-image position `(i + 0.5) * 2^o` (COLMAP's
//! pixel centres at +0.5). Up-sampling interpolates at exactly those positions; down-sampling averages 2x2
//! blocks, which keeps the convention (at the cost of a 1 % larger blur).

use rayon::prelude::*;

/// A single-channel f32 image.
#[derive(Clone, Debug)]
pub struct Plane {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// Row-major values.
    pub data: Vec<f32>,
}

impl Plane {
    /// A zero image.
    pub fn zeros(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0.0; width * height],
        }
    }

    /// Value at (x, y).
    #[inline]
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Twice the size, interpolated at the sample centres (see the module docs).
    pub fn upsampled(&self) -> Plane {
        let (w, h) = (self.width * 2, self.height * 2);
        let mut out = Plane::zeros(w, h);
        let (sw, sh) = (self.width as f32, self.height as f32);
        out.data.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let fy = (y as f32 * 0.5 - 0.25).clamp(0.0, sh - 1.0);
            let y0 = (fy as usize).min(self.height.saturating_sub(2));
            let y1 = (y0 + 1).min(self.height - 1);
            let ty = fy - y0 as f32;
            for (x, v) in row.iter_mut().enumerate() {
                let fx = (x as f32 * 0.5 - 0.25).clamp(0.0, sw - 1.0);
                let x0 = (fx as usize).min(self.width.saturating_sub(2));
                let x1 = (x0 + 1).min(self.width - 1);
                let tx = fx - x0 as f32;
                let top = self.at(x0, y0) * (1.0 - tx) + self.at(x1, y0) * tx;
                let bottom = self.at(x0, y1) * (1.0 - tx) + self.at(x1, y1) * tx;
                *v = top * (1.0 - ty) + bottom * ty;
            }
        });
        out
    }

    /// Half the size by 2x2 averaging.
    pub fn downsampled(&self) -> Plane {
        let (w, h) = (self.width / 2, self.height / 2);
        let mut out = Plane::zeros(w, h);
        out.data
            .par_chunks_mut(w.max(1))
            .enumerate()
            .for_each(|(y, row)| {
                let r0 = &self.data[2 * y * self.width..];
                let r1 = &self.data[(2 * y + 1) * self.width..];
                for (x, v) in row.iter_mut().enumerate() {
                    *v = 0.25 * (r0[2 * x] + r0[2 * x + 1] + r1[2 * x] + r1[2 * x + 1]);
                }
            });
        out
    }

    /// Gaussian blur with standard deviation `sigma` (samples), borders replicated.
    pub fn blurred(&self, sigma: f32) -> Plane {
        if sigma <= 0.0 {
            return self.clone();
        }
        let kernel = gaussian_kernel(sigma);
        let r = kernel.len() / 2;
        let (w, h) = (self.width, self.height);
        // Horizontal pass into `tmp`, a few rows per task so one padded row buffer serves them all.
        let mut tmp = Plane::zeros(w, h);
        let rows_per_task = (16_384 / w).clamp(1, 64);
        tmp.data
            .par_chunks_mut(w * rows_per_task)
            .enumerate()
            .for_each(|(c, rows)| {
                let mut padded = vec![0.0f32; w + 2 * r];
                for (i, out) in rows.chunks_exact_mut(w).enumerate() {
                    let y = c * rows_per_task + i;
                    let src = &self.data[y * w..(y + 1) * w];
                    padded[..r].fill(src[0]);
                    padded[r..r + w].copy_from_slice(src);
                    padded[r + w..].fill(src[w - 1]);
                    // Symmetric kernel: k[r] p[x] + sum_t k[t] (p[x - r + t] + p[x + r - t]), half the
                    // multiplies. Equal-length slices indexed by one counter, so the loops vectorise.
                    scale_into(out, &padded[r..r + w], kernel[r]);
                    for (t, &k) in kernel[..r].iter().enumerate() {
                        add_pair_scaled(
                            out,
                            &padded[t..t + w],
                            &padded[2 * r - t..2 * r - t + w],
                            k,
                        );
                    }
                }
            });
        // Vertical pass: each output row is a weighted sum of input rows.
        let mut out = Plane::zeros(w, h);
        let source_row = |t: usize, y: usize| {
            let sy = (y + t).saturating_sub(r).min(h - 1);
            &tmp.data[sy * w..(sy + 1) * w]
        };
        out.data.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            scale_into(row, source_row(r, y), kernel[r]);
            for (t, &k) in kernel[..r].iter().enumerate() {
                add_pair_scaled(row, source_row(t, y), source_row(2 * r - t, y), k);
            }
        });
        out
    }
}

/// `out = k * a` (equal lengths).
#[inline]
fn scale_into(out: &mut [f32], a: &[f32], k: f32) {
    let n = out.len();
    let a = &a[..n];
    for x in 0..n {
        out[x] = k * a[x];
    }
}

/// `out += k * (a + b)` (equal lengths).
#[inline]
fn add_pair_scaled(out: &mut [f32], a: &[f32], b: &[f32], k: f32) {
    let n = out.len();
    let (a, b) = (&a[..n], &b[..n]);
    for x in 0..n {
        out[x] += k * (a[x] + b[x]);
    }
}

/// Normalised Gaussian kernel of radius `ceil(4 sigma)`.
pub fn gaussian_kernel(sigma: f32) -> Vec<f32> {
    let r = (4.0 * sigma).ceil().max(1.0) as usize;
    let mut k: Vec<f32> = (0..=2 * r)
        .map(|i| {
            let d = i as f32 - r as f32;
            (-d * d / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let s: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    k
}

/// One octave: `layers + 3` Gaussian images and `layers + 2` DoG images.
#[derive(Clone, Debug)]
pub struct Octave {
    /// Octave index (-1 = up-sampled).
    pub index: i32,
    /// Gaussian images; image i has blur `sigma0 * 2^(i / layers)` in this octave's samples.
    pub gaussians: Vec<Plane>,
    /// Differences of consecutive Gaussians.
    pub dogs: Vec<Plane>,
    /// Gradient magnitude of each Gaussian image (empty planes where not computed).
    pub grad_mag: Vec<Plane>,
    /// Gradient orientation (radians, `atan2(dy, dx)` in image axes) of each Gaussian image.
    pub grad_ori: Vec<Plane>,
}

impl Octave {
    /// Computes gradient magnitude and orientation (central differences; zero on the border) of the Gaussian
    /// images `layers`.
    pub fn compute_gradients(&mut self, layers: std::ops::RangeInclusive<usize>) {
        let n = self.gaussians.len();
        self.grad_mag = vec![Plane::zeros(0, 0); n];
        self.grad_ori = vec![Plane::zeros(0, 0); n];
        for l in layers.filter(|&l| l < n) {
            let g = &self.gaussians[l];
            let (w, h) = (g.width, g.height);
            let mut mag = Plane::zeros(w, h);
            let mut ori = Plane::zeros(w, h);
            mag.data
                .par_chunks_mut(w)
                .zip(ori.data.par_chunks_mut(w))
                .enumerate()
                .for_each(|(y, (m, o))| {
                    if y == 0 || y + 1 >= h || w < 3 {
                        return;
                    }
                    let (up, row, down) = (
                        &g.data[(y - 1) * w..y * w],
                        &g.data[y * w..(y + 1) * w],
                        &g.data[(y + 1) * w..(y + 2) * w],
                    );
                    // Samples 1..w-1 as equal-length slices, so the loop vectorises.
                    let n = w - 2;
                    let (left, right) = (&row[..n], &row[2..n + 2]);
                    let (up, down) = (&up[1..n + 1], &down[1..n + 1]);
                    let (m, o) = (&mut m[1..n + 1], &mut o[1..n + 1]);
                    for x in 0..n {
                        let dx = right[x] - left[x];
                        let dy = down[x] - up[x];
                        m[x] = (dx * dx + dy * dy).sqrt();
                        o[x] = fast_atan2(dy, dx);
                    }
                });
            self.grad_mag[l] = mag;
            self.grad_ori[l] = ori;
        }
    }
}

/// `atan2(y, x)` to within 3e-4 rad (0.02 degrees), branch-free so loops over it vectorise.
#[inline]
pub fn fast_atan2(y: f32, x: f32) -> f32 {
    let (ax, ay) = (x.abs(), y.abs());
    let mx = ax.max(ay);
    let mn = ax.min(ay);
    let a = if mx > 0.0 { mn / mx } else { 0.0 };
    let s = a * a;
    // Minimax polynomial for atan on [0, 1].
    let mut r = ((-0.046_496_475 * s + 0.159_314_22) * s - 0.327_622_76) * s * a + a;
    r = if ay > ax {
        std::f32::consts::FRAC_PI_2 - r
    } else {
        r
    };
    r = if x < 0.0 { std::f32::consts::PI - r } else { r };
    if y < 0.0 {
        -r
    } else {
        r
    }
}

/// Builds the Gaussian/DoG pyramid of a grey image in [0, 1].
///
/// `first_octave` is -1 (image up-sampled 2x first, Lowe's choice) or 0; octaves continue while the smaller
/// side is at least `min_size` samples (and at most `max_octaves`).
pub fn build_pyramid(
    image: &Plane,
    first_octave: i32,
    layers: usize,
    sigma0: f32,
    assumed_blur: f32,
    max_octaves: usize,
    min_size: usize,
) -> Vec<Octave> {
    let (start, start_blur) = if first_octave < 0 {
        (image.upsampled(), 2.0 * assumed_blur)
    } else {
        (image.clone(), assumed_blur)
    };
    let layers = layers.max(1);
    let k = 2f32.powf(1.0 / layers as f32);
    let mut octaves = Vec::new();
    let mut index = first_octave.min(0);
    let mut base = start.blurred((sigma0 * sigma0 - start_blur * start_blur).max(0.01).sqrt());
    while octaves.len() < max_octaves && base.width.min(base.height) >= min_size {
        let mut gaussians = Vec::with_capacity(layers + 3);
        gaussians.push(base);
        for i in 1..layers + 3 {
            let prev = sigma0 * k.powi(i as i32 - 1);
            let total = prev * k;
            let inc = (total * total - prev * prev).sqrt();
            let next = gaussians[i - 1].blurred(inc);
            gaussians.push(next);
        }
        let dogs = gaussians
            .windows(2)
            .map(|g| {
                let mut d = Plane::zeros(g[0].width, g[0].height);
                d.data
                    .par_chunks_mut(4096)
                    .zip(g[1].data.par_chunks(4096).zip(g[0].data.par_chunks(4096)))
                    .for_each(|(d, (a, b))| {
                        for ((d, a), b) in d.iter_mut().zip(a).zip(b) {
                            *d = a - b;
                        }
                    });
                d
            })
            .collect();
        base = gaussians[layers].downsampled();
        octaves.push(Octave {
            index,
            gaussians,
            dogs,
            grad_mag: Vec::new(),
            grad_ori: Vec::new(),
        });
        index += 1;
    }
    octaves
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blur_preserves_mean_and_matches_variance() {
        // A delta blurred by sigma has second moment sigma^2.
        let mut p = Plane::zeros(41, 41);
        p.data[20 * 41 + 20] = 1.0;
        let b = p.blurred(2.5);
        let sum: f32 = b.data.iter().sum();
        assert!((sum - 1.0).abs() < 1e-4);
        let var: f32 = (0..41)
            .map(|x| b.at(x, 20) * (x as f32 - 20.0).powi(2))
            .sum::<f32>()
            / (0..41).map(|x| b.at(x, 20)).sum::<f32>();
        assert!((var.sqrt() - 2.5).abs() < 0.05, "{}", var.sqrt());
    }

    #[test]
    fn fast_atan2_is_accurate() {
        for i in 0..1000 {
            let t = i as f32 * 0.0063 - std::f32::consts::PI;
            let (y, x) = (t.sin() * 2.5, t.cos() * 2.5);
            let e = (fast_atan2(y, x) - y.atan2(x)).abs();
            assert!(e < 3e-4, "{t}: {e}");
        }
        assert_eq!(fast_atan2(0.0, 0.0), 0.0);
    }

    #[test]
    fn up_and_down_sampling_keep_sample_centres() {
        // A linear ramp in original coordinates stays the same ramp after up- and down-sampling.
        let mut p = Plane::zeros(16, 8);
        for y in 0..8 {
            for x in 0..16 {
                p.data[y * 16 + x] = x as f32 + 0.5;
            }
        }
        let up = p.upsampled();
        // Up-sampled sample 10 sits at original position 10.5 / 2 = 5.25.
        assert!((up.at(10, 4) - 5.25).abs() < 1e-5);
        let down = p.downsampled();
        // Down-sampled sample 3 sits at original position 3.5 * 2 = 7.
        assert!((down.at(3, 1) - 7.0).abs() < 1e-5);
    }
}
