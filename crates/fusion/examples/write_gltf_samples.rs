//! Writes sample glTF outputs for the Khronos validator (`scripts/validate_gltf.sh`): the mesh of a rendered
//! sphere as `sphere.glb` and `sphere.gltf` (+ `sphere.bin`), and its fused point cloud as `points.glb`.

use std::path::PathBuf;

use nalgebra::Vector3;
use sfm_core::synthetic::camera_path::orbit;
use sfm_core::synthetic::{Mesh, Scene, SceneOptions, SyntheticScene, Texture, TextureKind};
use sfm_core::PinholeCamera;
use sfm_fusion::{
    fuse_depth_maps, mesh_depth_maps, write_gltf_mesh, write_gltf_points, FusionOptions,
    FusionView, TsdfOptions,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = PathBuf::from(
        std::env::args()
            .nth(1)
            .ok_or("usage: write_gltf_samples OUT_DIR")?,
    );
    let mut s = Scene::default();
    let t = s.add_texture(Texture::generate(
        TextureKind::Marble {
            vein: [0.2, 0.3, 0.6],
            base: [0.9, 0.85, 0.8],
        },
        0,
    )?);
    s.meshes
        .push(Mesh::sphere(Vector3::zeros(), 1.0, 48, 2.0, t));
    let poses = orbit(Vector3::zeros(), Vector3::zeros(), 4.0, 1.5, 360.0, 10);
    let cam = PinholeCamera::centered(160, 120, 130.0);
    let rendered =
        SyntheticScene::from_parts(s, cam, poses, &SceneOptions::default()).render_all()?;
    let views: Vec<FusionView<'_>> = rendered
        .iter()
        .map(|v| FusionView {
            camera: v.camera,
            cam_from_world: v.cam_from_world,
            depth: &v.depth,
            image: Some(&v.image),
        })
        .collect();
    let mesh = mesh_depth_maps(
        &views,
        &TsdfOptions {
            voxel_size: Some(0.04),
            ..Default::default()
        },
    )?;
    write_gltf_mesh(&dir.join("sphere.glb"), &mesh)?;
    write_gltf_mesh(&dir.join("sphere.gltf"), &mesh)?;
    let cloud = fuse_depth_maps(&views, &FusionOptions::default())?;
    write_gltf_points(&dir.join("points.glb"), &cloud)?;
    println!(
        "{} triangles, {} points written to {}",
        mesh.triangle_count(),
        cloud.len(),
        dir.display()
    );
    Ok(())
}
