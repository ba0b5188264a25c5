//! Hole filling of a depth map by push-pull interpolation (Gortler et al., "The Lumigraph", SIGGRAPH 1996,
//! §3.4): valid pixels are averaged down a pyramid of 2x2 blocks ("pull"), then every hole takes the value
//! bilinearly interpolated from the next coarser level ("push"). Works in inverse depth, so a hole between a near and a
//! far surface is not pulled towards the far one. The depth net's per-pixel hypotheses are centred on the
//! result, so it must be positive everywhere.

/// `depth` (`width x height`, row-major; ≤ 0 or non-finite = hole) with every hole filled. `None` when no
/// pixel is valid.
pub fn fill_holes(depth: &[f32], width: usize, height: usize) -> Option<Vec<f32>> {
    if depth.len() != width * height || width == 0 || height == 0 {
        return None;
    }
    // Level 0: inverse depth and weight 1 where valid.
    let mut levels: Vec<(Vec<f64>, Vec<f64>, usize, usize)> = Vec::new();
    let (inv, wt): (Vec<f64>, Vec<f64>) = depth
        .iter()
        .map(|&d| {
            if d > 0.0 && d.is_finite() {
                (1.0 / f64::from(d), 1.0)
            } else {
                (0.0, 0.0)
            }
        })
        .unzip();
    if wt.iter().all(|&w| w == 0.0) {
        return None;
    }
    levels.push((inv, wt, width, height));
    // Pull: weighted 2x2 means (values stored premultiplied by weight) until one pixel remains.
    loop {
        let (v, w, lw, lh) = levels.last()?;
        if *lw == 1 && *lh == 1 {
            break;
        }
        let (nw, nh) = (lw.div_ceil(2), lh.div_ceil(2));
        let mut nv = vec![0.0; nw * nh];
        let mut nwt = vec![0.0; nw * nh];
        for y in 0..*lh {
            for x in 0..*lw {
                let j = (y / 2) * nw + x / 2;
                nv[j] += v[y * lw + x];
                nwt[j] += w[y * lw + x];
            }
        }
        // Weights saturate at 1 so that a fully valid block counts like one valid pixel.
        for (a, b) in nv.iter_mut().zip(nwt.iter_mut()) {
            if *b > 1.0 {
                *a /= *b;
                *b = 1.0;
            }
        }
        levels.push((nv, nwt, nw, nh));
    }
    // Push: from the coarsest level down, blend each pixel with its parent by the missing weight.
    for l in (0..levels.len() - 1).rev() {
        let (upper, rest) = levels.split_at_mut(l + 1);
        let (pv, pw, pwidth, pheight) = &rest[0];
        // The parent level's means (filled levels have weight 1; the coarsest may have less).
        let mean = |x: usize, y: usize| {
            let j = y * pwidth + x;
            if pw[j] > 0.0 {
                pv[j] / pw[j]
            } else {
                0.0
            }
        };
        let (v, w, lw, lh) = &mut upper[l];
        for y in 0..*lh {
            // Bilinear in the parent grid: child centre (y + 0.5) / 2 − 0.5, clamped to the edges.
            let fy = ((y as f64 + 0.5) / 2.0 - 0.5).clamp(0.0, (*pheight - 1) as f64);
            let (y0, ty) = (fy.floor() as usize, fy.fract());
            let y1 = (y0 + 1).min(pheight - 1);
            for x in 0..*lw {
                let fx = ((x as f64 + 0.5) / 2.0 - 0.5).clamp(0.0, (*pwidth - 1) as f64);
                let (x0, tx) = (fx.floor() as usize, fx.fract());
                let x1 = (x0 + 1).min(pwidth - 1);
                let parent = (1.0 - ty) * ((1.0 - tx) * mean(x0, y0) + tx * mean(x1, y0))
                    + ty * ((1.0 - tx) * mean(x0, y1) + tx * mean(x1, y1));
                let i = y * *lw + x;
                let missing = 1.0 - w[i].min(1.0);
                v[i] += missing * parent;
                w[i] = w[i].min(1.0) + missing;
            }
        }
    }
    let (v, w, _, _) = &levels[0];
    Some(
        v.iter()
            .zip(w)
            .map(|(&a, &b)| (b / a.max(1e-12)) as f32)
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn valid_pixels_are_kept_and_holes_take_their_neighbours_depth() {
        let (w, h) = (37, 23);
        // A plane in inverse depth, with a hole of 10x8 pixels and a border column missing.
        let truth: Vec<f32> = (0..w * h)
            .map(|i| 1.0 / (0.5 + 0.004 * (i % w) as f32 + 0.002 * (i / w) as f32))
            .collect();
        let mut d = truth.clone();
        for y in 5..13 {
            for x in 12..22 {
                d[y * w + x] = 0.0;
            }
        }
        for y in 0..h {
            d[y * w + w - 1] = f32::NAN;
        }
        let f = fill_holes(&d, w, h).unwrap_or_else(|| panic!("no valid pixel"));
        for i in 0..w * h {
            if d[i] > 0.0 {
                assert_eq!(f[i], d[i]);
            } else {
                assert!(f[i] > 0.0 && f[i].is_finite());
                // Within 3 % of the true plane (push-pull is smooth, not linear).
                assert!(
                    (f[i] / truth[i] - 1.0).abs() < 0.03,
                    "{i}: {} vs {}",
                    f[i],
                    truth[i]
                );
            }
        }
    }

    #[test]
    fn an_empty_map_has_nothing_to_fill_from() {
        assert!(fill_holes(&[0.0; 12], 4, 3).is_none());
        assert!(fill_holes(&[1.0; 12], 4, 4).is_none());
        let one = fill_holes(&[0.0, 0.0, 2.0, 0.0], 2, 2).unwrap_or_else(|| panic!("one valid"));
        assert!(one.iter().all(|&x| (x - 2.0).abs() < 1e-6), "{one:?}");
    }
}
