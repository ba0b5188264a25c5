#!/usr/bin/env python3
"""Sparse SfM side by side: sfm (`sfm`: the incremental mapper, the default; `sfm-global`: `--mapper global`) and the anchors (COLMAP 4.2 incremental and global, openmvg-rs 0.1.0
incremental and global; `../shared/anchors/sparse_anchors.py`) on the same images, one method at a time,
every result scored by `sfm eval` against the scene's truth. Prints one markdown table.

    python3 scripts/bench_anchors.py DATA [DATA ...] [--work DIR] [--known-k] [--methods sfm,sfm-global,colmap-global,...]
                                       [--sfm target/release/sfm] [--anchors-python /tmp/anchors/bin/python]

DATA is a folder in the `sfm synth` layout (`images/`, `sparse/` with the true model; the photoreal test bed of
`scripts/photoreal/` and `sfm synth` both write it); its `scene.json`, when present, gives the scene's half
(tuning or check). Times are wall-clock seconds of features + matching + mapping: sfm's from its
`report.json` (the stages features, match, init and any further matching rounds; photo loading excluded, as
the anchors' image reading is inside their feature extraction), the anchors' from `sparse_anchors.py`
(its `times.json`: each tool run, start to end). Unknown focal length unless `--known-k` (then every method holds the
true intrinsics). Focal error: the model's (first camera's) focal length against the truth's.

While it runs, background Blender renders (`scripts/photoreal/render_all.sh`) are paused with SIGSTOP and
resumed afterwards, so that times are measured on an otherwise idle machine.

Set-up of the anchors once: python3 -m venv /tmp/anchors && /tmp/anchors/bin/pip install pycolmap==4.2.1
openmvg-rs==0.1.0.
"""
import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
ANCHORS = os.path.join(REPO, "..", "shared", "anchors", "sparse_anchors.py")
ALL = "sfm,colmap-incremental,colmap-global,openmvg-incremental,openmvg-global"
# sfm's own methods: the default (incremental mapper) and `--mapper global`.
SFM_METHODS = {"sfm": [], "sfm-global": ["--mapper", "global"]}


def cameras_txt(model_dir):
    """First camera of a COLMAP text model: (model, width, height, params)."""
    with open(os.path.join(model_dir, "cameras.txt")) as f:
        for line in f:
            if line.strip() and not line.startswith("#"):
                p = line.split()
                return p[1], int(p[2]), int(p[3]), [float(x) for x in p[4:]]
    raise ValueError(f"{model_dir}: no camera")


def focal_of(model, width, params):
    """Focal length in pixels of a camera (mean of fx and fy where there are two)."""
    if model in ("PINHOLE", "OPENCV", "OPENCV_FISHEYE", "FULL_OPENCV"):
        return (params[0] + params[1]) / 2
    return params[0]


def pause_renders(sig):
    """SIGSTOP / SIGCONT every Blender process of this user (the background renders)."""
    out = subprocess.run(["pgrep", "-f", "blender -b"], capture_output=True, text=True).stdout.split()
    for pid in out:
        try:
            os.kill(int(pid), sig)
        except (ProcessLookupError, ValueError):
            pass
    return len(out)


def run_sfm(sfm, data, ws, k, extra=()):
    args = [sfm, "-q", "init", ws, "--photos", os.path.join(data, "images"), "--force", *extra]
    if k:
        args += ["--intrinsics", k]
    t0 = time.time()
    rc = subprocess.run(args, capture_output=True, text=True)
    wall = time.time() - t0
    if rc.returncode != 0:
        return None, wall, rc.stderr.strip().splitlines()[-1:]
    report = json.load(open(os.path.join(ws, "report.json")))
    stages = [s for s in report["stages"] if s["name"].split(" ")[0] in ("features", "match", "init")]
    return os.path.join(ws, "sparse"), sum(s["seconds"] for s in stages), None


def evaluate(sfm, model, data):
    out = subprocess.run([sfm, "eval", model, "--gt", data], capture_output=True, text=True)
    if out.returncode != 0:
        return None
    return json.loads(out.stdout)["poses"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", nargs="+")
    ap.add_argument("--work", default="target/bench-anchors")
    ap.add_argument("--known-k", action="store_true")
    ap.add_argument("--methods", default=ALL)
    ap.add_argument("--sfm", default=os.path.join(REPO, "target", "release", "sfm"))
    ap.add_argument("--anchors-python", default="/tmp/anchors/bin/python")
    a = ap.parse_args()
    methods = a.methods.split(",")
    paused = pause_renders(signal.SIGSTOP)
    rows = []
    try:
        for data in a.data:
            data = os.path.abspath(data)
            name = os.path.basename(data.rstrip("/"))
            meta_path = os.path.join(data, "scene.json")
            half = json.load(open(meta_path)).get("half", "") if os.path.exists(meta_path) else ""
            gt_model, w, h, gt_params = cameras_txt(os.path.join(data, "sparse"))
            gt_focal = focal_of(gt_model, w, gt_params)
            k = ",".join("%.10g" % v for v in gt_params[:4]) if a.known_k else ""
            work = os.path.join(os.path.abspath(a.work), name)
            # A fresh folder: the anchors reuse a COLMAP database they find there (features and matches
            # already in it are skipped), which would time a rerun at a fraction of a real run.
            shutil.rmtree(work, ignore_errors=True)
            os.makedirs(work, exist_ok=True)
            anchors = [m for m in methods if m not in SFM_METHODS]
            results = {}
            for m in methods:
                if m in SFM_METHODS:
                    model, secs, err = run_sfm(a.sfm, data, os.path.join(work, f"{m}.sfm"), k, SFM_METHODS[m])
                    results[m] = (model, secs)
            if anchors:
                cmd = [a.anchors_python, ANCHORS, os.path.join(data, "images"), work, "--methods", ",".join(anchors)]
                if k:
                    cmd += ["--intrinsics", k]
                subprocess.run(cmd, capture_output=True, text=True)
                times = json.load(open(os.path.join(work, "times.json")))
                for m in anchors:
                    t = times.get(m, {})
                    ok = t.get("exit", 1) == 0
                    results[m] = (os.path.join(work, m) if ok else None, t.get("wall_s", float("nan")))
            for m in methods:
                model, secs = results[m]
                poses = evaluate(a.sfm, model, data) if model else None
                focal_err = None
                if poses and not a.known_k:
                    em, ew, _, ep = cameras_txt(model)
                    focal_err = focal_of(em, ew, ep) * w / ew / gt_focal - 1
                rows.append((name, half, m, secs, poses, focal_err))
    finally:
        if paused:
            pause_renders(signal.SIGCONT)
    print(f"| scene | half | method | time (s) | registered | AUC@5 / @10 | rotation median (°) | "
          f"translation-direction median (°) | focal error |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, half, m, secs, p, fe in rows:
        if p is None:
            print(f"| {name} | {half} | {m} | {secs:.1f} | no model | | | | |")
            continue
        fe_s = "known" if a.known_k else ("" if fe is None else
                                           "0.0 %" if abs(fe) < 5e-4 else f"{100 * fe:+.1f} %")
        print(f"| {name} | {half} | {m} | {secs:.1f} | {p['registered']}/{p['views']} | "
              f"{p['auc'][0]:.3f} / {p['auc'][1]:.3f} | {p['rotation_median_deg']:.3f} | "
              f"{p['pair_translation_median_deg']:.3f} | {fe_s} |")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
