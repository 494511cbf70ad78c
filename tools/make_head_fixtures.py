#!/usr/bin/env python3
"""Fixtures for magvlaq-model's head tests, produced by the OFFICIAL MAG-VLAQ PyTorch
modules (VLAQ from network_mm/vlaq.py, DeltaQ from network_mm/ode_cq.py, the ODE fusion
FuseBlockToShallow/DiffBlock/FCODE, GeM from network/image_pooling.py, and the q-bias
clamp MM._stabilize_q_bias), run on tiny random inputs.

Usage: python3 tools/make_head_fixtures.py MAG_VLAQ_CHECKOUT OUT_DIR
Needs torch, torchdiffeq, safetensors. The checkout is read at run time only; nothing of
it is copied into this repository. Output: OUT_DIR/head.safetensors (< 50 KB).
"""
import sys
import types

import torch


def load_method(path, cls, name):
    """The official method's code, compiled from the file at run time (importing mm.py
    drags in torchvision and the encoders)."""
    import ast

    tree = ast.parse(open(path).read())
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name == cls:
            for item in node.body:
                if isinstance(item, ast.FunctionDef) and item.name == name:
                    module = ast.Module(body=[item], type_ignores=[])
                    scope = {"torch": torch}
                    exec(compile(module, path, "exec"), scope)
                    return scope[name]
    raise SystemExit(f"{cls}.{name} not found in {path}")


def main():
    repo, out = sys.argv[1], sys.argv[2]
    sys.path.insert(0, repo)
    from network_mm.vlaq import VLAQ
    from network_mm.ode_cq import DeltaQ
    from network_mm.fuse_block_toshallow import FuseBlockToShallow
    from network.image_pooling import GeM
    from safetensors.torch import save_file

    torch.manual_seed(0)
    t = {}
    B, N, C, S, D, OUT, R = 2, 5, 6, 4, 4, 5, 3

    # --- VLAQ (dense path) with a token projection and a query bias.
    vlaq = VLAQ(n_queries=S, query_dim=D, token_dim=C, dropout=0.0, norm=True, out_dim=OUT).eval()
    tokens = torch.randn(B, N, C)
    q_bias = 0.1 * torch.randn(B, S, D)
    with torch.no_grad():
        t["vlaq.out"] = vlaq(tokens, q_bias=q_bias)
        t["vlaq.out_nobias"] = vlaq(tokens)
    t["vlaq.tokens"] = tokens
    t["vlaq.q_bias"] = q_bias
    t["vlaq.token_proj.weight"] = vlaq.token_proj.weight.detach()
    t["vlaq.token_proj.bias"] = vlaq.token_proj.bias.detach()
    t["vlaq.q_k"] = vlaq.q_k.detach()
    t["vlaq.out_proj.weight"] = vlaq.out_proj.weight.detach()
    t["vlaq.out_proj.bias"] = vlaq.out_proj.bias.detach()

    # --- DeltaQ with a non-zero gate, then the reference's scale-and-clamp.
    dq = DeltaQ(C=C, S=S, D=D, r=R, alpha_init=0.5, alpha_learn=True).eval()
    e_fuse = 3.0 * torch.randn(B, C)
    stabilize = load_method(f"{repo}/network_mm/mm.py", "MM", "_stabilize_q_bias")
    fake = types.SimpleNamespace(args=types.SimpleNamespace(ode_cq_bias_scale=0.1, ode_cq_max_ratio=0.2), vlaq=vlaq, delta_q=dq)
    with torch.no_grad():
        raw = dq(e_fuse)
        t["deltaq.raw"] = raw
        t["deltaq.out"] = stabilize(fake, raw)
        # A larger gate so the clamp bites.
        dq.alpha.fill_(50.0)
        raw_big = dq(e_fuse)
        t["deltaq.out_big"] = stabilize(fake, raw_big)
        dq.alpha.fill_(0.5)
    t["deltaq.e_fuse"] = e_fuse
    t["deltaq.w_down.weight"] = dq.w_down.weight.detach()
    t["deltaq.w_down.bias"] = dq.w_down.bias.detach()
    t["deltaq.w_up_q.weight"] = dq.w_up_q.weight.detach()
    t["deltaq.w_up_q.bias"] = dq.w_up_q.bias.detach()

    # --- ODE fusion: deep-to-shallow, Euler step 0.1, dx/dt = ReLU(Wx + b).
    args = types.SimpleNamespace(diff_type="fcode@relu", diff_direction="backward", odeint_method="euler", odeint_size=0.1, tol=1e-3, fuse_summary_mode="mean")
    fuse = FuseBlockToShallow(dims=[C, C, C], img_dims=[C, C, C], vox_dims=[C, C, C], bev_dims=[C, C, C], args=args).eval()
    summaries = [torch.randn(B, C) for _ in range(3)]
    with torch.no_grad():
        t["fusion.out"] = fuse.forward_state(summaries)
    for i, s in enumerate(summaries):
        t[f"fusion.m{i}"] = s
        fc = fuse.blocks[i].blocks[0].func.func.fc
        t[f"fusion.blocks.{i}.weight"] = fc.weight.detach()
        t[f"fusion.blocks.{i}.bias"] = fc.bias.detach()

    # --- GeM over a token grid (the reference pools [B, C, H, W]).
    gem = GeM(p=3).eval()
    grid = torch.rand(B, C, 2, 3) * 2.0 - 0.5
    with torch.no_grad():
        t["gem.out"] = gem(grid)
    t["gem.grid"] = grid

    save_file({k: v.contiguous().float() for k, v in t.items()}, f"{out}/head.safetensors")
    print(f"wrote {len(t)} tensors to {out}/head.safetensors")


if __name__ == "__main__":
    main()
