//! kornia-imgproc's SIFT (a pure-Rust port of OpenCV's, Lowe 2004) behind the `kornia` cargo feature,
//! converted to sfm's conventions like the OpenCV backend.

use kornia_imgproc::features::{sift_detect_and_compute, FirstOctave, SiftConfig, SiftWorkspace};
use sfm_core::{Descriptors, Features, ImageF32, Keypoint};

use crate::error::{Error, Result};
use crate::sift::{SiftOptions, DESCRIPTOR_DIM};

/// Runs kornia's SIFT with the feature cap, octave layers, edge threshold and first octave of `options`
/// (OpenCV's contrast threshold 0.04, on 0..255 intensities, as kornia expects).
///
/// # Errors
/// [`Error::Backend`] when kornia rejects the input.
pub fn kornia_sift(image: &ImageF32, options: &SiftOptions) -> Result<Features> {
    let gray = image.to_gray();
    let src: Vec<f32> = gray.data.iter().map(|v| v * 255.0).collect();
    let cfg = SiftConfig {
        n_features: options.max_num_features,
        n_octave_layers: options.octave_resolution,
        contrast_threshold: 0.04,
        edge_threshold: f64::from(options.edge_threshold),
        sigma: 1.6,
    };
    let first = if options.first_octave < 0 {
        FirstOctave::Double
    } else {
        FirstOctave::Native
    };
    let mut ws = SiftWorkspace::new();
    let f = sift_detect_and_compute(
        &mut ws,
        &src,
        gray.width as usize,
        gray.height as usize,
        &cfg,
        first,
        options.max_octaves,
        false,
    )
    .map_err(|e| Error::Backend(format!("kornia SIFT: {e}")))?;
    if f.descriptors.len() != f.keypoints.len() * DESCRIPTOR_DIM {
        return Err(Error::Backend(
            "kornia SIFT: descriptor block does not match the keypoints".into(),
        ));
    }
    let mut data = Vec::with_capacity(f.descriptors.len());
    for row in f.descriptors.chunks_exact(DESCRIPTOR_DIM) {
        if options.root_sift {
            let l1: f32 = row.iter().sum::<f32>().max(f32::EPSILON);
            data.extend(
                row.iter()
                    .map(|v| (512.0 * (v / l1).sqrt()).round().clamp(0.0, 255.0) as u8),
            );
        } else {
            data.extend(row.iter().map(|v| v.round().clamp(0.0, 255.0) as u8));
        }
    }
    let keypoints = f
        .keypoints
        .iter()
        .map(|k| Keypoint {
            x: k.x + 0.5,
            y: k.y + 0.5,
            scale: k.size / 2.0,
            orientation: k.angle.to_radians(),
        })
        .collect();
    Ok(Features {
        keypoints,
        descriptors: Descriptors {
            dim: DESCRIPTOR_DIM,
            data,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matcher::{match_descriptors, MatchOptions};
    use sfm_core::synthetic::truth::corresponding_pixel;
    use sfm_core::synthetic::{SceneKind, SceneOptions, SyntheticScene};

    #[test]
    fn kornia_backend_matches_a_rendered_pair() {
        let o = SceneOptions {
            views: 20,
            width: 480,
            height: 360,
            ..Default::default()
        };
        let scene = SyntheticScene::preset(SceneKind::Room, &o).unwrap();
        let (a, b) = (scene.render(0).unwrap(), scene.render(2).unwrap());
        let so = SiftOptions::default();
        let (fa, fb) = (
            kornia_sift(&a.image, &so).unwrap(),
            kornia_sift(&b.image, &so).unwrap(),
        );
        let m = match_descriptors(&fa.descriptors, &fb.descriptors, &MatchOptions::default());
        let correct = m
            .iter()
            .filter(|x| {
                let (ka, kb) = (fa.keypoints[x.idx1 as usize], fb.keypoints[x.idx2 as usize]);
                corresponding_pixel(&a, &b, f64::from(ka.x), f64::from(ka.y))
                    .is_some_and(|t| (t.x - f64::from(kb.x)).hypot(t.y - f64::from(kb.y)) < 2.0)
            })
            .count();
        assert!(correct > 150, "{correct} correct of {}", m.len());
    }
}
