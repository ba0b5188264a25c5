#!/usr/bin/env python3
"""COLMAP 4.2 interoperability of `sfm export`: the binary model it writes is what pycolmap 4.2.1 (COLMAP
4.2's Python package, from PyPI) reads, and what pycolmap writes back is the same bytes; the text model
reads into the same reconstruction; COLMAP's camera model reprojects the points with the errors sfm stored
(so the distortion functions agree); the models pycolmap writes read back into sfm unchanged; and
pycolmap reads the undistorted dense workspace (`sfm export --undistorted`).

    python3 scripts/interop/colmap_roundtrip.py WORKSPACE [--sfm target/release/sfm]
                                                [--python /tmp/anchors/bin/python]

WORKSPACE is an `sfm reconstruct` workspace (its refined/ or sparse/ model is exported). CI runs it on the
main command's workspace (SIMPLE_RADIAL); run by hand on workspaces made with `--camera-model radial`,
`opencv` and `opencv-fisheye` (2026-12-25) it passed on each. Needs pycolmap
4.2.1 in the interpreter given by --python (`python3 -m venv /tmp/anchors && /tmp/anchors/bin/pip install
pycolmap==4.2.1`). Prints one line per check and exits 1 on the first failure.
"""
import argparse
import filecmp
import os
import subprocess
import sys
import tempfile

CHECK = r'''
import sys, pycolmap
binary, text, out_bin, out_txt = sys.argv[1:5]
a = pycolmap.Reconstruction(binary)
b = pycolmap.Reconstruction(text)
def summary(r):
    return (r.num_cameras(), r.num_reg_images(), r.num_points3D(), r.compute_num_observations(),
            round(r.compute_mean_reprojection_error(), 9))
print("binary", summary(a))
print("text", summary(b))
assert summary(a) == summary(b), "binary and text exports differ"
for image_id, image in a.images.items():
    other = b.images[image_id]
    assert image.name == other.name
    d = (image.cam_from_world().inverse() * other.cam_from_world()).rotation.angle()
    assert d < 1e-12, (image.name, d)
# COLMAP's own camera model reprojects our points with the errors we stored: the same distortion.
stored = a.compute_mean_reprojection_error()
a.update_point_3d_errors()
print("reprojection error: stored %.9f px, recomputed by COLMAP %.9f px" % (stored, a.compute_mean_reprojection_error()))
assert abs(stored - a.compute_mean_reprojection_error()) < 1e-6, "COLMAP projects our camera differently"
a = pycolmap.Reconstruction(binary)
a.write_binary(out_bin)
a.write_text(out_txt)
'''

UNDISTORTED = r'''
import os, sys, pycolmap
distorted, undistorted, images = sys.argv[1:4]
a, u = pycolmap.Reconstruction(distorted), pycolmap.Reconstruction(undistorted)
assert u.num_reg_images() == a.num_reg_images() == len(os.listdir(images)), "images missing"
assert all(c.model.name == "PINHOLE" for c in u.cameras.values()), "not PINHOLE"
a.update_point_3d_errors(); u.update_point_3d_errors()
ea, eu = a.compute_mean_reprojection_error(), u.compute_mean_reprojection_error()
print("undistorted: %d images, reprojection error %.4f px (distorted %.4f px)" % (u.num_reg_images(), eu, ea))
assert abs(ea - eu) < 0.05, "the undistorted observations do not fit the undistorted cameras"
'''


def run(cmd, **kw):
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if r.returncode != 0:
        sys.exit(f"FAILED: {' '.join(cmd)}\n{r.stdout}{r.stderr}")
    return r.stdout


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workspace")
    ap.add_argument("--sfm", default="target/release/sfm")
    ap.add_argument("--python", default="/tmp/anchors/bin/python")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        binary, text = os.path.join(tmp, "bin"), os.path.join(tmp, "txt")
        out_bin, out_txt = os.path.join(tmp, "pycolmap-bin"), os.path.join(tmp, "pycolmap-txt")
        for d in (out_bin, out_txt):
            os.makedirs(d)
        run([args.sfm, "-q", "export", args.workspace, "--colmap", binary, "--binary"])
        run([args.sfm, "-q", "export", args.workspace, "--colmap", text])
        print(run([args.python, "-c", CHECK, binary, text, out_bin, out_txt]), end="")
        print("pycolmap 4.2.1 reads the binary and the text export alike: ok")
        names = sorted(os.listdir(binary))
        same, diff, missing = filecmp.cmpfiles(binary, out_bin, names, shallow=False)
        if diff or missing or sorted(os.listdir(out_bin)) != names:
            sys.exit(f"FAILED: pycolmap rewrites {diff + missing} differently (ours: {names}, "
                     f"pycolmap's: {sorted(os.listdir(out_bin))})")
        print(f"pycolmap writes back the same bytes ({', '.join(same)}): ok")
        # sfm reads what pycolmap wrote, binary and text, into the same model as its own export.
        for d in (out_bin, out_txt):
            again = os.path.join(tmp, "again-" + os.path.basename(d))
            run([args.sfm, "-q", "export", d, "--colmap", again, "--binary"])
            same, diff, missing = filecmp.cmpfiles(binary, again, names, shallow=False)
            if diff or missing:
                sys.exit(f"FAILED: sfm reads pycolmap's {os.path.basename(d)} model differently: {diff + missing}")
        print("sfm reads pycolmap's binary and text models back to the same bytes: ok")
        # The undistorted dense workspace: pycolmap reads its PINHOLE model, and the undistorted
        # observations reproject about as well as the distorted ones did.
        und = os.path.join(tmp, "undistorted")
        run([args.sfm, "-q", "export", args.workspace, "--undistorted", und, "--binary"])
        print(run([args.python, "-c", UNDISTORTED, binary, os.path.join(und, "sparse"),
                   os.path.join(und, "images")]), end="")
        print("pycolmap reads the undistorted workspace: ok")


if __name__ == "__main__":
    main()
