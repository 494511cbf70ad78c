#!/usr/bin/env python3
"""Builds the small fixtures of crates/magvlaq-model/tests/fixtures (run once by a
developer; never needed at build or test time).

Needs torch, transformers (>= 5 renames attention keys in memory; the files written here
use the checkpoint names), safetensors, numpy and Pillow:
    python3 tools/make_dinov2_fixtures.py crates/magvlaq-model/tests/fixtures
    python3 tools/make_dinov2_fixtures.py crates/magvlaq-model/tests/fixtures preprocess
"""
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import save_file
from transformers import (Dinov2Config, Dinov2Model, Dinov2WithRegistersConfig,
                          Dinov2WithRegistersModel)

SEED = 1234
# Tiny models: width 24, 2 heads, 3 blocks, stored position grid 7x7 (image_size 98).
DIM, HEADS, DEPTH, IMAGE_SIZE, PATCH = 24, 2, 3, 98, 14
# Input: batch 2 at 28 x 42 (grid 2 x 3, so the 7 x 7 grid is resized).
INPUT_SHAPE = (2, 3, 28, 42)
TRAINABLE_LAST = 2

RENAMES = [
    (".attention.q_proj.", ".attention.attention.query."),
    (".attention.k_proj.", ".attention.attention.key."),
    (".attention.v_proj.", ".attention.attention.value."),
    (".attention.o_proj.", ".attention.output.dense."),
]


def checkpoint_name(key):
    for old, new in RENAMES:
        key = key.replace(old, new)
    return key


def fuse_swiglu(w):
    """transformers >= 5 holds SwiGLU as gate/up/down; checkpoints hold weights_in =
    cat(gate, up) and weights_out = down."""
    out = {}
    for k, v in w.items():
        if ".mlp.gate_proj." in k:
            out[k.replace("gate_proj", "weights_in")] = torch.cat([v, w[k.replace("gate_proj", "up_proj")]], 0)
        elif ".mlp.down_proj." in k:
            out[k.replace("down_proj", "weights_out")] = v
        elif ".mlp.up_proj." not in k:
            out[k] = v
    return out


def grad_names(model):
    grads = {checkpoint_name(k): p.grad for k, p in model.named_parameters() if p.grad is not None}
    return {"grad." + k: v for k, v in fuse_swiglu(grads).items()}


def bicubic(out):
    g = torch.Generator().manual_seed(SEED)
    grid = torch.randn(1, 3, 37, 37, generator=g)
    t = {"grid": grid[0]}
    for h, w in [(16, 16), (20, 12), (40, 45)]:
        t[f"size_{h}x{w}"] = F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=False)[0]
        t[f"aa_{h}x{w}"] = F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=False,
                                         antialias=True)[0]
    sf = (16 + 0.1) / 37
    t["offset_16x16"] = F.interpolate(grid, scale_factor=(sf, sf), mode="bicubic",
                                      align_corners=False)[0]
    save_file({k: v.contiguous() for k, v in t.items()}, str(out / "bicubic.safetensors"))


def randomize(model, g):
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.2 * torch.randn(p.shape, generator=g))


def family(out, name, registers=False, swiglu=False):
    g = torch.Generator().manual_seed(SEED + len(name))
    common = dict(hidden_size=DIM, num_hidden_layers=DEPTH, num_attention_heads=HEADS,
                  intermediate_size=4 * DIM, image_size=IMAGE_SIZE, patch_size=PATCH,
                  layerscale_value=1.0, layer_norm_eps=1e-6, hidden_act="gelu")
    if registers:
        model = Dinov2WithRegistersModel(Dinov2WithRegistersConfig(num_register_tokens=4, **common))
    else:
        model = Dinov2Model(Dinov2Config(use_swiglu_ffn=swiglu, **common))
    model.eval()
    randomize(model, g)
    weights = {checkpoint_name(k): v.detach().clone().contiguous()
               for k, v in model.state_dict().items()}
    weights = fuse_swiglu(weights)
    if name == "mlp":
        # This family's weights ship only as a torch-hub .pth (zip pickle), to keep the
        # fixtures small and test the .pth path and hub naming.
        torch.save(hub_names(weights), str(out / "mlp.hub.pth"))
    else:
        save_file(weights, str(out / f"{name}.weights.safetensors"))
    trainable = [f"encoder.layer.{i}." for i in range(DEPTH - TRAINABLE_LAST, DEPTH)] + ["layernorm."]
    for k, p in model.named_parameters():
        p.requires_grad_(any(checkpoint_name(k).startswith(t) for t in trainable))
    assert any(p.requires_grad for p in model.parameters())
    x = torch.randn(INPUT_SHAPE, generator=g)
    res = model(pixel_values=x, output_hidden_states=True)
    last = res.last_hidden_state
    r = torch.randn(last.shape, generator=g)
    (last * r).sum().backward()
    io = {"pixel_values": x, "last_hidden_state": last.detach(), "loss_weights": r}
    for i, h in enumerate(res.hidden_states[1:]):
        io[f"block.{i}"] = h.detach()
    io.update(grad_names(model))
    save_file({k: v.contiguous() for k, v in io.items()}, str(out / f"{name}.io.safetensors"))


def hub_names(w):
    """HF checkpoint names -> torch-hub names (qkv fused)."""
    out = {}
    for k, v in w.items():
        if k.startswith("encoder.layer."):
            i, rest = k[len("encoder.layer."):].split(".", 1)
            b = f"blocks.{i}."
            if rest.startswith("attention.attention.query."):
                kind = rest.rsplit(".", 1)[1]
                q, kk, vv = (w[f"encoder.layer.{i}.attention.attention.{n}.{kind}"]
                             for n in ("query", "key", "value"))
                out[f"{b}attn.qkv.{kind}"] = torch.cat([q, kk, vv], 0)
                continue
            if rest.startswith("attention.attention."):
                continue
            rest = (rest.replace("attention.output.dense.", "attn.proj.")
                    .replace("layer_scale1.lambda1", "ls1.gamma")
                    .replace("layer_scale2.lambda1", "ls2.gamma"))
            out[b + rest] = v
        else:
            out[{"embeddings.cls_token": "cls_token", "embeddings.mask_token": "mask_token",
                 "embeddings.position_embeddings": "pos_embed"}.get(k, k)
                .replace("embeddings.patch_embeddings.projection.", "patch_embed.proj.")
                .replace("layernorm.", "norm.")] = v
    return out


def structured_image(h, w):
    """Gradients plus a disc and a bar: deterministic, not noise."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 255 * x / max(w - 1, 1)
    gch = 255 * y / max(h - 1, 1)
    b = 127.5 + 127.5 * np.sin(x / 5.0) * np.cos(y / 7.0)
    disc = (x - w * 0.6) ** 2 + (y - h * 0.4) ** 2 < (min(h, w) * 0.2) ** 2
    r[disc], gch[disc], b[disc] = 250, 30, 40
    bar = (np.abs(x - y * w / h) < 3)
    r[bar], gch[bar], b[bar] = 10, 10, 10
    return np.clip(np.stack([r, gch, b], -1).round(), 0, 255).astype(np.uint8)


IMAGENET = ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225])
MAGVLAQ_LOADER = ([0.5, 0.5, 0.5], [0.22, 0.22, 0.22])


def to_tensor_normalize(arr, mean, std):
    """torchvision ToTensor + Normalize, written out (torchvision need not be installed):
    HWC uint8 -> CHW float32 / 255, then (x - mean) / std in float32."""
    x = torch.from_numpy(arr.copy()).permute(2, 0, 1).contiguous().to(torch.float32).div(255)
    m = torch.tensor(mean, dtype=torch.float32)[:, None, None]
    s = torch.tensor(std, dtype=torch.float32)[:, None, None]
    return x.sub(m).div(s)


def preprocess(out):
    """torchvision's Resize on a PIL image is PIL's Image.resize(size, BILINEAR) (its
    default interpolation; PIL always antialiases)."""
    img = structured_image(75, 100)
    t = {"image": torch.from_numpy(img.copy())}
    for h, w in [(42, 56), (150, 120)]:
        res = np.asarray(Image.fromarray(img).resize((w, h), Image.BILINEAR))
        t[f"bilinear_{h}x{w}"] = torch.from_numpy(res.copy())
    # Noise stresses the fixed-point rounding: non-integer down-, up- and mixed scaling.
    noise = np.random.default_rng(SEED).integers(0, 256, size=(37, 53, 3), dtype=np.uint8)
    t["noise"] = torch.from_numpy(noise.copy())
    for h, w in [(23, 31), (61, 17), (37, 20), (14, 53)]:
        res = np.asarray(Image.fromarray(noise).resize((w, h), Image.BILINEAR))
        t[f"noise_bilinear_{h}x{w}"] = torch.from_numpy(res.copy())
    small = np.asarray(Image.fromarray(img).resize((56, 42), Image.BILINEAR))
    t["imagenet_42x56"] = to_tensor_normalize(small, *IMAGENET)
    t["magvlaq_42x56"] = to_tensor_normalize(small, *MAGVLAQ_LOADER)
    save_file({k: v.contiguous() for k, v in t.items()}, str(out / "preprocess.safetensors"))


def main():
    """Arguments: [out dir] [only: preprocess]."""
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "crates/magvlaq-model/tests/fixtures")
    out.mkdir(parents=True, exist_ok=True)
    if len(sys.argv) > 2 and sys.argv[2] == "preprocess":
        preprocess(out)
        return
    torch.manual_seed(SEED)
    bicubic(out)
    family(out, "mlp")
    family(out, "reg4", registers=True)
    family(out, "swiglu", swiglu=True)
    preprocess(out)


if __name__ == "__main__":
    main()
