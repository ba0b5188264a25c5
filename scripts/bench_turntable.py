#!/usr/bin/env python3
"""Masks on a turntable, sfm beside COLMAP 4.2 with the same masks. The scene is the one of the CLI test
`masks_reconstruct_a_turntable_object_that_the_static_background_would_hide`: `sfm synth`'s orbit preset
(10 views, 640x480, a 60 degree arc) with every pixel that is not the table or its objects replaced by one
still frame of the room preset, so the background stands still while the object turns; the masks mark the
object. Each method runs with and without the masks, one after the other; every result is scored by
`sfm eval` against the orbit's truth (the object's frame). Prints one markdown table.

    /tmp/anchors/bin/python scripts/bench_turntable.py [--work DIR] [--sfm target/release/sfm]

Needs pycolmap 4.2.1 and Pillow in that interpreter (`/tmp/anchors/bin/pip install pycolmap==4.2.1
pillow`). COLMAP runs as `../shared/anchors/sparse_anchors.py` runs it (SIFT, exhaustive matching, one
shared PINHOLE camera from its prior, the incremental or the global mapper), with
`ImageReaderOptions.mask_path` set to the masks.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pycolmap
from PIL import Image

COLMAP = r'''
import os, sys, pycolmap
images, run, masks, mapper = sys.argv[1:5]
db = os.path.join(run, "database.db")
reader = pycolmap.ImageReaderOptions(); reader.camera_model = "PINHOLE"
if masks:
    reader.mask_path = masks
pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                          device=pycolmap.Device.cpu)
pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
out = os.path.join(run, "mapper"); os.makedirs(out, exist_ok=True)
if mapper == "incremental":
    recs = pycolmap.incremental_mapping(db, images, out, options=pycolmap.IncrementalPipelineOptions())
else:
    o = pycolmap.GlobalPipelineOptions()
    try:
        o.mapper.global_positioning.use_gpu = False
        o.mapper.bundle_adjustment.ceres.use_gpu = False
    except AttributeError:
        pass
    recs = pycolmap.global_mapping(db, images, out, options=o)
if not recs:
    sys.exit(3)
max(recs.values(), key=lambda r: r.num_reg_images()).write_text(run)
'''


def make_scene(sfm, work):
    """Renders the orbit and the room, composites the turntable photos and writes the masks."""
    gt, room = os.path.join(work, "gt"), os.path.join(work, "room")
    subprocess.run([sfm, "-q", "synth", "--scene", "orbit", "--views", "10", "--width", "640", "--height",
                    "480", "--arc", "60", "-o", gt], check=True)
    subprocess.run([sfm, "-q", "synth", "--scene", "room", "--views", "2", "--width", "640", "--height",
                    "480", "-o", room], check=True)
    background = np.asarray(Image.open(os.path.join(room, "images", "frame_0000.png")).convert("RGB"))
    photos, masks = os.path.join(work, "photos"), os.path.join(work, "masks")
    os.makedirs(photos)
    os.makedirs(masks)
    model = pycolmap.Reconstruction(os.path.join(gt, "sparse"))
    for image in model.images.values():
        k = model.cameras[image.camera_id].calibration_matrix()
        depth = np.load(os.path.join(gt, "depth", image.name.replace(".png", ".npy")))
        h, w = depth.shape
        ys, xs = np.mgrid[0:h, 0:w]
        rays = np.linalg.inv(k) @ np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5, np.ones(h * w)])
        world_from_cam = image.cam_from_world().inverse().matrix()
        world = (world_from_cam[:, :3] @ (rays * depth.ravel())).T + world_from_cam[:, 3]
        obj = ((depth.ravel() > 0) & (world[:, 2] > 0.02) & (np.hypot(world[:, 0], world[:, 1]) < 2.0))
        obj = obj.reshape(h, w)
        photo = np.asarray(Image.open(os.path.join(gt, "images", image.name)).convert("RGB"))
        out = background.copy()
        out[obj] = photo[obj]
        Image.fromarray(out).save(os.path.join(photos, image.name))
        Image.fromarray((obj * 255).astype(np.uint8)).save(os.path.join(masks, image.name + ".png"))
    return gt, photos, masks


def score(sfm, model, gt):
    r = subprocess.run([sfm, "eval", model, "--gt", gt], capture_output=True, text=True)
    if r.returncode != 0:
        return None
    return json.loads(r.stdout)["poses"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default="target/bench-turntable")
    ap.add_argument("--sfm", default="target/release/sfm")
    args = ap.parse_args()
    shutil.rmtree(args.work, ignore_errors=True)
    os.makedirs(args.work)
    gt, photos, masks = make_scene(args.sfm, args.work)
    rows = []
    for method in ("sfm", "colmap-incremental", "colmap-global"):
        for masked in (True, False):
            run = os.path.join(args.work, f"{method}-{'masks' if masked else 'none'}")
            os.makedirs(run)
            start = time.time()
            if method == "sfm":
                cmd = [args.sfm, "-q", "init", run, "--photos", photos] + (["--masks", masks] if masked else [])
            else:
                cmd = [sys.executable, "-c", COLMAP, photos, run, masks if masked else "",
                       method.split("-")[1]]
            code = subprocess.run(cmd, capture_output=True).returncode
            seconds = time.time() - start
            poses = score(args.sfm, run, gt) if code == 0 else None
            rows.append((method, masked, seconds, poses))
    print("| method | masks | time (s) | registered | AUC@5 / @10 | rotation median (°) |")
    print("|---|---|---|---|---|---|")
    for method, masked, seconds, p in rows:
        if p is None:
            print(f"| {method} | {'yes' if masked else 'no'} | {seconds:.1f} | no model | | |")
        else:
            print(f"| {method} | {'yes' if masked else 'no'} | {seconds:.1f} | {p['registered']}/10 | "
                  f"{p['auc'][0]:.3f} / {p['auc'][1]:.3f} | {p['rotation_median_deg']:.3f} |")


if __name__ == "__main__":
    main()
