"""OpenCV SIFT (Debian's python3-opencv) on every image of a folder: writes NAME.sift files and time_s.txt
(mean seconds per image, decoding included). Usage: opencv_features.py IMAGES OUT"""
import os
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from sfm_features_file import write_sift  # noqa: E402

images, out = sys.argv[1], sys.argv[2]
os.makedirs(out, exist_ok=True)
cv2.setNumThreads(2)
sift = cv2.SIFT_create(nfeatures=8192)
names = sorted(os.listdir(images))
total = 0.0
for name in names:
    t = time.perf_counter()
    gray = cv2.imread(os.path.join(images, name), cv2.IMREAD_GRAYSCALE)
    kps, desc = sift.detectAndCompute(gray, None)
    total += time.perf_counter() - t
    # OpenCV pixel centres are at integer coordinates; sfm's at +0.5. OpenCV angles are degrees.
    keys = [(k.pt[0] + 0.5, k.pt[1] + 0.5, k.size / 2.0, np.deg2rad(k.angle)) for k in kps]
    d = np.clip(np.round(desc), 0, 255).astype(np.uint8) if desc is not None else np.zeros((0, 128), np.uint8)
    write_sift(os.path.join(out, os.path.splitext(name)[0] + ".sift"), keys, d)
with open(os.path.join(out, "time_s.txt"), "w") as f:
    f.write(f"{total / len(names):.4f}\n")
print(f"opencv {cv2.__version__}: {total / len(names):.4f} s per image in {images}", file=sys.stderr)
