#!/usr/bin/env python3
"""The GPS prior (`--gps-prior`) against georeferencing alone, on scenes with ground truth (the `sfm synth`
layout: images/, sparse/ with the true model; world z up, metres), with GPS made from the true camera
centres plus Gaussian noise and written into each photo's EXIF as a phone would.

For each scene and noise level, `sfm init` runs with `--gps-prior off` and with `--gps-prior SIGMA` (SIGMA
= the noise, as a user who knows their receiver would set it, and the default 5 m), focal length unknown.
The table gives, against the truth in the same ENU frame (absolute, not after an alignment): the RMS
distance of the registered camera centres, the median rotation error, and the time.

    python3 scripts/bench_gps_prior.py /work/photoreal/drone_survey ... [--noise 0.5,2] [--seed 1]

Needs Pillow (JPEG with EXIF) and target/release/sfm.
"""
import argparse
import json
import math
import os
import random
import shutil
import subprocess
import tempfile
import time

from PIL import Image

SFM = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "target", "release", "sfm")
A, F = 6378137.0, 1 / 298.257223563  # WGS84
E2 = F * (2 - F)
ORIGIN = (47.0, 8.0, 400.0)


def ecef(lat, lon, h):
    la, lo = math.radians(lat), math.radians(lon)
    n = A / math.sqrt(1 - E2 * math.sin(la) ** 2)
    return ((n + h) * math.cos(la) * math.cos(lo), (n + h) * math.cos(la) * math.sin(lo),
            (n * (1 - E2) + h) * math.sin(la))


def geodetic(x, y, z):
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1 - E2))
    for _ in range(10):
        n = A / math.sqrt(1 - E2 * math.sin(lat) ** 2)
        h = p / math.cos(lat) - n
        lat = math.atan2(z, p * (1 - E2 * n / (n + h)))
    return math.degrees(lat), math.degrees(lon), h


def enu_axes(lat, lon):
    la, lo = math.radians(lat), math.radians(lon)
    e = (-math.sin(lo), math.cos(lo), 0.0)
    n = (-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la))
    u = (math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la))
    return e, n, u


def enu_to_geodetic(origin, p):
    o = ecef(*origin)
    e, n, u = enu_axes(origin[0], origin[1])
    x = [o[k] + p[0] * e[k] + p[1] * n[k] + p[2] * u[k] for k in range(3)]
    return geodetic(*x)


def geodetic_to_enu(origin, g):
    o, x = ecef(*origin), ecef(*g)
    d = [x[k] - o[k] for k in range(3)]
    return [sum(d[k] * axis[k] for k in range(3)) for axis in enu_axes(origin[0], origin[1])]


def quat_to_matrix(w, x, y, z):
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]


def read_images(path):
    """name -> (R cam_from_world, centre)."""
    out = {}
    with open(path) as f:
        lines = [l for l in f if not l.startswith("#")]
    for line in lines[::2]:
        v = line.split()
        if len(v) < 10:
            continue
        r = quat_to_matrix(*map(float, v[1:5]))
        t = list(map(float, v[5:8]))
        c = [-sum(r[i][k] * t[i] for i in range(3)) for k in range(3)]
        out[v[9]] = (r, c)
    return out


def rotation_error_deg(a, b):
    tr = sum(a[i][k] * b[i][k] for i in range(3) for k in range(3))
    return math.degrees(math.acos(max(-1.0, min(1.0, (tr - 1) / 2))))


def dms(v):
    v = abs(v)
    d = int(v)
    m = int((v - d) * 60)
    return (d, m, (v - d - m / 60) * 3600)


def write_photos(scene, truth, noise_m, seed, out):
    rng = random.Random(seed)
    os.makedirs(out, exist_ok=True)
    for name, (_, c) in truth.items():
        p = [c[k] + rng.gauss(0, noise_m) for k in range(3)]
        lat, lon, h = enu_to_geodetic(ORIGIN, p)
        exif = Image.Exif()
        g = exif.get_ifd(0x8825)
        g[1], g[2] = ("N" if lat >= 0 else "S"), dms(lat)
        g[3], g[4] = ("E" if lon >= 0 else "W"), dms(lon)
        g[5], g[6] = 0, round(h, 3)
        Image.open(os.path.join(scene, "images", name)).convert("RGB").save(
            os.path.join(out, os.path.splitext(name)[0] + ".jpg"), exif=exif, quality=95)


def score(ws, truth):
    geo = json.load(open(os.path.join(ws, "georeference.json")))
    origin = (geo["origin_latitude_deg"], geo["origin_longitude_deg"], geo["origin_height_m"])
    est = read_images(os.path.join(ws, "sparse", "images.txt"))
    sq, rot = [], []
    for name, (r, c) in est.items():
        r_true, c_true = truth[os.path.splitext(name)[0] + ".png"]
        c_ours = geodetic_to_enu(ORIGIN, enu_to_geodetic(origin, c))
        sq.append(sum((c_ours[k] - c_true[k]) ** 2 for k in range(3)))
        rot.append(rotation_error_deg(r, r_true))
    rot.sort()
    return len(est), math.sqrt(sum(sq) / len(sq)), rot[len(rot) // 2], geo["rms_m"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--noise", default="0.5,2", help="GPS noise per axis, metres, comma-separated")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    print("| scene (views) | GPS noise | prior | registered | centre RMS vs truth | median rotation error | "
          "RMS from GPS | init time |")
    print("|---|---|---|---|---|---|---|---|")
    for scene in args.scenes:
        truth = read_images(os.path.join(scene, "sparse", "images.txt"))
        name = os.path.basename(os.path.normpath(scene))
        for noise in map(float, args.noise.split(",")):
            tmp = tempfile.mkdtemp(prefix="gps-")
            photos = os.path.join(tmp, "photos")
            write_photos(scene, truth, noise, args.seed, photos)
            for prior in ("off", f"{noise:g}", "5"):
                if prior == "5" and noise == 5:
                    continue
                ws = os.path.join(tmp, "ws-" + prior)
                t = time.time()
                subprocess.run([SFM, "-q", "init", ws, "--photos", photos, "--gps-prior", prior], check=True)
                secs = time.time() - t
                try:
                    n, rms, rot, from_gps = score(ws, truth)
                    print(f"| {name} ({len(truth)}) | {noise:g} m | {prior} | {n} | {rms:.3f} m | {rot:.3f}° | "
                          f"{from_gps:.3f} m | {secs:.1f} s |", flush=True)
                except FileNotFoundError:
                    print(f"| {name} ({len(truth)}) | {noise:g} m | {prior} | – | not georeferenced | | | "
                          f"{secs:.1f} s |", flush=True)
            shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
