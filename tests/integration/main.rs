//! Integration tests: whole stages through the `sfm` library, on synthetic scenes.

mod synth;
