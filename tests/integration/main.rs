//! Integration tests: whole stages through the `sfm` library, on synthetic scenes.

mod reconstruct;
mod sparse;
mod synth;
