//! Colourised depth-map previews: the turbo colour map (near = red, far = blue, invalid = black) with a
//! legend strip below the image showing the colour ramp and its depth range in scene units.
//! Turbo: A. Mikhailov, "Turbo, an improved rainbow colormap" (Google AI blog, 2019), polynomial fit.

use std::path::Path;

use crate::depth_map::DepthMap;
use crate::error::Result;
use crate::image::{save_png, RgbImage8};

const LEGEND_HEIGHT: u32 = 22;

/// The turbo colour map at `t` in [0, 1].
pub fn turbo(t: f32) -> [u8; 3] {
    let x = t.clamp(0.0, 1.0);
    let poly = |c: [f32; 6]| c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * (c[4] + x * c[5]))));
    let r = poly([
        0.135_721_38,
        4.615_392_6,
        -42.660_32,
        132.131_08,
        -152.942_39,
        59.286_38,
    ]);
    let g = poly([
        0.091_402_61,
        2.194_188_4,
        4.842_966_6,
        -14.185_033,
        4.277_299,
        2.829_566,
    ]);
    let b = poly([
        0.106_673_3,
        12.641_946,
        -60.582_05,
        110.362_77,
        -89.903_11,
        27.348_25,
    ]);
    [r, g, b].map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
}

/// Colour of a normalised depth `s` in [0, 1]: 0 (near) is red, 1 (far) is blue. The darkest end of turbo
/// is skipped so far depths stay distinguishable from invalid (black) pixels.
fn near_far_colour(s: f32) -> [u8; 3] {
    turbo(1.0 - 0.9 * s.clamp(0.0, 1.0))
}

/// Renders the preview image: the colourised depth with a legend strip (ramp plus min and max labels).
pub fn depth_preview(depth: &DepthMap) -> RgbImage8 {
    let (w, h) = (depth.width, depth.height);
    let mut img = RgbImage8::new(w, h + LEGEND_HEIGHT);
    let (lo, hi) = depth.valid_range().unwrap_or((0.0, 1.0));
    let span = (hi - lo).max(f32::EPSILON);
    for y in 0..h {
        for x in 0..w {
            if let Some(d) = depth.get(x, y) {
                img.put_pixel(x, y, image::Rgb(near_far_colour((d - lo) / span)));
            }
        }
    }
    // Legend: a ramp from near (left) to far (right), with labels in a 3x5 pixel font.
    let ramp_top = h + 2;
    for x in 0..w {
        let c = near_far_colour(x as f32 / (w.max(2) - 1) as f32);
        for y in ramp_top..ramp_top + 6 {
            img.put_pixel(x, y, image::Rgb(c));
        }
    }
    let text_y = ramp_top + 8;
    let white = [230, 230, 230];
    draw_text(&mut img, 1, text_y, &format_depth(lo), white);
    let right = format_depth(hi);
    let right_x = w.saturating_sub(text_width(&right) + 1);
    draw_text(&mut img, right_x, text_y, &right, white);
    img
}

/// Writes the preview as PNG, atomically.
///
/// # Errors
/// As [`save_png`].
pub fn write_depth_preview(depth: &DepthMap, path: &Path) -> Result<()> {
    save_png(&depth_preview(depth), path)
}

fn format_depth(d: f32) -> String {
    if d.abs() >= 100.0 {
        format!("{d:.0}")
    } else if d.abs() >= 10.0 {
        format!("{d:.1}")
    } else {
        format!("{d:.2}")
    }
}

const GLYPH_SCALE: u32 = 2;

fn text_width(s: &str) -> u32 {
    s.chars().count() as u32 * 4 * GLYPH_SCALE
}

/// 3x5 bitmaps (rows top to bottom, 3 bits each, MSB left) for the characters depth labels use.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        _ => return None,
    })
}

fn draw_text(img: &mut RgbImage8, x0: u32, y0: u32, s: &str, color: [u8; 3]) {
    for (i, c) in s.chars().enumerate() {
        let Some(rows) = glyph(c) else { continue };
        let gx = x0 + i as u32 * 4 * GLYPH_SCALE;
        for (ry, bits) in rows.iter().enumerate() {
            for rx in 0..3u32 {
                if bits & (4 >> rx) == 0 {
                    continue;
                }
                for dy in 0..GLYPH_SCALE {
                    for dx in 0..GLYPH_SCALE {
                        let (px, py) = (
                            gx + rx * GLYPH_SCALE + dx,
                            y0 + ry as u32 * GLYPH_SCALE + dy,
                        );
                        if px < img.width() && py < img.height() {
                            img.put_pixel(px, py, image::Rgb(color));
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn preview_colours_near_red_far_blue_invalid_black() {
        let d = DepthMap::from_vec(3, 1, vec![1.0, 0.0, 5.0]).unwrap();
        let img = depth_preview(&d);
        assert_eq!(img.height(), 1 + LEGEND_HEIGHT);
        let near = img.get_pixel(0, 0).0;
        let far = img.get_pixel(2, 0).0;
        assert!(near[0] > near[2] && far[2] > far[0], "{near:?} {far:?}");
        assert_eq!(img.get_pixel(1, 0).0, [0, 0, 0]);
        let dir = tempfile::tempdir().unwrap();
        write_depth_preview(&d, &dir.path().join("d.png")).unwrap();
        assert!(crate::image::load_image(&dir.path().join("d.png")).is_ok());
    }
}
