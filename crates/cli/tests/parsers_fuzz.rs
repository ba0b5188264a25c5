//! Every file sfm reads from a user or a workspace, fed random and mutated bytes: COLMAP text and binary
//! models, `.npy` depth maps, feature / match / verified-pair files, `cameras.json`, the workspace
//! manifest, weights files, masks and photos' EXIF. Each parser must return (a value or an error), never panic, and never ask
//! for more memory than the input can justify: the test's allocator refuses any single request over
//! 256 MiB, which aborts the test. A header that claims 10^12 records is one of the mutations.
//!
//! Cases per parser: proptest's default (256 here), or `PROPTEST_CASES`; `scripts/fuzz_parsers.sh` runs
//! more under a time bound.

// The bounded allocator below is the one unsafe code of the workspace: a `GlobalAlloc` cannot be written
// without it. Test helpers fail loudly.
#![allow(unsafe_code, clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;

use nalgebra::{Point2, UnitQuaternion, Vector3};
use proptest::prelude::*;
use sfm_core::io::{colmap, colmap_binary, features as feature_io, npy};
use sfm_core::{
    Camera, Descriptors, Features, Keypoint, Match, Observation, PairMatches, PinholeCamera,
    Point3D, Reconstruction, Rigid3, TrackElement, VerifiedPair, View,
};

/// The largest single allocation any parser may make on these inputs (the seeds are a few kB; the
/// embedded weights, 0.9 MB, are decoded into tensors of about that size).
const MAX_ALLOCATION_BYTES: usize = 256 << 20;

struct Bounded;

// SAFETY: forwards to the system allocator; only refuses (null) requests over the bound, which the
// standard library turns into an abort naming the size.
unsafe impl GlobalAlloc for Bounded {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > MAX_ALLOCATION_BYTES {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > MAX_ALLOCATION_BYTES {
            return std::ptr::null_mut();
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Bounded = Bounded;

/// One edit of a seed file.
#[derive(Clone, Debug)]
enum Edit {
    /// Overwrite the byte at this position (modulo the length) with this value.
    Set(usize, u8),
    /// Overwrite 8 bytes at this position with a huge little-endian count (10^12 or u64::MAX).
    Count(usize, bool),
    /// Cut the file at this position.
    Truncate(usize),
    /// Insert these bytes at this position.
    Insert(usize, Vec<u8>),
    /// Delete this many bytes at this position.
    Delete(usize, usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        4 => (any::<usize>(), any::<u8>()).prop_map(|(p, v)| Edit::Set(p, v)),
        2 => (any::<usize>(), any::<bool>()).prop_map(|(p, m)| Edit::Count(p, m)),
        1 => any::<usize>().prop_map(Edit::Truncate),
        1 => (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(p, b)| Edit::Insert(p, b)),
        1 => (any::<usize>(), 1usize..32).prop_map(|(p, n)| Edit::Delete(p, n)),
    ]
}

/// A seed mutated by up to 8 edits, or (one case in eight) pure noise.
fn mutated(seed: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        7 => proptest::collection::vec(edit(), 1..8).prop_map(move |edits| apply(&seed, &edits)),
        1 => proptest::collection::vec(any::<u8>(), 0..512),
    ]
}

fn apply(seed: &[u8], edits: &[Edit]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for e in edits {
        let at = |p: usize, len: usize| if len == 0 { 0 } else { p % len };
        match e {
            Edit::Set(p, v) if !b.is_empty() => {
                let i = at(*p, b.len());
                b[i] = *v;
            }
            Edit::Count(p, max) if b.len() >= 8 => {
                let i = at(*p, b.len() - 7);
                let v: u64 = if *max { u64::MAX } else { 1_000_000_000_000 };
                b[i..i + 8].copy_from_slice(&v.to_le_bytes());
            }
            Edit::Truncate(p) => b.truncate(at(*p, b.len() + 1)),
            Edit::Insert(p, bytes) => {
                let i = at(*p, b.len() + 1);
                b.splice(i..i, bytes.iter().copied());
            }
            Edit::Delete(p, n) if !b.is_empty() => {
                let i = at(*p, b.len());
                b.drain(i..(i + n).min(b.len()));
            }
            _ => {}
        }
    }
    b
}

fn model() -> Reconstruction {
    let mut r = Reconstruction::default();
    r.cameras
        .insert(1, Camera::Pinhole(PinholeCamera::centered(64, 48, 50.0)));
    for id in 1..=3u32 {
        let observations = (0..3u64)
            .map(|k| Observation {
                xy: Point2::new(10.0 + k as f64, 20.5),
                point_id: Some(k),
            })
            .collect();
        r.views.insert(
            id,
            View {
                name: format!("img{id}.jpg"),
                camera_id: 1,
                cam_from_world: Some(Rigid3::new(
                    UnitQuaternion::from_euler_angles(0.1 * f64::from(id), 0.0, 0.2),
                    Vector3::new(f64::from(id), 0.0, 0.5),
                )),
                observations,
            },
        );
    }
    for k in 0..3u32 {
        r.points.insert(
            u64::from(k),
            Point3D {
                position: Vector3::new(0.1, 0.2, 3.0 + f64::from(k)),
                color: [1, 2, 3],
                error_px: 0.5,
                track: (1..=3)
                    .map(|view_id| TrackElement {
                        view_id,
                        observation_idx: k,
                    })
                    .collect(),
            },
        );
    }
    r
}

/// The files of a model written by `write` into a fresh folder, by name.
fn model_files(write: impl Fn(&Reconstruction, &Path)) -> Vec<(String, Vec<u8>)> {
    let dir = tempfile::tempdir().unwrap();
    write(&model(), dir.path());
    let mut files: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            let name = e.file_name().to_string_lossy().into_owned();
            (name, std::fs::read(e.path()).unwrap())
        })
        .collect();
    files.sort();
    files
}

/// Writes `files` into a fresh folder with file `which` replaced by `bytes`, and runs `read` on it.
fn with_one_file_replaced<T>(
    files: &[(String, Vec<u8>)],
    which: usize,
    bytes: &[u8],
    read: impl Fn(&Path) -> T,
) -> T {
    let dir = tempfile::tempdir().unwrap();
    for (i, (name, content)) in files.iter().enumerate() {
        let content = if i == which % files.len() {
            bytes
        } else {
            content
        };
        std::fs::write(dir.path().join(name), content).unwrap();
    }
    read(dir.path())
}

fn features_seed() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("f.bin");
    let keypoints = (0..4)
        .map(|i| Keypoint {
            x: i as f32,
            y: 2.0,
            scale: 1.5,
            orientation: 0.1,
        })
        .collect();
    let descriptors = Descriptors::new(8, (0..32).collect()).unwrap();
    feature_io::write_features(
        &path,
        &Features {
            keypoints,
            descriptors,
        },
    )
    .unwrap();
    std::fs::read(path).unwrap()
}

fn pairs() -> Vec<PairMatches> {
    (0..3)
        .map(|k| PairMatches {
            view1: k,
            view2: k + 1,
            matches: (0..5)
                .map(|i| Match {
                    idx1: i,
                    idx2: i + 1,
                })
                .collect(),
        })
        .collect()
}

fn matches_seed() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.bin");
    feature_io::write_matches(&path, &pairs()).unwrap();
    std::fs::read(path).unwrap()
}

fn verified_seed() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("v.bin");
    let verified: Vec<_> = pairs()
        .into_iter()
        .enumerate()
        .map(|(k, matches)| VerifiedPair {
            matches,
            fundamental: (k % 2 == 0).then(nalgebra::Matrix3::identity),
        })
        .collect();
    feature_io::write_verified(&path, &verified).unwrap();
    std::fs::read(path).unwrap()
}

fn read_bytes_as<T>(bytes: &[u8], name: &str, read: impl Fn(&Path) -> T) -> T {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    std::fs::write(&path, bytes).unwrap();
    read(&path)
}

const CAMERAS_JSON: &str = r#"{"images": [
  {"name": "a.jpg", "cam_from_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "intrinsics": [50, 50, 32, 24]},
  {"name": "b.jpg", "cam_from_world": [[1, 0, 0, 1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}
]}"#;

fn manifest_seed() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let mut ws = sfm::workspace::Workspace::open(dir.path(), false).unwrap();
    ws.finish("features", "abc", 1.5).unwrap();
    ws.save().unwrap();
    std::fs::read(dir.path().join("manifest.json")).unwrap()
}

proptest! {
    #[test]
    fn colmap_text_models(which in any::<usize>(), edits in proptest::collection::vec(edit(), 1..8)) {
        let files = model_files(|r, d| colmap::write_text_model(r, d).unwrap());
        let target = which % files.len();
        let bytes = apply(&files[target].1, &edits);
        let _ = with_one_file_replaced(&files, target, &bytes, colmap::read_text_model);
    }

    #[test]
    fn colmap_binary_models(which in any::<usize>(), edits in proptest::collection::vec(edit(), 1..8)) {
        let files = model_files(|r, d| colmap_binary::write_binary_model(r, d).unwrap());
        let target = which % files.len();
        let bytes = apply(&files[target].1, &edits);
        let _ = with_one_file_replaced(&files, target, &bytes, colmap_binary::read_binary_model);
    }

    #[test]
    fn npy_arrays(bytes in mutated(npy::encode_npy_f32(4, 3, &[0.5; 12]))) {
        let _ = npy::decode_npy_f32(&bytes);
        let _ = read_bytes_as(&bytes, "d.npy", npy::read_depth_npy);
    }

    #[test]
    fn feature_files(bytes in mutated(features_seed())) {
        let _ = read_bytes_as(&bytes, "f.bin", feature_io::read_features);
    }

    #[test]
    fn match_files(bytes in mutated(matches_seed())) {
        let _ = read_bytes_as(&bytes, "m.bin", feature_io::read_matches);
    }

    #[test]
    fn verified_pair_files(bytes in mutated(verified_seed())) {
        let _ = read_bytes_as(&bytes, "v.bin", feature_io::read_verified);
    }

    #[test]
    fn cameras_json(bytes in mutated(CAMERAS_JSON.as_bytes().to_vec())) {
        let _ = read_bytes_as(&bytes, "cameras.json", sfm::known_poses::KnownPosesFile::read);
    }

    #[test]
    fn workspace_manifest(bytes in mutated(manifest_seed())) {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("manifest.json"), &bytes).unwrap();
        let _ = sfm::workspace::Workspace::open(dir.path(), false);
    }
}

fn mask_seed() -> Vec<u8> {
    let mut bytes = Vec::new();
    image::GrayImage::from_fn(16, 12, |x, _| image::Luma([if x < 8 { 0 } else { 255 }]))
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
    bytes
}

proptest! {
    #[test]
    fn mask_files(bytes in mutated(mask_seed())) {
        let _ = read_bytes_as(&bytes, "m.png", sfm_core::Mask::read);
    }

    #[test]
    fn exif_of_photos(bytes in mutated(std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../../examples/photos/frame_0000.jpg")).unwrap_or_default())) {
        let _ = read_bytes_as(&bytes, "p.jpg", sfm_core::io::exif::read_exif_camera);
    }
}

proptest! {
    // Each case decodes up to 0.9 MB of tensors: fewer cases.
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn weights_files(edits in proptest::collection::vec(edit(), 1..8)) {
        let bytes = apply(sfm_deepsfm::nn::weights::DEFAULT_WEIGHTS, &edits);
        let device = candle_core::Device::Cpu;
        let _ = read_bytes_as(&bytes, "w.safetensors", |p| sfm_deepsfm::nn::weights::Networks::load(p, &device));
        let _ = read_bytes_as(&bytes, "w.pth", |p| sfm_deepsfm::nn::weights::read_state_dict(p, &device));
    }
}
