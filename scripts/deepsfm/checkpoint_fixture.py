#!/usr/bin/env python3
"""A real PyTorch checkpoint in the official DeepSFM format, for crates/deepsfm/src/nn/checkpoint_tests.rs.

The golden tests (golden.py) regenerate their weights from a hash rule, so none of them reads a file that
`torch.save` wrote. This script builds our PyTorch PSNet (golden.py, written from architecture.md), gives it
PyTorch's own random initialisation and random batch-norm statistics (values the Rust side cannot
regenerate), and saves a part of its state_dict exactly as the official training code does
(`torch.save({'epoch': N, 'state_dict': model.state_dict()})`, zip format, float32, `num_batches_tracked`
kept): the stem and layer1 of `feature_extraction` and the 3D CNN `n_dres0`, `dres1`, `classify`, at the
official shapes (~1 MB). A second file, written the same way, holds an input and PyTorch's output for each
part (eval mode).

Run on a dev machine with torch (not in CI):
    python3 -m venv /tmp/torchenv && /tmp/torchenv/bin/pip install torch numpy safetensors
    /tmp/torchenv/bin/python scripts/deepsfm/checkpoint_fixture.py
"""
import collections
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from golden import PSNet  # noqa: E402

KEPT = ("feature_extraction.firstconv.", "feature_extraction.layer1.", "n_dres0.", "dres1.", "classify.")


def main():
    torch.manual_seed(2020)
    net = PSNet()
    for m in net.modules():
        if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            c = m.num_features
            m.weight.data = torch.rand(c) + 0.5
            m.bias.data = torch.randn(c) * 0.1
            m.running_mean = torch.randn(c) * 0.2
            m.running_var = torch.rand(c) + 0.5
            m.num_batches_tracked = torch.tensor(1234, dtype=torch.long)
    net.eval()
    state = collections.OrderedDict((k, v) for k, v in net.state_dict().items() if k.startswith(KEPT))
    out_dir = os.path.join(os.path.dirname(__file__), "../../crates/deepsfm/tests/fixtures")
    torch.save({"epoch": 10, "state_dict": state}, os.path.join(out_dir, "official_subset.pth.tar"))

    image = torch.rand(1, 3, 64, 96) * 2 - 1
    volume = torch.randn(1, 66, 5, 6, 8)
    with torch.no_grad():
        f = net.feature_extraction
        layer1 = f.layer1(f.firstconv(image))
        x = net.n_dres0(volume)
        x = net.dres1(x) + x
        cost = net.classify(x)
    io = {"image": image, "layer1": layer1, "volume": volume, "cost": cost}
    torch.save(io, os.path.join(out_dir, "official_subset_io.pth"))
    print(len(state), "tensors,", sum(v.numel() for v in state.values()), "values;",
          {k: tuple(v.shape) for k, v in io.items()})


if __name__ == "__main__":
    main()
