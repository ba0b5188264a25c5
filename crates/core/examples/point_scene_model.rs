//! Writes the ground truth of a point-level synthetic scene (cameras, poses, points with tracks) as a COLMAP
//! text model, e.g. to check it loads in COLMAP:
//! `cargo run -p sfm-core --example point_scene_model -- /tmp/model && colmap model_converter
//! --input_path /tmp/model --output_path /tmp/model_bin --output_type BIN`.

use std::path::PathBuf;

use sfm_core::synthetic::points::{generate_point_scene, PointSceneOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = PathBuf::from(
        std::env::args()
            .nth(1)
            .ok_or("usage: point_scene_model OUT_DIR")?,
    );
    let scene = generate_point_scene(&PointSceneOptions::default());
    sfm_core::io::colmap::write_text_model(&scene.ground_truth, &dir)?;
    println!(
        "wrote {} views, {} points to {}",
        scene.ground_truth.views.len(),
        scene.ground_truth.points.len(),
        dir.display()
    );
    Ok(())
}
