#!/usr/bin/env python3
"""Re-saves an official DeepSFM checkpoint (any PyTorch version, including the legacy pre-1.6 format that
candle cannot read) as safetensors with the bare official keys, for `sfm weights convert`.

    pip install torch safetensors
    python scripts/deepsfm/convert_checkpoint.py depth.pth.tar depth.safetensors
    python scripts/deepsfm/convert_checkpoint.py pose.pth.tar pose.safetensors
    sfm weights convert --depth depth.safetensors --pose pose.safetensors -o official.safetensors
"""
import sys

import torch
from safetensors.torch import save_file


def main():
    src, dst = sys.argv[1], sys.argv[2]
    ckpt = torch.load(src, map_location="cpu", weights_only=False)
    state = ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else ckpt
    out = {}
    for k, v in state.items():
        if k.endswith("num_batches_tracked"):
            continue
        k = k[len("module."):] if k.startswith("module.") else k
        out[k] = v.detach().float().contiguous()
    save_file(out, dst)
    print(f"{dst}: {len(out)} tensors")


if __name__ == "__main__":
    main()
