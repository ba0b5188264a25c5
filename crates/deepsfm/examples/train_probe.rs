//! Times a few training steps of the lite networks (sample rendering included).
//!
//!     cargo run --release -p sfm-deepsfm --example train_probe -- [steps]
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    let steps: usize = std::env::args().nth(1).map_or(6, |s| s.parse().unwrap());
    let mut trainer =
        sfm_deepsfm::train::Trainer::new(sfm_deepsfm::train::TrainOptions::default()).unwrap();
    for _ in 0..steps {
        let t = std::time::Instant::now();
        let seed = sfm_deepsfm::train::data::training_seed(1, trainer.step as u64 + 1);
        let _ = sfm_deepsfm::train::data::make_sample(
            seed,
            &trainer.options.data,
            &candle_core::Device::Cpu,
        );
        let render = t.elapsed().as_secs_f64();
        let row = trainer.train_step().unwrap();
        println!(
            "step {} depth {:.4} pose {:.4} {:.3} s (sample {:.3} s)",
            row.step, row.depth_loss, row.pose_loss, row.seconds, render
        );
    }
    let t = std::time::Instant::now();
    let v = trainer.validate().unwrap();
    println!("validation {v:?} in {:.1} s", t.elapsed().as_secs_f64());
}
