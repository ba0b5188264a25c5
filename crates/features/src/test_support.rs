//! Shared helpers of the tests that match rendered image pairs.

use sfm_core::synthetic::truth::corresponding_pixel;
use sfm_core::synthetic::{RenderedView, SceneKind, SceneOptions, SyntheticScene};
use sfm_core::Features;

use crate::matcher::{match_descriptors, MatchOptions, SamePoints};

/// Frames 0 and 2 of the 480x360 room walk (about 0.35 m apart).
pub(crate) fn rendered_room_pair() -> (RenderedView, RenderedView) {
    let o = SceneOptions {
        views: 20,
        width: 480,
        height: 360,
        ..Default::default()
    };
    let scene = SyntheticScene::preset(SceneKind::Room, &o).unwrap();
    (scene.render(0).unwrap(), scene.render(2).unwrap())
}

/// Matches of a pair, how many have a known true correspondence, and how many of those are within 2 px.
pub(crate) struct PairQuality {
    pub matches: usize,
    pub known: usize,
    pub correct: usize,
}

/// Matches `fa` to `fb` with the default options (and `same`) and scores them against the renderer's
/// geometry.
pub(crate) fn pair_quality(
    a: &RenderedView,
    b: &RenderedView,
    fa: &Features,
    fb: &Features,
    same: Option<SamePoints>,
) -> PairQuality {
    let m = match_descriptors(
        &fa.descriptors,
        &fb.descriptors,
        same,
        &MatchOptions::default(),
    );
    let (mut known, mut correct) = (0, 0);
    for x in &m {
        let (ka, kb) = (fa.keypoints[x.idx1 as usize], fb.keypoints[x.idx2 as usize]);
        if let Some(t) = corresponding_pixel(a, b, f64::from(ka.x), f64::from(ka.y)) {
            known += 1;
            if (t.x - f64::from(kb.x)).hypot(t.y - f64::from(kb.y)) < 2.0 {
                correct += 1;
            }
        }
    }
    PairQuality {
        matches: m.len(),
        known,
        correct,
    }
}
