//! tmp
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
fn main() {
    let imgs: Vec<_> = (0..10)
        .map(|i| {
            sfm_core::image::load_rgb_f32(std::path::Path::new(&format!(
                "target/bench-features/640x480/images/frame_{i:04}.png"
            )))
            .unwrap()
        })
        .collect();
    let t = std::time::Instant::now();
    let mut n = 0;
    for img in &imgs {
        n += sfm_features::sift(img, &Default::default()).keypoints.len();
    }
    println!("{:.4} s/image {n}", t.elapsed().as_secs_f64() / 10.0);
}
