//! Rotation averaging: every view's rotation from the relative rotations of verified pairs, the first
//! step of a global mapper (GLOMAP, Pan et al. ECCV 2024; here Chatterjee and Govindu's "Efficient and
//! robust large-scale rotation averaging", ICCV 2013). A maximum spanning tree of the view graph (by
//! weight, e.g. inliers) gives the start; iteratively reweighted least squares on the rotations' Lie
//! algebra then minimises the sum of a robust norm of every pair's residual rotation, so that wrong pairs
//! (repeated structures, doppelgangers) count little.
//!
//! Conventions: `R_i` is view i's `cam_from_world` rotation, a pair's `rotation` is `cam_j_from_cam_i =
//! R_j R_iᵀ`. The gauge is the first view's rotation, held at its start (the identity).
//!
//! Used by the global mapper ([`crate::global_mapper`]).

use std::collections::{BTreeMap, BinaryHeap};

use faer::Mat;
use nalgebra::{Rotation3, Vector3};

use crate::view_system;

/// The relative rotation of one pair.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RelativeRotation {
    /// First view (index).
    pub i: usize,
    /// Second view.
    pub j: usize,
    /// `cam_j_from_cam_i`.
    pub rotation: Rotation3<f64>,
    /// A second candidate where the pair alone cannot tell (a plane's twofold ambiguity, see
    /// [`crate::homography_pose`]): the loops of three pairs through it choose where they agree
    /// ([`resolve_by_loops`]); otherwise each step of the averaging takes the candidate nearer the current
    /// rotations.
    pub alternative: Option<Rotation3<f64>>,
    /// Confidence (e.g. the pair's inlier count) for the spanning tree (> 0).
    pub weight: f64,
}

impl RelativeRotation {
    /// Which candidate is nearer `R_j R_iᵀ` of `rotations` (0: `rotation`, 1: `alternative`) and the
    /// angle of its residual, radians.
    pub fn nearest(&self, rotations: &[Rotation3<f64>]) -> (usize, f64) {
        let residual =
            |r: &Rotation3<f64>| log(&(rotations[self.j].inverse() * r * rotations[self.i])).norm();
        let first = residual(&self.rotation);
        match self.alternative.map(|alt| residual(&alt)) {
            Some(second) if second < first => (1, second),
            _ => (0, first),
        }
    }

    fn candidate(&self, k: usize) -> Rotation3<f64> {
        match (k, self.alternative) {
            (1, Some(alt)) => alt,
            _ => self.rotation,
        }
    }

    /// The candidates as `cam_to_from_cam_from` for the pair's view `from`.
    fn seen_from(&self, from: usize) -> impl Iterator<Item = Rotation3<f64>> + '_ {
        std::iter::once(self.rotation)
            .chain(self.alternative)
            .map(move |r| if from == self.i { r } else { r.inverse() })
    }
}

/// Two pairs' rotations close a loop with a third when they compose to it within this angle, radians.
const LOOP_TOLERANCE_RAD: f64 = 0.05;

/// `pairs` with each ambiguous pair's candidate chosen where the triangles through it vote: a triangle
/// votes for a candidate when some candidates of its other two pairs compose to it (within
/// 0.05 rad, `LOOP_TOLERANCE_RAD`) and to no other. The winner becomes `rotation` with no `alternative`; a tie
/// (no triangle, or as many votes each) keeps both.
pub fn resolve_by_loops(num_views: usize, pairs: &[RelativeRotation]) -> Vec<RelativeRotation> {
    let mut edge: BTreeMap<(usize, usize), usize> = BTreeMap::new();
    let mut neighbours: Vec<Vec<usize>> = vec![Vec::new(); num_views];
    for (k, p) in pairs.iter().enumerate() {
        if p.i < num_views && p.j < num_views {
            edge.insert((p.i.min(p.j), p.i.max(p.j)), k);
            neighbours[p.i].push(p.j);
            neighbours[p.j].push(p.i);
        }
    }
    let between = |a: usize, b: usize| edge.get(&(a.min(b), a.max(b))).map(|&k| &pairs[k]);
    pairs
        .iter()
        .map(|p| {
            let Some(alt) = p.alternative else { return *p };
            let candidates = [p.rotation, alt];
            let mut votes = [0usize; 2];
            for &m in neighbours.get(p.i).into_iter().flatten() {
                let (Some(im), Some(mj)) = (between(p.i, m), between(m, p.j)) else {
                    continue;
                };
                // cam_j_from_cam_i through m, every combination of the two pairs' candidates.
                let loops: Vec<Rotation3<f64>> = mj
                    .seen_from(m)
                    .flat_map(|r_jm| im.seen_from(p.i).map(move |r_mi| r_jm * r_mi))
                    .collect();
                let closes = |c: &Rotation3<f64>| {
                    loops
                        .iter()
                        .any(|l| log(&(l.inverse() * c)).norm() < LOOP_TOLERANCE_RAD)
                };
                match (closes(&candidates[0]), closes(&candidates[1])) {
                    (true, false) => votes[0] += 1,
                    (false, true) => votes[1] += 1,
                    _ => {}
                }
            }
            match votes[0].cmp(&votes[1]) {
                std::cmp::Ordering::Greater => RelativeRotation {
                    alternative: None,
                    ..*p
                },
                std::cmp::Ordering::Less => RelativeRotation {
                    rotation: alt,
                    alternative: None,
                    ..*p
                },
                std::cmp::Ordering::Equal => *p,
            }
        })
        .collect()
}

/// Options of [`average_rotations`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RotationAveragingOptions {
    /// Reweighted least-squares iterations at most, the first half with the ℓ1 norm (default 50).
    pub max_iterations: usize,
    /// Stop when no view's rotation moves by more than this, radians (default 1e-7).
    pub tolerance_rad: f64,
    /// Residuals below this count quadratically, above it as their square root (the ℓ½ norm of
    /// Chatterjee and Govindu), radians (default 2° = 0.035).
    pub robust_threshold_rad: f64,
}

impl Default for RotationAveragingOptions {
    fn default() -> Self {
        Self {
            max_iterations: 50,
            tolerance_rad: 1e-7,
            robust_threshold_rad: 2f64.to_radians(),
        }
    }
}

/// The rotations of `num_views` views from `pairs` (ambiguous pairs first resolved by their loops,
/// [`resolve_by_loops`]); `None` when the view graph does not connect them all (the caller averages each
/// connected part on its own) or an index is out of range.
pub fn average_rotations(
    num_views: usize,
    pairs: &[RelativeRotation],
    options: &RotationAveragingOptions,
) -> Option<Vec<Rotation3<f64>>> {
    if pairs
        .iter()
        .any(|p| p.i >= num_views || p.j >= num_views || p.i == p.j)
    {
        return None;
    }
    let pairs = &resolve_by_loops(num_views, pairs);
    let mut rotations = spanning_tree_start(num_views, pairs)?;
    let mut solver = view_system::Solver::default();
    // First the ℓ1 norm, convex in the linearised problem and so little hurt by a tree through a wrong
    // pair; then the ℓ½ norm from there, which discounts wrong pairs further.
    for k in 0..options.max_iterations {
        let norm = if k < options.max_iterations / 2 {
            Norm::L1
        } else {
            Norm::LHalf
        };
        let step = irls_step(&mut solver, &rotations, pairs, norm, options)?;
        let mut largest: f64 = 0.0;
        for (r, w) in rotations.iter_mut().zip(&step) {
            // R_i ← R_i exp(ω_i): the correction in the world frame.
            *r *= Rotation3::new(*w);
            r.renormalize();
            largest = largest.max(w.norm());
        }
        if largest < options.tolerance_rad && norm == Norm::LHalf {
            break;
        }
    }
    Some(rotations)
}

/// The rotations along a maximum spanning tree (Prim's algorithm from view 0), each view's from its
/// tree parent's through the pair between them; a pair with two candidates counts a thousandth of its
/// weight, so that the tree goes through it only where no unambiguous pair connects.
fn spanning_tree_start(
    num_views: usize,
    pairs: &[RelativeRotation],
) -> Option<Vec<Rotation3<f64>>> {
    let mut adjacent: Vec<Vec<usize>> = vec![Vec::new(); num_views];
    for (k, p) in pairs.iter().enumerate() {
        adjacent[p.i].push(k);
        adjacent[p.j].push(k);
    }
    let mut rotations: Vec<Option<Rotation3<f64>>> = vec![None; num_views];
    if num_views == 0 {
        return Some(Vec::new());
    }
    rotations[0] = Some(Rotation3::identity());
    // (weight, pair, from): a max-heap on the weight (total order on finite weights).
    let mut heap: BinaryHeap<(Weight, usize, usize)> = BinaryHeap::new();
    let push = |heap: &mut BinaryHeap<(Weight, usize, usize)>, v: usize| {
        for &k in &adjacent[v] {
            let p = &pairs[k];
            let weight = if p.alternative.is_some() {
                1e-3 * p.weight
            } else {
                p.weight
            };
            heap.push((Weight(weight), k, v));
        }
    };
    push(&mut heap, 0);
    while let Some((_, k, from)) = heap.pop() {
        let p = &pairs[k];
        let to = if p.i == from { p.j } else { p.i };
        if rotations[to].is_some() {
            continue;
        }
        let r_from = rotations[from]?;
        // R_j = R_ij R_i, and R_i = R_ijᵀ R_j.
        rotations[to] = Some(if p.i == from {
            p.rotation * r_from
        } else {
            p.rotation.inverse() * r_from
        });
        push(&mut heap, to);
    }
    rotations.into_iter().collect()
}

/// The rotation's axis times its angle (zero for the identity, where `Rotation3::scaled_axis` is not
/// reliable).
fn log(r: &Rotation3<f64>) -> Vector3<f64> {
    nalgebra::UnitQuaternion::from_rotation_matrix(r).scaled_axis()
}

/// The robust norm of a reweighting step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Norm {
    /// The residual's length.
    L1,
    /// Its square below the threshold, its square root beyond.
    LHalf,
}

/// A weight ordered by `total_cmp`.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Weight(f64);

impl Eq for Weight {}

impl PartialOrd for Weight {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Weight {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

/// One reweighted least-squares step: the corrections ω (view 0's held at zero) that best explain every
/// pair's residual rotation `log(R_jᵀ R_ij R_i)` as `ω_j − ω_i` (to first order), each pair weighted by
/// the ℓ½ reweighting of its current residual.
fn irls_step(
    solver: &mut view_system::Solver,
    rotations: &[Rotation3<f64>],
    pairs: &[RelativeRotation],
    norm: Norm,
    options: &RotationAveragingOptions,
) -> Option<Vec<Vector3<f64>>> {
    let n = rotations.len();
    if n <= 1 {
        return Some(vec![Vector3::zeros(); n]);
    }
    // Unknowns: views 1..n, three each.
    let unknowns = 3 * (n - 1);
    let column = view_system::column;
    let mut entries = view_system::Entries::default();
    let mut rhs = Mat::<f64>::zeros(unknowns, 1);
    let threshold = options.robust_threshold_rad;
    for p in pairs {
        let (k, e) = p.nearest(rotations);
        let residual = log(&(rotations[p.j].inverse() * p.candidate(k) * rotations[p.i]));
        let weight = match norm {
            Norm::L1 => 1.0 / e.max(1e-4),
            Norm::LHalf if e <= threshold => 1.0,
            Norm::LHalf => (threshold / e).powf(1.5),
        };
        // Row block: ω_j − ω_i = residual.
        for (a, sa) in [(p.j, 1.0), (p.i, -1.0)] {
            let Some(ca) = column(a) else { continue };
            for k in 0..3 {
                rhs[(ca + k, 0)] += weight * sa * residual[k];
            }
            for (b, sb) in [(p.j, 1.0), (p.i, -1.0)] {
                let Some(cb) = column(b) else { continue };
                for k in 0..3 {
                    entries.add(ca + k, cb + k, weight * sa * sb);
                }
            }
        }
    }
    // A small damping keeps views that only weak pairs hold from a singular system.
    for c in 0..unknowns {
        entries.add(c, c, 1e-9);
    }
    solver.solve(n, entries, &rhs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use sfm_core::rng::Rng;

    fn random_rotation(rng: &mut Rng, scale: f64) -> Rotation3<f64> {
        Rotation3::new(Vector3::new(rng.normal(), rng.normal(), rng.normal()) * scale)
    }

    /// `count` views, each paired with ~8 others; relative rotations `noise_deg` off, a fraction
    /// `outliers` replaced by random rotations.
    fn graph(
        count: usize,
        noise_deg: f64,
        outliers: f64,
        seed: u64,
    ) -> (Vec<Rotation3<f64>>, Vec<RelativeRotation>) {
        let mut rng = Rng::new(seed);
        let truth: Vec<Rotation3<f64>> =
            (0..count).map(|_| random_rotation(&mut rng, 1.5)).collect();
        let mut pairs = Vec::new();
        for i in 0..count {
            for j in i + 1..count {
                // Neighbours in a ring plus random long links.
                let near = (j - i) <= 3 || (i + count - j) <= 3;
                if !(near || rng.uniform() < 0.08) {
                    continue;
                }
                let noise = random_rotation(&mut rng, noise_deg.to_radians() / 3f64.sqrt());
                let rotation = if rng.uniform() < outliers {
                    random_rotation(&mut rng, 2.0)
                } else {
                    noise * truth[j] * truth[i].inverse()
                };
                pairs.push(RelativeRotation {
                    i,
                    j,
                    rotation,
                    alternative: None,
                    weight: 100.0 + 50.0 * rng.uniform(),
                });
            }
        }
        (truth, pairs)
    }

    /// Errors of each view's rotation, in degrees, after the gauge (view 0) is matched.
    fn errors(truth: &[Rotation3<f64>], est: &[Rotation3<f64>]) -> Vec<f64> {
        let gauge = est[0].inverse() * truth[0];
        let mut e: Vec<f64> = truth
            .iter()
            .zip(est)
            .map(|(t, r)| log(&(t.inverse() * r * gauge)).norm().to_degrees())
            .collect();
        e.sort_by(f64::total_cmp);
        e
    }

    #[test]
    fn noisy_relative_rotations_with_outliers_average_to_the_truth() {
        let (truth, pairs) = graph(60, 1.0, 0.15, 3);
        let options = RotationAveragingOptions::default();
        let start = spanning_tree_start(truth.len(), &pairs).unwrap();
        let est = average_rotations(truth.len(), &pairs, &options).unwrap();
        let (e0, e) = (errors(&truth, &start), errors(&truth, &est));
        let median = |v: &[f64]| v[v.len() / 2];
        eprintln!(
            "median {:.3}° (tree {:.3}°), max {:.3}°",
            median(&e),
            median(&e0),
            e[e.len() - 1]
        );
        // 1° of noise on ~7 pairs per view, 15 % of the pairs wrong: measured 0.60° median, 1.27° at most
        // (the tree alone 2.2°).
        assert!(median(&e) < 0.7, "median {}", median(&e));
        assert!(e[e.len() - 1] < 2.0, "max {}", e[e.len() - 1]);
        assert!(
            median(&e) < 0.5 * median(&e0),
            "{} vs the tree's {}",
            median(&e),
            median(&e0)
        );
    }

    #[test]
    fn exact_rotations_are_recovered_and_a_disconnected_graph_is_refused() {
        let (truth, pairs) = graph(12, 0.0, 0.0, 5);
        let est =
            average_rotations(truth.len(), &pairs, &RotationAveragingOptions::default()).unwrap();
        assert!(
            errors(&truth, &est).iter().all(|&e| e < 1e-5),
            "{:?}",
            errors(&truth, &est)
        );
        let only_first: Vec<_> = pairs
            .iter()
            .copied()
            .filter(|p| p.i < 6 && p.j < 6)
            .collect();
        assert!(average_rotations(12, &only_first, &RotationAveragingOptions::default()).is_none());
        assert!(average_rotations(3, &pairs, &RotationAveragingOptions::default()).is_none());
    }

    #[test]
    fn loops_choose_between_two_candidates() {
        // Half of the pairs carry the truth only as their alternative, a wrong rotation first; a
        // tenth are plain outliers.
        let (truth, mut pairs) = graph(40, 0.5, 0.1, 9);
        let mut rng = Rng::new(10);
        let mut swapped = 0;
        for p in pairs.iter_mut() {
            if rng.uniform() < 0.5 {
                p.alternative = Some(p.rotation);
                p.rotation = random_rotation(&mut rng, 1.0) * p.rotation;
                swapped += 1;
            }
        }
        let resolved = resolve_by_loops(truth.len(), &pairs);
        let right = |r: &Rotation3<f64>, p: &RelativeRotation| {
            log(&(r.inverse() * truth[p.j] * truth[p.i].inverse())).norm() < 3f64.to_radians()
        };
        let decided: Vec<bool> = resolved
            .iter()
            .zip(&pairs)
            .filter(|(r, p)| p.alternative.is_some() && r.alternative.is_none())
            .map(|(r, _)| right(&r.rotation, r))
            .collect();
        let chosen_right = decided.iter().filter(|&&ok| ok).count();
        let chosen_wrong = decided.len() - chosen_right;
        let est =
            average_rotations(truth.len(), &pairs, &RotationAveragingOptions::default()).unwrap();
        let e = errors(&truth, &est);
        let median = e[e.len() / 2];
        eprintln!(
            "of {swapped}: {chosen_right} resolved to the truth by loops, {chosen_wrong} wrongly; \
             median {median:.3}°, max {:.3}°",
            e[e.len() - 1]
        );
        assert!(
            chosen_right * 10 >= swapped * 7 && chosen_wrong * 20 <= swapped,
            "{chosen_right} and {chosen_wrong} of {swapped}"
        );
        assert!(median < 0.5 && e[e.len() - 1] < 2.0, "{e:?}");
        // Without the alternatives the same wrong rotations are outliers, with the others at ~55 %.
        let plain: Vec<RelativeRotation> = pairs
            .iter()
            .map(|p| RelativeRotation {
                alternative: None,
                ..*p
            })
            .collect();
        let without = errors(
            &truth,
            &average_rotations(truth.len(), &plain, &RotationAveragingOptions::default()).unwrap(),
        );
        assert!(
            without[without.len() / 2] > 2.0 * median,
            "{} against {median}",
            without[without.len() / 2]
        );
    }
}
