//! Which image pairs to match: exhaustive; sequential (a window of neighbours plus quadratically spaced
//! long-range pairs, as COLMAP's sequential matcher's "quadratic overlap"); spatial (the nearest by GPS
//! position, as COLMAP's spatial matcher); and automatic — exhaustive for
//! small sets, otherwise the top-k most similar images by a VLAD global descriptor (Jégou et al., CVPR 2010)
//! over a small k-means vocabulary of the set's own descriptors.

use std::collections::BTreeSet;

use rayon::prelude::*;
use sfm_core::rng::Rng;
use sfm_core::{Descriptors, ViewId};

/// Every unordered pair, `(a, b)` with `a` before `b` in `ids`.
pub fn exhaustive_pairs(ids: &[ViewId]) -> Vec<(ViewId, ViewId)> {
    let mut out = Vec::with_capacity(ids.len() * ids.len().saturating_sub(1) / 2);
    for (i, &a) in ids.iter().enumerate() {
        for &b in &ids[i + 1..] {
            out.push((a, b));
        }
    }
    out
}

/// Pairs for an ordered sequence (video frames): each image with the next `window`, and with the images
/// `window * 2^k` ahead (k = 1, 2, ...) for loop closure over longer ranges.
pub fn sequential_pairs(ids: &[ViewId], window: usize) -> Vec<(ViewId, ViewId)> {
    let window = window.max(1);
    let mut set = BTreeSet::new();
    for i in 0..ids.len() {
        for j in i + 1..(i + 1 + window).min(ids.len()) {
            set.insert((i, j));
        }
        let mut step = window * 2;
        while i + step < ids.len() {
            set.insert((i, i + step));
            step *= 2;
        }
    }
    set.into_iter().map(|(i, j)| (ids[i], ids[j])).collect()
}

/// Pairs by position (COLMAP's spatial matcher, for photos with GPS): each image with its `k` nearest by
/// distance between `positions` (metres; give z = 0 to ignore altitude, as COLMAP does by default).
pub fn spatial_pairs(ids: &[ViewId], positions: &[[f64; 3]], k: usize) -> Vec<(ViewId, ViewId)> {
    if ids.len() != positions.len() {
        return Vec::new();
    }
    let mut set = BTreeSet::new();
    for (i, p) in positions.iter().enumerate() {
        let mut by_distance: Vec<(f64, usize)> = positions
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(j, q)| ((0..3).map(|c| (p[c] - q[c]).powi(2)).sum::<f64>(), j))
            .collect();
        by_distance.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for &(_, j) in by_distance.iter().take(k) {
            set.insert((i.min(j), i.max(j)));
        }
    }
    set.into_iter().map(|(i, j)| (ids[i], ids[j])).collect()
}

/// How [`automatic_pairs`] chooses the pairs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PairSelection {
    /// Exhaustive up to [`AutomaticPairsOptions::exhaustive_up_to`] images, retrieval beyond (default).
    #[default]
    Automatic,
    /// Every pair, whatever the number of images.
    Exhaustive,
    /// [`sequential_pairs`] in the images' order (video frames), with
    /// [`AutomaticPairsOptions::sequential_window`].
    Sequential,
    /// The VLAD retrieval's top-k whatever the number of images.
    Retrieval,
}

/// Options of [`automatic_pairs`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AutomaticPairsOptions {
    /// How the pairs are chosen (default [`PairSelection::Automatic`]).
    pub selection: PairSelection,
    /// Neighbours matched on each side in [`PairSelection::Sequential`] (default 10, COLMAP's overlap).
    pub sequential_window: usize,
    /// Sets of at most this many images are matched exhaustively (default 40).
    pub exhaustive_up_to: usize,
    /// Candidates kept per image otherwise (default 20).
    pub top_k: usize,
    /// Visual words of the VLAD vocabulary (default 16).
    pub vocabulary_size: usize,
    /// Descriptors sampled to train the vocabulary (default 20 000).
    pub training_samples: usize,
    /// Seed of the sampling and k-means initialisation (default 0).
    pub seed: u64,
}

impl Default for AutomaticPairsOptions {
    fn default() -> Self {
        Self {
            selection: PairSelection::Automatic,
            sequential_window: 10,
            exhaustive_up_to: 40,
            top_k: 20,
            vocabulary_size: 16,
            training_samples: 20_000,
            seed: 0,
        }
    }
}

/// The pairs `options.selection` asks for. Automatic: exhaustive for small sets; otherwise each image with
/// its `top_k` most similar images by VLAD descriptor. `descriptors[i]` belongs to `ids[i]`.
pub fn automatic_pairs(
    ids: &[ViewId],
    descriptors: &[&Descriptors],
    options: &AutomaticPairsOptions,
) -> Vec<(ViewId, ViewId)> {
    match options.selection {
        PairSelection::Exhaustive => return exhaustive_pairs(ids),
        PairSelection::Sequential => return sequential_pairs(ids, options.sequential_window),
        PairSelection::Automatic if ids.len() <= options.exhaustive_up_to => {
            return exhaustive_pairs(ids)
        }
        PairSelection::Automatic | PairSelection::Retrieval => {}
    }
    if ids.len() != descriptors.len() || ids.len() < 2 {
        return exhaustive_pairs(ids);
    }
    let globals = vlad_descriptors(descriptors, options);
    let mut set = BTreeSet::new();
    for i in 0..ids.len() {
        let mut sims: Vec<(f32, usize)> = (0..ids.len())
            .filter(|&j| j != i)
            .map(|j| (dot(&globals[i], &globals[j]), j))
            .collect();
        sims.sort_by(|a, b| b.0.total_cmp(&a.0));
        for &(_, j) in sims.iter().take(options.top_k) {
            set.insert((i.min(j), i.max(j)));
        }
    }
    set.into_iter().map(|(i, j)| (ids[i], ids[j])).collect()
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn unit_rows(d: &Descriptors) -> Vec<Vec<f32>> {
    (0..d.len())
        .map(|i| {
            let r = d.row(i);
            let n = r
                .iter()
                .map(|&v| f32::from(v).powi(2))
                .sum::<f32>()
                .sqrt()
                .max(1e-6);
            r.iter().map(|&v| f32::from(v) / n).collect()
        })
        .collect()
}

fn nearest(centers: &[Vec<f32>], x: &[f32]) -> usize {
    let mut best = (f32::NEG_INFINITY, 0);
    for (c, center) in centers.iter().enumerate() {
        let s = dot(center, x);
        if s > best.0 {
            best = (s, c);
        }
    }
    best.1
}

/// VLAD vectors (signed square root, intra-normalised, L2-normalised) over a k-means vocabulary trained
/// on a sample of all descriptors.
pub fn vlad_descriptors(
    descriptors: &[&Descriptors],
    options: &AutomaticPairsOptions,
) -> Vec<Vec<f32>> {
    let mut rng = Rng::new(options.seed);
    let dim = descriptors
        .iter()
        .map(|d| d.dim)
        .find(|&d| d > 0)
        .unwrap_or(128);
    let total: usize = descriptors.iter().map(|d| d.len()).sum();
    let per_image = (options.training_samples / descriptors.len().max(1)).max(1);
    let mut sample: Vec<Vec<f32>> = Vec::new();
    for d in descriptors {
        let rows = unit_rows(d);
        for i in rng.sample_indices(rows.len(), per_image) {
            sample.push(rows[i].clone());
        }
    }
    let k = options.vocabulary_size.max(1).min(sample.len().max(1));
    if total == 0 || sample.is_empty() {
        return vec![vec![0.0; k * dim]; descriptors.len()];
    }
    let mut centers: Vec<Vec<f32>> = rng
        .sample_indices(sample.len(), k)
        .into_iter()
        .map(|i| sample[i].clone())
        .collect();
    for _ in 0..10 {
        let assign: Vec<usize> = sample.par_iter().map(|x| nearest(&centers, x)).collect();
        let mut sums = vec![vec![0.0f32; dim]; k];
        let mut counts = vec![0usize; k];
        for (x, &c) in sample.iter().zip(&assign) {
            counts[c] += 1;
            sums[c].iter_mut().zip(x).for_each(|(s, v)| *s += v);
        }
        for c in 0..k {
            if counts[c] > 0 {
                let n = sums[c].iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-6);
                centers[c] = sums[c].iter().map(|v| v / n).collect();
            }
        }
    }
    descriptors
        .par_iter()
        .map(|d| {
            let mut v = vec![0.0f32; k * dim];
            for x in unit_rows(d) {
                let c = nearest(&centers, &x);
                for (t, (xv, cv)) in x.iter().zip(&centers[c]).enumerate() {
                    v[c * dim + t] += xv - cv;
                }
            }
            v.iter_mut().for_each(|x| *x = x.signum() * x.abs().sqrt());
            for chunk in v.chunks_mut(dim) {
                let n = chunk.iter().map(|x| x * x).sum::<f32>().sqrt();
                if n > 0.0 {
                    chunk.iter_mut().for_each(|x| *x /= n);
                }
            }
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            if n > 0.0 {
                v.iter_mut().for_each(|x| *x /= n);
            }
            v
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spatial_pairs_join_each_image_to_its_nearest() {
        // Ten cameras 10 m apart on a line: with k = 2, each with the two closest (its neighbours; the
        // ends their neighbour and the next): the 9 neighbouring pairs and 2 more.
        let ids: Vec<ViewId> = (1..=10).collect();
        let positions: Vec<[f64; 3]> = (0..10).map(|i| [10.0 * f64::from(i), 0.0, 0.0]).collect();
        let pairs = spatial_pairs(&ids, &positions, 2);
        assert_eq!(pairs.len(), 11);
        assert!(pairs.iter().all(|&(a, b)| a < b && b - a <= 2), "{pairs:?}");
        assert!(pairs.contains(&(1, 3)) && pairs.contains(&(8, 10)) && !pairs.contains(&(4, 6)));
        assert!(spatial_pairs(&ids, &positions[..3], 2).is_empty());
    }

    #[test]
    fn exhaustive_and_sequential_counts() {
        let ids: Vec<ViewId> = (1..=10).collect();
        assert_eq!(exhaustive_pairs(&ids).len(), 45);
        let s = sequential_pairs(&ids, 2);
        // 9 + 8 neighbours, plus long-range steps of 4 and 8.
        assert!(
            s.contains(&(1, 2))
                && s.contains(&(1, 3))
                && s.contains(&(1, 5))
                && s.contains(&(1, 9))
        );
        assert!(!s.contains(&(1, 4)));
        assert_eq!(s.len(), 9 + 8 + 6 + 2);
    }

    #[test]
    fn automatic_pairs_link_images_of_the_same_place() {
        // Two "places": images of place A share descriptors with each other, not with place B.
        let mut rng = Rng::new(4);
        let place = |rng: &mut Rng| -> Vec<u8> {
            (0..400 * 128)
                .map(|_| {
                    if rng.uniform() < 0.2 {
                        rng.below(256) as u8
                    } else {
                        0
                    }
                })
                .collect()
        };
        let (pa, pb) = (place(&mut rng), place(&mut rng));
        let mut descs = Vec::new();
        for i in 0..12 {
            let base = if i % 2 == 0 { &pa } else { &pb };
            let data: Vec<u8> = base
                .iter()
                .map(|&v| v.saturating_add(rng.below(20) as u8))
                .collect();
            descs.push(Descriptors::new(128, data).unwrap());
        }
        let ids: Vec<ViewId> = (1..=12).collect();
        let refs: Vec<&Descriptors> = descs.iter().collect();
        let o = AutomaticPairsOptions {
            exhaustive_up_to: 4,
            top_k: 5,
            ..Default::default()
        };
        let pairs = automatic_pairs(&ids, &refs, &o);
        let same = pairs.iter().filter(|(a, b)| a % 2 == b % 2).count();
        assert_eq!(same, pairs.len(), "{pairs:?}");
        assert_eq!(pairs.len(), 2 * 15);
        assert_eq!(automatic_pairs(&ids[..4], &refs[..4], &o).len(), 6);
        // The selection modes: exhaustive and sequential whatever the count, retrieval below it.
        let with = |selection| AutomaticPairsOptions {
            selection,
            sequential_window: 2,
            ..o
        };
        assert_eq!(
            automatic_pairs(&ids, &refs, &with(PairSelection::Exhaustive)).len(),
            66
        );
        assert_eq!(
            automatic_pairs(&ids, &refs, &with(PairSelection::Sequential)),
            sequential_pairs(&ids, 2)
        );
        let one = AutomaticPairsOptions {
            top_k: 1,
            ..with(PairSelection::Retrieval)
        };
        let retrieved = automatic_pairs(&ids[..4], &refs[..4], &one);
        assert!(
            retrieved.iter().all(|(a, b)| a % 2 == b % 2),
            "{retrieved:?}"
        );
        assert_eq!(retrieved.len(), 2);
    }
}
