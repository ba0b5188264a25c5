"""Writes sfm's binary feature files (see crates/core/src/io/features.rs) from Python."""
import struct


def write_sift(path, keypoints, descriptors):
    """keypoints: iterable of (x, y, scale, orientation) in sfm's pixel convention (centres at +0.5);
    descriptors: a uint8 array of shape (n, 128)."""
    n = len(keypoints)
    with open(path, "wb") as f:
        f.write(b"SFMFEAT1")
        f.write(struct.pack("<III", 1, n, 128))
        for k in keypoints:
            f.write(struct.pack("<4f", *k))
        f.write(bytes(descriptors.reshape(-1)))
