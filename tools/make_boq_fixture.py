#!/usr/bin/env python3
"""BoQ fixture from the OFFICIAL module (amaralibey/Bag-of-Queries, src/boq.py), read from
a checkout at run time (nothing of it is copied here).

magvlaq's BoQ projects tokens with a Linear instead of BoQ's Conv3x3 (LiDAR tokens lie on
no grid); a Conv3x3 whose off-centre taps are zero IS that Linear, so the official module
with those taps zeroed is the reference. Usage:
    python3 tools/make_boq_fixture.py BOQ_CHECKOUT OUT_DIR   (torch, safetensors)
"""
import sys

import torch


def main():
    repo, out = sys.argv[1], sys.argv[2]
    sys.path.insert(0, repo)
    from src.boq import BoQ
    from safetensors.torch import save_file

    torch.manual_seed(0)
    B, C_IN, H, W, D, Q, L, ROWS = 2, 12, 2, 3, 64, 3, 2, 2
    boq = BoQ(in_channels=C_IN, proj_channels=D, num_queries=Q, num_layers=L, row_dim=ROWS).eval()
    with torch.no_grad():
        centre = boq.proj_c.weight[:, :, 1, 1].clone()
        boq.proj_c.weight.zero_()
        boq.proj_c.weight[:, :, 1, 1] = centre
    x = torch.randn(B, C_IN, H, W)
    with torch.no_grad():
        y, _ = boq(x)
    t = {"x": x, "out": y, "proj.weight": centre, "proj.bias": boq.proj_c.bias,
         "norm_input.weight": boq.norm_input.weight, "norm_input.bias": boq.norm_input.bias,
         "fc.weight": boq.fc.weight, "fc.bias": boq.fc.bias}
    for i, blk in enumerate(boq.boqs):
        p = f"blocks.{i}"
        enc = blk.encoder
        for name, mha in [("enc_attn", enc.self_attn), ("self_attn", blk.self_attn), ("cross_attn", blk.cross_attn)]:
            t[f"{p}.{name}.in_proj_weight"] = mha.in_proj_weight
            t[f"{p}.{name}.in_proj_bias"] = mha.in_proj_bias
            t[f"{p}.{name}.out_proj.weight"] = mha.out_proj.weight
            t[f"{p}.{name}.out_proj.bias"] = mha.out_proj.bias
        for name, mod in [("linear1", enc.linear1), ("linear2", enc.linear2), ("norm1", enc.norm1), ("norm2", enc.norm2),
                          ("norm_q", blk.norm_q), ("norm_out", blk.norm_out)]:
            t[f"{p}.{name}.weight"] = mod.weight
            t[f"{p}.{name}.bias"] = mod.bias
        t[f"{p}.queries"] = blk.queries
    save_file({k: v.detach().contiguous().float() for k, v in t.items()}, f"{out}/boq.safetensors")
    print(f"wrote {len(t)} tensors to {out}/boq.safetensors")


if __name__ == "__main__":
    main()
