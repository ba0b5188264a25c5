//! Fusion benchmark: renders the room scene (40 views, 640x480) and fuses its depth maps — exact, and
//! corrupted with 2 % Gaussian depth noise plus 5 % outliers — timing the fusion, measuring its peak memory
//! (resident-set high-water mark, reset through /proc/self/clear_refs before the fusion) and scoring the cloud
//! against the true surface (all views' exact depth, back-projected) at 0.5 % and 1 % of the scene's bounding-box
//! diagonal; then meshes the exact depth maps (TSDF + marching tetrahedra), times it and scores the mesh
//! vertices the same way. With an argument, the mesh is also written there (`.glb`/`.gltf`), for the glTF
//! validator. `cargo run --release -p sfm-fusion --example bench_fusion [-- mesh.glb]`

use std::time::Instant;

use sfm_core::rng::Rng;
use sfm_core::synthetic::{RenderedView, SceneKind, SceneOptions, SyntheticScene};
use sfm_fusion::filter::voxel_downsample;
use sfm_fusion::{
    fuse_depth_maps, mesh_depth_maps, score_cloud, write_gltf_mesh, FusionOptions, FusionView,
    PointCloud, TsdfOptions,
};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .map(|l| l.split_whitespace().nth(1).unwrap_or("0").to_string())
        })
        .and_then(|kb| kb.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn current_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .map(|l| l.split_whitespace().nth(1).unwrap_or("0").to_string())
        })
        .and_then(|kb| kb.parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn fusion_views(views: &[RenderedView]) -> Vec<FusionView<'_>> {
    views
        .iter()
        .map(|v| FusionView {
            camera: v.camera,
            cam_from_world: v.cam_from_world,
            depth: &v.depth,
            image: Some(&v.image),
        })
        .collect()
}

fn run(
    label: &str,
    views: &[RenderedView],
    truth: &[[f32; 3]],
    diag: f32,
    options: &FusionOptions,
) -> Result<(), Box<dyn std::error::Error>> {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
    let before = current_rss_mb();
    let t = Instant::now();
    let cloud = fuse_depth_maps(&fusion_views(views), options)?;
    let secs = t.elapsed().as_secs_f64();
    let peak = peak_rss_mb() - before;
    let s05 = score_cloud(&cloud.positions, truth, 0.005 * diag);
    let s1 = score_cloud(&cloud.positions, truth, 0.01 * diag);
    println!(
        "| {label} | {} | {secs:.2} | {peak:.0} | {:.3} / {:.3} / {:.3} | {:.3} / {:.3} / {:.3} |",
        cloud.len(),
        s05.precision,
        s05.recall,
        s05.f_score,
        s1.precision,
        s1.recall,
        s1.f_score
    );
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let o = SceneOptions {
        views: 40,
        width: 640,
        height: 480,
        ..Default::default()
    };
    let scene = SyntheticScene::preset(SceneKind::Room, &o)?;
    let views = scene.render_all()?;
    // The true surface: every view's exact depth back-projected, thinned to 0.1 % of the diagonal.
    let mut all = PointCloud::default();
    for v in &views {
        for (_, p) in v.depth.points_in_world(&v.camera, &v.cam_from_world) {
            all.positions.push([p.x as f32, p.y as f32, p.z as f32]);
        }
    }
    let (lo, hi) = all.positions.iter().fold(
        ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]),
        |(lo, hi), p| {
            (
                [lo[0].min(p[0]), lo[1].min(p[1]), lo[2].min(p[2])],
                [hi[0].max(p[0]), hi[1].max(p[1]), hi[2].max(p[2])],
            )
        },
    );
    let diag = ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2)).sqrt();
    all.normals = vec![[0.0; 3]; all.positions.len()];
    all.colors = vec![[0; 3]; all.positions.len()];
    let truth = voxel_downsample(&all, 0.001 * diag).positions;
    println!(
        "room, 40 views 640x480; seen-surface bounding-box diagonal {diag:.2} m; {} true points\n",
        truth.len()
    );
    println!(
        "| depth | fused points | fusion s | peak MB | P / R / F at 0.5 % | P / R / F at 1 % |"
    );
    println!("|---|---|---|---|---|---|");
    run("exact", &views, &truth, diag, &FusionOptions::default())?;
    let mut noisy = views.clone();
    let mut rng = Rng::new(5);
    for v in &mut noisy {
        for d in &mut v.depth.depth {
            if *d <= 0.0 {
                continue;
            }
            *d *= if rng.uniform() < 0.05 {
                rng.range(0.5, 2.0) as f32
            } else {
                (1.0 + 0.02 * rng.normal()) as f32
            };
        }
    }
    let tolerant = FusionOptions {
        max_depth_error: 0.05,
        max_reproj_error_px: 4.0,
        max_normal_error_deg: None,
        ..Default::default()
    };
    run(
        "2 % noise + 5 % outliers, default options",
        &noisy,
        &truth,
        diag,
        &FusionOptions::default(),
    )?;
    run(
        "2 % noise + 5 % outliers, max_depth_error 0.05, reproj 4 px, no normal test",
        &noisy,
        &truth,
        diag,
        &tolerant,
    )?;

    println!("\n| mesh (exact depth) | vertices | triangles | meshing s | peak MB | P / R / F at 0.5 % | P / R / F at 1 % |");
    println!("|---|---|---|---|---|---|---|");
    let _ = std::fs::write("/proc/self/clear_refs", "5");
    let before = current_rss_mb();
    let t = Instant::now();
    let mesh = mesh_depth_maps(&fusion_views(&views), &TsdfOptions::default())?;
    let secs = t.elapsed().as_secs_f64();
    let peak = peak_rss_mb() - before;
    let s05 = score_cloud(&mesh.positions, &truth, 0.005 * diag);
    let s1 = score_cloud(&mesh.positions, &truth, 0.01 * diag);
    println!(
        "| TSDF, automatic voxel | {} | {} | {secs:.2} | {peak:.0} | {:.3} / {:.3} / {:.3} | {:.3} / {:.3} / {:.3} |",
        mesh.vertex_count(),
        mesh.triangle_count(),
        s05.precision,
        s05.recall,
        s05.f_score,
        s1.precision,
        s1.recall,
        s1.f_score
    );
    if let Some(out) = std::env::args().nth(1) {
        write_gltf_mesh(std::path::Path::new(&out), &mesh)?;
        eprintln!("mesh written to {out}");
    }
    Ok(())
}
