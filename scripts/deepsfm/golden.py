#!/usr/bin/env python3
"""Golden fixtures for the candle port of the official DeepSFM networks.

Builds the reference PSNet and PoseNet in PyTorch from ../shared/deepsfm/architecture.md (our own code,
written from that spec), fills every tensor with deterministic pseudo-random values that the Rust test
regenerates bit for bit (so the 37M weights need not be committed), runs a tiny input (128x128, the
smallest the spatial pyramid allows) and writes the inputs and every stage's output to
crates/deepsfm/tests/fixtures/golden_{psnet,posenet}.safetensors.

Run on a dev machine, not in CI:
    python3 -m venv /tmp/torchenv && /tmp/torchenv/bin/pip install torch numpy safetensors
    /tmp/torchenv/bin/python scripts/deepsfm/golden.py

Conventions follow architecture.md: grid_sample with align_corners=True and zero padding (bilinear, the
default sampling mode of our port), resizes with align_corners=False, D-CV coordinates rounded to half
pixels, planes at 0.5*64/i, projected depth clamped to [1e-3, max(warped)+10].
"""
import math
import os
import sys

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import save_file

torch.set_num_threads(max(1, os.cpu_count() or 1))
MASK = (1 << 64) - 1


# ---- deterministic values shared with the Rust test (crates/deepsfm/tests/golden.rs) ----
def fnv1a64(s: str) -> int:
    h = 0xCBF29CE484222325
    for b in s.encode():
        h ^= b
        h = (h * 0x100000001B3) & MASK
    return h


def uniform(key: str, n: int) -> np.ndarray:
    """n values in [-1, 1): splitmix64 of (fnv1a64(key) + i), top 24 bits."""
    with np.errstate(over="ignore"):
        z = np.arange(n, dtype=np.uint64) + np.uint64(fnv1a64(key))
        z = z + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    top = (z >> np.uint64(40)).astype(np.float64)
    return (top / float(1 << 24) * 2.0 - 1.0).astype(np.float32)


def fill(name: str, t: torch.Tensor) -> torch.Tensor:
    """The value rule: conv/linear weights uniform with He variance (residual second convs x0.25); norms
    near 1; biases and means small."""
    n = t.numel()
    u = uniform(name, n).reshape(t.shape)
    if name.endswith("running_var"):
        v = 0.75 + 0.25 * u
    elif name.endswith("running_mean") or name.endswith("bias"):
        v = 0.1 * u
    elif t.dim() == 1:  # norm weight
        v = 1.0 + 0.1 * u
    else:
        fan_in = n // t.shape[0]
        v = u * math.sqrt(3.0) * math.sqrt(2.0 / fan_in)
        # The second conv of each residual block is damped so that activations stay O(1) through the
        # 25 blocks (BN runs on fixed statistics here).
        if ".conv2.0.weight" in name or (name.startswith("dres") and ".2.0.weight" in name):
            v = v * 0.25
    return torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32))


# ---- feature extractor (architecture.md section 1) ----
def convbn(cin, cout, k, s, p, d):
    return nn.Sequential(nn.Conv2d(cin, cout, k, s, d if d > 1 else p, d, bias=False), nn.BatchNorm2d(cout))


class BasicBlock(nn.Module):
    def __init__(self, cin, c, stride, down, d):
        super().__init__()
        self.conv1 = nn.Sequential(convbn(cin, c, 3, stride, 1, d), nn.ReLU(inplace=True))
        self.conv2 = convbn(c, c, 3, 1, 1, d)
        self.downsample = nn.Sequential(nn.Conv2d(cin, c, 1, stride, bias=False), nn.BatchNorm2d(c)) if down else None

    def forward(self, x):
        y = self.conv2(self.conv1(x))
        return y + (self.downsample(x) if self.downsample is not None else x)


class Features(nn.Module):
    def __init__(self, pool):
        super().__init__()
        self.pool = pool
        self.firstconv = nn.Sequential(convbn(3, 32, 3, 2, 1, 1), nn.ReLU(inplace=True),
                                       convbn(32, 32, 3, 1, 1, 1), nn.ReLU(inplace=True),
                                       convbn(32, 32, 3, 1, 1, 1), nn.ReLU(inplace=True))
        cin = 32

        def layer(c, blocks, stride, d):
            nonlocal cin
            mods = [BasicBlock(cin, c, stride, stride != 1 or cin != c, d)]
            cin = c
            mods += [BasicBlock(c, c, 1, False, d) for _ in range(blocks - 1)]
            return nn.Sequential(*mods)

        self.layer1 = layer(32, 3, 1, 1)
        self.layer2 = layer(64, 16, 2, 1)
        self.layer3 = layer(128, 3, 1, 1)
        self.layer4 = layer(128, 3, 1, 2)
        for k, s in zip((1, 2, 3, 4), (32, 16, 8, 4)):
            setattr(self, f"branch{k}", nn.Sequential(nn.AvgPool2d(s, s), convbn(128, 32, 1, 1, 0, 1), nn.ReLU(inplace=True)))
        self.lastconv = nn.Sequential(convbn(320, 128, 3, 1, 1, 1), nn.ReLU(inplace=True),
                                      nn.Conv2d(128, 32, 1, 1, 0, bias=False))

    def forward(self, x):
        x = self.firstconv(x)
        x = self.layer1(x)
        raw = self.layer2(x)
        skip = self.layer4(self.layer3(raw))
        size = skip.shape[2:]
        b = [F.interpolate(getattr(self, f"branch{k}")(skip), size, mode="bilinear", align_corners=False) for k in (4, 3, 2, 1)]
        out = self.lastconv(torch.cat([raw, skip] + b, 1))
        return F.avg_pool2d(out, 2, 2) if self.pool else out


# ---- geometry (sections 2.4, 4.3) ----
def sample(img, x, y, h, w):
    """grid_sample, align_corners=True, zeros; coordinates outside [-1, 1] become 2 (zero)."""
    gx = 2.0 * x / (w - 1) - 1.0
    gy = 2.0 * y / (h - 1) - 1.0
    gx = torch.where((gx < -1) | (gx > 1), torch.full_like(gx, 2.0), gx)
    gy = torch.where((gy < -1) | (gy > 1), torch.full_like(gy, 2.0), gy)
    grid = torch.stack([gx, gy], -1).float().unsqueeze(0)  # 1 x P x Q x 2
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def project(points, r, t, k):
    """points: 3 x N (float64). Returns x, y, z_source."""
    xs = r @ points + t[:, None]
    p = k @ xs
    z = p[2].clamp(min=1e-3)
    return p[0] / z, p[1] / z, xs[2]


def d_cv(fr, fs, ds_full, k, r, t, planes, factor=4.0):
    _, c, h, w = fr.shape
    kf = k.clone()
    kf[:2] /= factor
    ki = torch.linalg.inv(kf)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    rays = ki @ torch.stack([u.flatten(), v.flatten(), torch.ones(h * w, dtype=torch.float64)])
    ds = F.interpolate(ds_full, (h, w), mode="bilinear", align_corners=False)
    feats, projs, warps = [], [], []
    for d in planes:
        x, y, z = project(rays * d, r, t, kf)
        x = torch.round(2 * x) / 2
        y = torch.round(2 * y) / 2
        xx, yy = x.view(1, h * w), y.view(1, h * w)
        wf = sample(fs, xx, yy, h, w).view(1, c, h, w)
        wd = sample(ds, xx, yy, h, w).view(1, 1, h, w)
        upper = wd.max() + 10.0
        pz = torch.minimum(z.view(1, 1, h, w).float(), upper).clamp(min=1e-3)
        feats.append(wf)
        projs.append(pz)
        warps.append(wd)
    ref = fr.unsqueeze(2).expand(1, c, len(planes), h, w)
    return torch.cat([ref, torch.stack(feats, 2), torch.stack(projs, 2), torch.stack(warps, 2)], 1)


def p_cv(fr, dr_full, fs, ds_full, k, hyps, factor=8.0):
    _, c, h, w = fr.shape
    kf = k.clone()
    kf[:2] /= factor
    ki = torch.linalg.inv(kf)
    dr = F.interpolate(dr_full, (h, w), mode="bilinear", align_corners=False).double().flatten()
    ds = F.interpolate(ds_full, (h, w), mode="bilinear", align_corners=False)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    pts = ki @ torch.stack([u.flatten(), v.flatten(), torch.ones(h * w, dtype=torch.float64)]) * dr
    xs, ys, zs = [], [], []
    for r, t in hyps:
        x, y, z = project(pts, r, t, kf)
        xs.append(x)
        ys.append(y)
        zs.append(z)
    n = len(hyps)
    x = torch.stack(xs).view(n, h * w)
    y = torch.stack(ys).view(n, h * w)
    wf = sample(fs, x, y, h, w).view(1, c, n, h, w)
    wd = sample(ds, x, y, h, w).view(1, 1, n, h, w)
    upper = wd.max() + 10.0
    pz = torch.minimum(torch.stack(zs).view(1, 1, n, h, w).float(), upper).clamp(min=1e-3)
    ref = fr.unsqueeze(2).expand(1, c, n, h, w)
    return torch.cat([ref, wf, pz, wd], 1)


def euler_sxyz(a):
    cx, sx = math.cos(a[0]), math.sin(a[0])
    cy, sy = math.cos(a[1]), math.sin(a[1])
    cz, sz = math.cos(a[2]), math.sin(a[2])
    rx = torch.tensor([[1, 0, 0], [0, cx, -sx], [0, sx, cx]], dtype=torch.float64)
    ry = torch.tensor([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]], dtype=torch.float64)
    rz = torch.tensor([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]], dtype=torch.float64)
    return rz @ ry @ rx


# ---- PSNet (section 3) ----
def convbn3(cin, cout):
    return nn.Sequential(nn.Conv3d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm3d(cout))


class PSNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.feature_extraction = Features(False)
        specs = [(33, 128, 1), (128, 128, 2), (128, 128, 4), (128, 96, 8), (96, 64, 16), (64, 32, 1), (32, 1, 1)]
        self.convs = nn.Sequential(*[nn.Sequential(nn.Conv2d(a, b, 3, 1, d, d, bias=False), nn.LeakyReLU(0.1, inplace=True)) for a, b, d in specs])
        self.n_dres0 = nn.Sequential(convbn3(66, 32), nn.ReLU(inplace=True), convbn3(32, 32), nn.ReLU(inplace=True))
        for i in range(1, 5):
            setattr(self, f"dres{i}", nn.Sequential(convbn3(32, 32), nn.ReLU(inplace=True), convbn3(32, 32)))
        self.classify = nn.Sequential(convbn3(32, 32), nn.ReLU(inplace=True), nn.Conv3d(32, 1, 3, 1, 1, bias=False))

    def forward(self, ref, srcs, src_depths, k, poses):
        fr = self.feature_extraction(ref)
        planes = [0.5 * 64 / (i + 1e-16) for i in range(64)]
        costs = []
        for s, ds, (r, t) in zip(srcs, src_depths, poses):
            vol = d_cv(fr, self.feature_extraction(s), ds, k, r, t, planes)
            c = self.n_dres0(vol)
            for i in range(1, 5):
                c = getattr(self, f"dres{i}")(c) + c
            costs.append(self.classify(c))
        cost = (sum(costs) / len(costs)).squeeze(1)  # 1 x L x h x w
        l, h, w = cost.shape[1:]
        per_plane = cost.view(l, 1, h, w)
        refined = self.convs(torch.cat([fr.expand(l, -1, -1, -1), per_plane], 1)).view(1, l, h, w) + cost

        def regress(c):
            up = F.interpolate(c.unsqueeze(1), (l, ref.shape[2], ref.shape[3]), mode="trilinear", align_corners=False).squeeze(1)
            p = F.softmax(up, 1)
            idx = torch.arange(l, dtype=p.dtype).view(1, l, 1, 1)
            return 0.5 * 64 / ((p * idx).sum(1, keepdim=True) + 1e-16)

        return {"features": fr, "cost": cost, "cost_refined": refined, "depth0": regress(cost), "depth": regress(refined)}


# ---- PoseNet (section 4) ----
def cg(cin, cout, k, p):
    return nn.Sequential(nn.Conv3d(cin, cout, k, 1, p, bias=True), nn.GroupNorm(8, cout))


def c3(cin, cout, k, p):
    return nn.Sequential(nn.Conv3d(cin, cout, k, 1, p, bias=True))


K7, P7 = (7, 3, 3), (3, 1, 1)


class PoseNet(nn.Module):
    def __init__(self):
        super().__init__()
        lr = lambda: nn.LeakyReLU(0.01, inplace=True)  # noqa: E731
        self.feature_extraction = Features(True)
        self.n_dres0 = nn.Sequential(cg(66, 32, K7, P7), lr(), c3(32, 64, K7, P7), lr(), nn.AvgPool3d((4, 2, 2), (4, 2, 2)), cg(64, 128, 3, 1), lr())
        self.n_dres0_trans = nn.Sequential(cg(66, 64, K7, P7), lr(), nn.AvgPool3d((4, 2, 2), (4, 2, 2)), cg(64, 128, 3, 1), lr())
        for i in range(1, 4):
            setattr(self, f"dres{i}", nn.Sequential(c3(128, 128, K7, P7), lr(), cg(128, 128, 3, 1)))
            setattr(self, f"dres{i}_trans", nn.Sequential(cg(128, 128, K7, P7), lr(), cg(128, 128, 3, 1)))
        self.dres4 = nn.Sequential(nn.AvgPool3d(2), c3(128, 128, K7, P7), lr(), cg(128, 128, 3, 1))
        self.dres4_trans = nn.Sequential(cg(128, 128, K7, P7), lr(), cg(128, 128, 3, 1))
        self.classify = nn.Sequential(c3(128, 512, (3, 1, 1), (1, 0, 0)), lr(), nn.AvgPool3d(2), cg(512, 512, 1, 0), lr(), nn.AdaptiveAvgPool3d((16, 1, 1)))
        self.fc = nn.Linear(8192, 1000)
        self.classify_trans = nn.Sequential(cg(128, 512, (3, 1, 1), (1, 0, 0)), lr(), nn.AvgPool3d(2), cg(512, 512, 1, 0), lr(), nn.AdaptiveAvgPool3d((16, 1, 1)))
        self.fc_trans = nn.Linear(8192, 1000)

    def forward(self, ref, ref_depth, srcs, src_depths, k, poses):
        fr = self.feature_extraction(ref)
        vals = [(i - 4.5) * 2.0 / 10.0 for i in range(10)]
        grid = [(a, b, c) for a in vals for b in vals for c in vals]
        tau = float(torch.linalg.norm(poses[0][1]))
        rot_sum, tr_sum = 0, 0
        for s, ds, (r, t) in zip(srcs, src_depths, poses):
            fs = self.feature_extraction(s)
            rot_h, tr_h = [], []
            for g in grid:
                d = euler_sxyz([0.12 * x for x in g])
                rot_h.append((r @ d.T, t))
                dt = torch.tensor([0.27 * x * tau for x in g], dtype=torch.float64)
                tr_h.append((r, t - r @ dt))
            x = self.n_dres0(p_cv(fr, ref_depth, fs, ds, k, rot_h))
            for i in range(1, 4):
                x = getattr(self, f"dres{i}")(x) + x
            x = self.dres4(x) + F.avg_pool3d(x, 2)
            rot = self.classify(x)
            y = self.n_dres0_trans(p_cv(fr, ref_depth, fs, ds, k, tr_h))
            for i in range(1, 5):
                y = getattr(self, f"dres{i}_trans")(y) + y
            tr = self.classify_trans(y)
            rot_sum, tr_sum = rot_sum + rot, tr_sum + tr
        n = len(srcs)
        rot, tr = rot_sum / n, tr_sum / n
        rl = self.fc(rot.flatten(1))
        tl = self.fc_trans(tr.flatten(1))
        angles = torch.tensor([[0.12 * x for x in g] for g in grid], dtype=torch.float32)
        trans = torch.tensor([[0.27 * x * tau for x in g] for g in grid], dtype=torch.float32)
        return {"features": fr, "rotation_branch": rot.flatten(1), "translation_branch": tr.flatten(1),
                "rotation_logits": rl, "translation_logits": tl,
                "angles": F.softmax(rl, 1) @ angles, "translation": F.softmax(tl, 1) @ trans}


def main():
    out_dir = sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__), "../../crates/deepsfm/tests/fixtures")
    torch.manual_seed(0)
    h = w = 128
    k = torch.tensor([[110.0, 0, 63.5], [0, 110.0, 63.5], [0, 0, 1]], dtype=torch.float64)
    inputs = {
        "ref": torch.from_numpy(uniform("input.ref", 3 * h * w).reshape(1, 3, h, w)),
        "src0": torch.from_numpy(uniform("input.src0", 3 * h * w).reshape(1, 3, h, w)),
        "src1": torch.from_numpy(uniform("input.src1", 3 * h * w).reshape(1, 3, h, w)),
        "depth_ref": torch.from_numpy(3.0 + uniform("input.depth_ref", h * w).reshape(1, 1, h, w)),
        "depth_src0": torch.from_numpy(3.0 + uniform("input.depth_src0", h * w).reshape(1, 1, h, w)),
        "depth_src1": torch.from_numpy(3.0 + uniform("input.depth_src1", h * w).reshape(1, 1, h, w)),
    }
    poses = [
        (euler_sxyz([0.01, -0.02, 0.005]), torch.tensor([0.3, 0.02, -0.05], dtype=torch.float64)),
        (euler_sxyz([-0.015, 0.01, 0.0]), torch.tensor([-0.25, 0.05, 0.03], dtype=torch.float64)),
    ]
    meta_inputs = {f"input.{n}": t.contiguous() for n, t in inputs.items()}
    for name, net, fwd in [
        ("psnet", PSNet(), lambda n: n(inputs["ref"], [inputs["src0"], inputs["src1"]], [inputs["depth_src0"], inputs["depth_src1"]], k, poses)),
        ("posenet", PoseNet(), lambda n: n(inputs["ref"], inputs["depth_ref"], [inputs["src0"]], [inputs["depth_src0"]], k, poses[:1])),
    ]:
        sd = net.state_dict()
        with torch.no_grad():
            for key, t in sd.items():
                if key.endswith("num_batches_tracked"):
                    continue
                t.copy_(fill(key, t))
        net.eval()
        with torch.no_grad():
            outs = fwd(net)
        tensors = dict(meta_inputs)
        tensors.update({f"output.{n}": t.float().contiguous() for n, t in outs.items()})
        path = os.path.join(out_dir, f"golden_{name}.safetensors")
        save_file(tensors, path, metadata={"torch": torch.__version__, "generator": "scripts/deepsfm/golden.py"})
        print(path, {n: tuple(t.shape) for n, t in outs.items()})


if __name__ == "__main__":
    main()
