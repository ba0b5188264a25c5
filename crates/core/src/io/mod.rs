//! File I/O: atomic writes, the COLMAP text and binary models, NumPy `.npy` arrays and depth-map previews.
//! Readers of untrusted files return errors naming the file; they never panic.

mod atomic;
pub mod colmap;
pub mod colmap_binary;
pub mod depth_png;
pub mod exif;
pub mod features;
pub mod npy;

pub use atomic::{write_atomic, write_atomic_with};
