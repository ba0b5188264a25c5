"""Exports the keypoints and descriptors of a COLMAP database to sfm feature files (NAME.sift)."""
import math
import os
import sqlite3
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from sfm_features_file import write_sift  # noqa: E402

db, out = sys.argv[1], sys.argv[2]
con = sqlite3.connect(db)
names = dict(con.execute("SELECT image_id, name FROM images"))
for image_id, rows, cols, data in con.execute("SELECT image_id, rows, cols, data FROM keypoints"):
    kp = np.frombuffer(data, dtype=np.float32).reshape(rows, cols)
    (drows, ddata), = con.execute("SELECT rows, data FROM descriptors WHERE image_id = ?", (image_id,))
    desc = np.frombuffer(ddata, dtype=np.uint8).reshape(drows, 128)
    # COLMAP keypoints: x, y, a11, a12, a21, a22 (affine shape), pixel centres at +0.5 like sfm.
    keys = [(r[0], r[1], math.hypot(r[2], r[4]), math.atan2(r[4], r[2])) for r in kp]
    stem = os.path.splitext(names[image_id])[0]
    write_sift(os.path.join(out, stem + ".sift"), keys, desc)
