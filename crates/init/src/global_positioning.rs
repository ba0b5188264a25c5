//! Global positioning: every camera centre and every point at once from the rays of the tracks, the
//! cameras' rotations known (GLOMAP, Pan et al. ECCV 2024, §3.3). Each observation says its point lies
//! along the ray from its camera's centre, `X_p = c_i + d u_ip` with `d ≥ 1`; that is the
//! least-unsquared-deviations problem of [`crate::translation_averaging`] over the graph of cameras and
//! points, so it is solved there. Unlike directions between cameras, the rays carry the scale from pair
//! to pair through every point seen three times or more: a chain of views, where each pair has only its
//! neighbours, is placed; and a wrong pair's direction never enters.

use nalgebra::Vector3;

use crate::translation_averaging::{average_translations, PairDirection};

/// One observation's ray.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackRay {
    /// The camera (index).
    pub view: usize,
    /// The point (index).
    pub point: usize,
    /// Unit direction from the camera's centre to the point, world frame (`R_iᵀ x̂` for the normalised
    /// keypoint `x̂`).
    pub direction: Vector3<f64>,
}

/// Camera centres and points in one frame, up to one scale (the first camera at the origin).
#[derive(Clone, Debug, PartialEq)]
pub struct Positions {
    /// Each camera's centre.
    pub centres: Vec<Vector3<f64>>,
    /// Each point.
    pub points: Vec<Vector3<f64>>,
}

/// The positions of `num_views` cameras and `num_points` points; `None` when the rays do not connect
/// every camera and point, or an index is out of range.
pub fn position_globally(
    num_views: usize,
    num_points: usize,
    rays: &[TrackRay],
) -> Option<Positions> {
    if rays
        .iter()
        .any(|r| r.view >= num_views || r.point >= num_points)
    {
        return None;
    }
    let edges: Vec<PairDirection> = rays
        .iter()
        .map(|r| PairDirection {
            i: r.view,
            j: num_views + r.point,
            direction: r.direction,
        })
        .collect();
    let mut centres = average_translations(num_views + num_points, &edges)?;
    let points = centres.split_off(num_views);
    Some(Positions { centres, points })
}

#[cfg(test)]
mod tests {
    use super::*;
    use sfm_core::rng::Rng;

    /// A chain of `n` cameras along x, each point seen by three consecutive cameras: the pairs between
    /// cameras form a path (no loop fixes the ratio of two baselines), the rays do.
    fn chain(n: usize, seed: u64) -> (Vec<Vector3<f64>>, Vec<TrackRay>, Vec<PairDirection>) {
        let mut rng = Rng::new(seed);
        // Uneven spacing, so that equal baselines would be wrong.
        let mut x = 0.0;
        let centres: Vec<Vector3<f64>> = (0..n)
            .map(|_| {
                x += rng.range(0.5, 2.0);
                Vector3::new(x, 0.1 * rng.normal(), 0.1 * rng.normal())
            })
            .collect();
        let mut rays = Vec::new();
        let mut point = 0;
        for first in 0..n - 2 {
            for _ in 0..15 {
                let p = (centres[first] + centres[first + 2]) / 2.0
                    + Vector3::new(rng.normal(), rng.normal(), 4.0 + rng.normal());
                for (v, centre) in centres.iter().enumerate().skip(first).take(3) {
                    let noise = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 2e-3;
                    rays.push(TrackRay {
                        view: v,
                        point,
                        direction: ((p - centre).normalize() + noise).normalize(),
                    });
                }
                point += 1;
            }
        }
        let pairs = (0..n - 1)
            .map(|i| PairDirection {
                i,
                j: i + 1,
                direction: (centres[i + 1] - centres[i]).normalize(),
            })
            .collect();
        (centres, rays, pairs)
    }

    /// Relative errors of the centres after the best scale (the first at the origin in both).
    fn errors(truth: &[Vector3<f64>], est: &[Vector3<f64>]) -> Vec<f64> {
        let rel: Vec<Vector3<f64>> = truth.iter().map(|c| c - truth[0]).collect();
        let scale = est.iter().zip(&rel).map(|(e, t)| e.dot(t)).sum::<f64>()
            / est.iter().map(|e| e.norm_squared()).sum::<f64>();
        let spread = rel.iter().map(|c| c.norm()).fold(0.0, f64::max);
        est.iter()
            .zip(&rel)
            .map(|(e, t)| (e * scale - t).norm() / spread)
            .collect()
    }

    #[test]
    fn a_chain_is_placed_from_its_points_where_pair_directions_cannot() {
        let n = 10;
        let (truth, rays, pairs) = chain(n, 3);
        let num_points = rays.iter().map(|r| r.point).max().unwrap() + 1;
        let centres = position_globally(n, num_points, &rays).unwrap().centres;
        let e = errors(&truth, &centres);
        let worst = e.iter().copied().fold(0.0, f64::max);
        // With exact directions, the pairs of a path leave each baseline's length free: translation
        // averaging refuses them (its system is singular) or places them wrongly.
        let from_pairs = average_translations(n, &pairs).map(|c| errors(&truth, &c));
        eprintln!(
            "worst centre error {worst:.4} of the chain's length; from the pairs {from_pairs:?}"
        );
        assert!(worst < 0.01, "{e:?}");
        assert!(
            from_pairs
                .as_ref()
                .is_none_or(|e| e.iter().copied().fold(0.0, f64::max) > 10.0 * worst),
            "{from_pairs:?}"
        );
    }

    #[test]
    fn out_of_range_or_disconnected_rays_are_refused() {
        let ray = |view, point| TrackRay {
            view,
            point,
            direction: Vector3::z(),
        };
        assert!(position_globally(2, 1, &[ray(0, 0), ray(2, 0)]).is_none());
        assert!(position_globally(2, 2, &[ray(0, 0), ray(1, 1)]).is_none());
    }
}
