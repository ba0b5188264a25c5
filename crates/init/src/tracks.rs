//! Feature tracks: the observations of one 3D point across views, built from verified pairwise matches with
//! union-find (Moulon and Monasse, "Unordered feature tracking made fast and easy", CVMP 2012). A union that
//! would put two keypoints of the same view into one track is refused, which splits conflicting tracks
//! instead of merging them.

use std::collections::HashMap;

use sfm_core::{PairMatches, TrackElement, ViewId};

/// Builds tracks (elements: view and keypoint index) of at least `min_length` observations from the matches of many pairs. Each track has at most
/// one keypoint per view; tracks are sorted by decreasing length, elements by view.
pub fn build_tracks(pairs: &[PairMatches], min_length: usize) -> Vec<Vec<TrackElement>> {
    let mut index: HashMap<TrackElement, usize> = HashMap::new();
    let mut elements: Vec<TrackElement> = Vec::new();
    let mut id = |e: TrackElement, elements: &mut Vec<TrackElement>| {
        *index.entry(e).or_insert_with(|| {
            elements.push(e);
            elements.len() - 1
        })
    };
    let mut edges = Vec::new();
    for p in pairs {
        for m in &p.matches {
            let a = id(
                TrackElement {
                    view_id: p.view1,
                    observation_idx: m.idx1,
                },
                &mut elements,
            );
            let b = id(
                TrackElement {
                    view_id: p.view2,
                    observation_idx: m.idx2,
                },
                &mut elements,
            );
            edges.push((a, b));
        }
    }
    let mut parent: Vec<usize> = (0..elements.len()).collect();
    let mut views: Vec<Vec<ViewId>> = elements.iter().map(|e| vec![e.view_id]).collect();
    fn find(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            parent[x] = parent[parent[x]];
            x = parent[x];
        }
        x
    }
    for (a, b) in edges {
        let (ra, rb) = (find(&mut parent, a), find(&mut parent, b));
        if ra == rb {
            continue;
        }
        // Refuse unions that would give a track two keypoints in one view.
        if views[ra].iter().any(|v| views[rb].binary_search(v).is_ok()) {
            continue;
        }
        let (small, big) = if views[ra].len() < views[rb].len() {
            (ra, rb)
        } else {
            (rb, ra)
        };
        parent[small] = big;
        let moved = std::mem::take(&mut views[small]);
        views[big].extend(moved);
        views[big].sort_unstable();
    }
    let mut groups: HashMap<usize, Vec<TrackElement>> = HashMap::new();
    for (i, e) in elements.iter().enumerate() {
        let r = find(&mut parent, i);
        groups.entry(r).or_default().push(*e);
    }
    let mut tracks: Vec<Vec<TrackElement>> = groups
        .into_values()
        .filter(|t| t.len() >= min_length.max(2))
        .collect();
    for t in &mut tracks {
        t.sort_unstable();
    }
    tracks.sort_by(|a, b| b.len().cmp(&a.len()).then_with(|| a.cmp(b)));
    tracks
}

#[cfg(test)]
mod tests {
    use super::*;
    use sfm_core::synthetic::points::{generate_point_scene, PointSceneOptions};
    use sfm_core::Match;

    #[test]
    fn tracks_recover_the_points_of_a_clean_scene() {
        let s = generate_point_scene(&PointSceneOptions {
            num_views: 5,
            ..Default::default()
        });
        let tracks = build_tracks(&s.matches, 2);
        // Every true point seen in >= 2 views is one track with the same observations.
        let expected = s
            .ground_truth
            .points
            .values()
            .filter(|p| p.track.len() >= 2)
            .count();
        assert_eq!(tracks.len(), expected);
        for t in &tracks {
            let views: Vec<_> = t.iter().map(|e| e.view_id).collect();
            let mut dedup = views.clone();
            dedup.dedup();
            assert_eq!(views, dedup, "one keypoint per view");
        }
    }

    #[test]
    fn conflicting_matches_split_instead_of_merging() {
        let m = |a, b| Match { idx1: a, idx2: b };
        // View 1 keypoints 0 and 1 both match keypoint 0 of view 2: they must not end in one track.
        let pairs = vec![
            PairMatches {
                view1: 1,
                view2: 2,
                matches: vec![m(0, 0), m(1, 0)],
            },
            PairMatches {
                view1: 2,
                view2: 3,
                matches: vec![m(0, 5)],
            },
        ];
        let tracks = build_tracks(&pairs, 2);
        assert_eq!(tracks.len(), 1);
        assert_eq!(tracks[0].len(), 3);
        assert!(tracks
            .iter()
            .all(|t| t.iter().filter(|e| e.view_id == 1).count() == 1));
    }
}
