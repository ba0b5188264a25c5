//! Separable box sums over a (2r+1)^2 window, the building block of windowed ZNCC
//! (integral-image style running sums, so the cost is independent of the window size).

/// In-place box *mean* over a (2r+1) x (2r+1) window of a `w` x `h` row-major plane; windows are clipped
/// at the border and the mean is over the pixels inside. `scratch` must hold `w * h` values.
pub fn box_mean(data: &mut [f32], w: usize, h: usize, r: usize, scratch: &mut [f32]) {
    if w == 0 || h == 0 {
        return;
    }
    // Horizontal running sums into scratch.
    for y in 0..h {
        let row = &data[y * w..(y + 1) * w];
        let out = &mut scratch[y * w..(y + 1) * w];
        let mut acc = 0.0f32;
        for v in row.iter().take(r.min(w - 1) + 1) {
            acc += v;
        }
        for x in 0..w {
            let lo = x.saturating_sub(r);
            let hi = (x + r).min(w - 1);
            out[x] = acc / (hi - lo + 1) as f32;
            if x + r + 1 < w {
                acc += row[x + r + 1];
            }
            if x >= r {
                acc -= row[x - r];
            }
        }
    }
    // Vertical running sums back into data, a whole row of accumulators at a time.
    let mut acc = vec![0.0f32; w];
    for y in 0..=r.min(h - 1) {
        for x in 0..w {
            acc[x] += scratch[y * w + x];
        }
    }
    for y in 0..h {
        let lo = y.saturating_sub(r);
        let hi = (y + r).min(h - 1);
        let n = (hi - lo + 1) as f32;
        for x in 0..w {
            data[y * w + x] = acc[x] / n;
        }
        if y + r + 1 < h {
            let add = (y + r + 1) * w;
            for x in 0..w {
                acc[x] += scratch[add + x];
            }
        }
        if y >= r {
            let sub = (y - r) * w;
            for x in 0..w {
                acc[x] -= scratch[sub + x];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_a_direct_window_mean() {
        let (w, h, r) = (13usize, 9usize, 2usize);
        let src: Vec<f32> = (0..w * h).map(|i| ((i * 37) % 11) as f32 * 0.1).collect();
        let mut d = src.clone();
        let mut s = vec![0.0; w * h];
        box_mean(&mut d, w, h, r, &mut s);
        for y in 0..h {
            for x in 0..w {
                let (mut sum, mut n) = (0.0, 0);
                for yy in y.saturating_sub(r)..=(y + r).min(h - 1) {
                    for xx in x.saturating_sub(r)..=(x + r).min(w - 1) {
                        sum += src[yy * w + xx];
                        n += 1;
                    }
                }
                assert!((d[y * w + x] - sum / n as f32).abs() < 1e-5, "({x},{y})");
            }
        }
    }
}
