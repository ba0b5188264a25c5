#!/usr/bin/env python3
"""PyTorch reference numbers for the candle layers of sfm-deepsfm (crates/deepsfm/tests/layers.rs):
conv3d, 3-D average and adaptive pooling, bilinear resize (align_corners=False), grid_sample (bilinear and
nearest, zeros, align_corners=True), GroupNorm and BatchNorm (eval) on 5-D tensors. Small random inputs,
seeded; run on a dev machine with torch (not in CI):

    /tmp/torchenv/bin/python scripts/deepsfm/layers.py
"""
import os

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

torch.manual_seed(0)
t = {}
x = torch.randn(1, 5, 9, 6, 7)
w = torch.randn(4, 5, 7, 3, 3) * 0.1
b = torch.randn(4)
t["conv3d.x"], t["conv3d.w"], t["conv3d.b"] = x, w, b
t["conv3d.y"] = F.conv3d(x, w, b, padding=(3, 1, 1))
w2 = torch.randn(3, 5, 3, 3) * 0.2
x2 = torch.randn(2, 5, 11, 13)
t["conv2d.x"], t["conv2d.w"] = x2, w2
t["conv2d.y_s2"] = F.conv2d(x2, w2, stride=2, padding=1)
t["conv2d.y_d2"] = F.conv2d(x2, w2, padding=2, dilation=2)
p = torch.randn(1, 3, 17, 9, 11)
t["pool.x"] = p
t["pool.avg422"] = F.avg_pool3d(p, (4, 2, 2), (4, 2, 2))
t["pool.avg2"] = F.avg_pool3d(p, 2)
q = torch.randn(1, 3, 62, 3, 5)
t["adaptive.x"] = q
t["adaptive.y"] = F.adaptive_avg_pool3d(q, (16, 1, 1))
r = torch.randn(1, 4, 7, 10)
t["resize.x"] = r
t["resize.up"] = F.interpolate(r, (30, 41), mode="bilinear", align_corners=False)
t["resize.down"] = F.interpolate(r, (3, 4), mode="bilinear", align_corners=False)
img = torch.randn(1, 3, 8, 9)
grid = torch.rand(1, 5, 6, 2) * 2.6 - 1.3  # some samples outside [-1, 1]
t["grid.img"], t["grid.grid"] = img, grid
t["grid.bilinear"] = F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
t["grid.nearest"] = F.grid_sample(img, grid, mode="nearest", padding_mode="zeros", align_corners=True)
g = torch.randn(2, 16, 3, 4, 5)
gw, gb = torch.randn(16), torch.randn(16)
t["gn.x"], t["gn.w"], t["gn.b"] = g, gw, gb
t["gn.y"] = F.group_norm(g, 8, gw, gb, eps=1e-5)
rm, rv = torch.randn(16), torch.rand(16) + 0.5
t["bn.mean"], t["bn.var"] = rm, rv
t["bn.y"] = F.batch_norm(g, rm, rv, gw, gb, training=False, eps=1e-5)
out = os.path.join(os.path.dirname(__file__), "../../crates/deepsfm/tests/fixtures/layers.safetensors")
save_file({k: v.contiguous() for k, v in t.items()}, out, metadata={"torch": torch.__version__})
print(out, len(t), "tensors")
