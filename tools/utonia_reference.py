#!/usr/bin/env python3
"""Reference forward of Utonia (Point Transformer V3 mode 3, encoder only) written in torch
FROM THE FORMULAS of REFERENCE.md section 4, for parity fixtures of the Rust encoder.

The official code (Pointcept/Utonia) needs spconv, torch-scatter and flash-attn, which
cannot be installed on this machine (no CUDA, no network wheels for spconv's CPU build
here), so this script re-implements each piece from its definition instead:

- serialisation: Morton and Hilbert (Skilling) codes, depth = bit length of (max grid + 1),
  code = (batch << 3 depth) | curve(grid), curves z, z-trans, hilbert, hilbert-trans;
- patches without flash attention: K = min(smallest cloud, patch size); a cloud with
  n > K is padded to ceil(n/K) K and padded slot j copies sorted slot j - K;
- submanifold 3x3x3 convolution, weight [Cout, 3, 3, 3, Cin], offset k = 9a + 3b + c ->
  (a-1, b-1, c-1), gather / matmul / index_add over active voxels;
- 3D RoPE, pre-norm blocks, grid pooling (unique (batch, grid // 2) in lexicographic order,
  segment max of Linear(x), LN, GELU, mean coordinate), stem Linear -> LN -> GELU.

Writes (CI does not run this; the outputs are committed):
  crates/magvlaq-model/tests/fixtures/utonia/tiny.pth          {"config", "state_dict"}
  crates/magvlaq-model/tests/fixtures/utonia/tiny.io.safetensors  inputs, stage outputs,
                                                                  gradients
Usage: python3 tools/utonia_reference.py [--check]
"""

import math
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

OUT = Path(__file__).resolve().parent.parent / "crates/magvlaq-model/tests/fixtures/utonia"
CHANNELS = (18, 18, 36)
DEPTHS = (4, 1, 1)
PATCH = (64, 32, 16)
HEAD_DIM = 18
ORDERS = ("z", "z-trans", "hilbert", "hilbert-trans")
EPS = 1e-5
ROPE_BASE = 10.0
IN_CHANNELS = 9
GRID_SIZE = 0.01


# ---------------------------------------------------------------- serialisation
def morton(g, depth):
    code = 0
    for i in range(depth):
        code |= ((g[0] >> i) & 1) << (3 * i + 2) | ((g[1] >> i) & 1) << (3 * i + 1) | ((g[2] >> i) & 1) << (3 * i)
    return code


def hilbert(g, depth):
    bits = [[(g[d] >> (depth - 1 - b)) & 1 for b in range(depth)] for d in range(3)]
    for b in range(depth):
        for d in range(3):
            if bits[d][b]:
                for lo in range(b + 1, depth):
                    bits[0][lo] ^= 1
            else:
                for lo in range(b + 1, depth):
                    t = bits[0][lo] ^ bits[d][lo]
                    bits[d][lo] ^= t
                    bits[0][lo] ^= t
    code, acc = 0, 0
    for b in range(depth):
        for d in range(3):
            acc ^= bits[d][b]
            code = code << 1 | acc
    return code


def curve_code(curve, g, depth):
    g = [int(v) for v in g]
    if curve.endswith("-trans"):
        g = [g[1], g[0], g[2]]
    return morton(g, depth) if curve.startswith("z") else hilbert(g, depth)


def serialize(curve, grid, batch):
    depth = int(grid.max() + 1).bit_length()
    codes = np.array([(int(b) << (3 * depth)) | curve_code(curve, g, depth) for g, b in zip(grid, batch)], dtype=np.int64)
    order = np.argsort(codes, kind="stable")
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))
    return order, inverse


def patch_layout(order, counts, patch):
    k = min(min(counts), patch)
    gather, scatter = [], np.zeros(len(order), dtype=np.int64)
    start = 0
    for n in counts:
        padded = n if n <= k else -(-n // k) * k
        base = len(gather)
        for j in range(padded):
            pos = j if j < n else j - k
            gather.append(order[start + pos])
            if j < n:
                scatter[order[start + j]] = base + j
        start += n
    return k, np.array(gather, dtype=np.int64), scatter


# ---------------------------------------------------------------- operators
def neighbour_pairs(grid, batch):
    lut = {(int(b), *map(int, g)): i for i, (g, b) in enumerate(zip(grid, batch))}
    pairs = []
    for k in range(27):
        d = (k // 9 - 1, (k // 3) % 3 - 1, k % 3 - 1)
        inp, out = [], []
        for p, (g, b) in enumerate(zip(grid, batch)):
            j = lut.get((int(b), int(g[0]) + d[0], int(g[1]) + d[1], int(g[2]) + d[2]))
            if j is not None:
                inp.append(j)
                out.append(p)
        pairs.append((torch.tensor(inp, dtype=torch.long), torch.tensor(out, dtype=torch.long)))
    return pairs


def subm_conv(x, weight, bias, pairs):
    y = torch.zeros(x.shape[0], weight.shape[0], dtype=x.dtype)
    w = weight.reshape(weight.shape[0], 27, weight.shape[-1])
    for k, (inp, out) in enumerate(pairs):
        if len(inp):
            y = y.index_add(0, out, x[inp] @ w[:, k, :].T)
    return y + bias


def rope(t, coord, inv_freq):
    # t [N, H, D], coord [N, 3]
    m = t.shape[-1] // 3
    outs = []
    for a in range(3):
        ang = coord[:, a : a + 1] * inv_freq[None, :]
        ang = torch.cat([ang, ang], -1)[:, None, :]
        seg = t[..., a * m : (a + 1) * m]
        rot = torch.cat([-seg[..., m // 2 :], seg[..., : m // 2]], -1)
        outs.append(seg * ang.cos() + rot * ang.sin())
    return torch.cat(outs, -1)


def linear(x, sd, key):
    return F.linear(x, sd[key + ".weight"], sd[key + ".bias"])


def norm(x, sd, key):
    return F.layer_norm(x, (x.shape[-1],), sd[key + ".weight"], sd[key + ".bias"], EPS)


def attention(x, sd, key, coord, layout, heads):
    n, c = x.shape
    d = c // heads
    k_size, gather, scatter = layout
    qkv = linear(x, sd, key + ".qkv").reshape(n, 3, heads, d)
    inv = sd[key + ".rope.inv_freq"]
    q, k, v = rope(qkv[:, 0], coord, inv), rope(qkv[:, 1], coord, inv), qkv[:, 2]
    q, k, v = (t[gather].reshape(-1, k_size, heads, d).permute(0, 2, 1, 3) for t in (q, k, v))
    att = torch.softmax((q * d**-0.5) @ k.transpose(-2, -1), -1)
    out = (att @ v).transpose(1, 2).reshape(-1, c)[scatter]
    return linear(out, sd, key + ".proj")


def block(x, sd, key, geo, slot, heads):
    x = x + norm(linear(subm_conv(x, sd[key + ".cpe.0.weight"], sd[key + ".cpe.0.bias"], geo["pairs"]), sd, key + ".cpe.1"), sd, key + ".cpe.2")
    x = x + attention(norm(x, sd, key + ".norm1.0"), sd, key + ".attn", geo["coord_t"], geo["layouts"][slot], heads)
    h = linear(F.gelu(linear(norm(x, sd, key + ".norm2.0"), sd, key + ".mlp.0.fc1")), sd, key + ".mlp.0.fc2")
    return x + h


def geometry(grid, coord, batch, stage):
    counts = [int((batch == b).sum()) for b in range(batch.max() + 1)]
    layouts = []
    for curve in ORDERS:
        order, _ = serialize(curve, grid, batch)
        layouts.append(patch_layout(order, counts, PATCH[stage]))
    return dict(grid=grid, coord=coord, batch=batch, coord_t=torch.tensor(coord, dtype=torch.float32),
                pairs=neighbour_pairs(grid, batch), layouts=layouts)


def pool_geometry(geo):
    child = np.concatenate([geo["batch"][:, None], geo["grid"] // 2], 1)
    keys, cluster = np.unique(child, axis=0, return_inverse=True)
    cluster = cluster.reshape(-1)
    m = len(keys)
    coord = np.zeros((m, 3))
    np.add.at(coord, cluster, geo["coord"].astype(np.float64))
    coord = (coord / np.bincount(cluster, minlength=m)[:, None]).astype(np.float32)
    return keys[:, 1:].astype(np.int64), coord, keys[:, 0].astype(np.int64), torch.tensor(cluster, dtype=torch.long)


def forward(sd, grid, coord, batch, feat):
    x = F.gelu(norm(linear(feat, sd, "embedding.stem.linear"), sd, "embedding.stem.norm"))
    geo = geometry(grid, coord, batch, 0)
    outs = []
    for s in range(len(CHANNELS)):
        if s > 0:
            g, c, b, cluster = pool_geometry(geo)
            h = linear(x, sd, f"enc.enc{s}.down.proj")
            idx = cluster[:, None].expand(-1, h.shape[1])
            pooled = torch.zeros(len(g), h.shape[1]).scatter_reduce(0, idx, h, reduce="amax", include_self=False)
            x = F.gelu(norm(pooled, sd, f"enc.enc{s}.down.norm.0"))
            geo = geometry(g, c, b, s)
        for i in range(DEPTHS[s]):
            x = block(x, sd, f"enc.enc{s}.block{i}", geo, i % len(ORDERS), CHANNELS[s] // HEAD_DIM)
        outs.append((x, geo))
    return outs


# ---------------------------------------------------------------- model and data
def random_state_dict(gen):
    sd = {}

    def lin(key, cin, cout, std):
        sd[key + ".weight"] = torch.randn(cout, cin, generator=gen) * std
        sd[key + ".bias"] = torch.randn(cout, generator=gen) * 0.1

    def ln(key, c):
        sd[key + ".weight"] = 1.0 + 0.2 * torch.randn(c, generator=gen)
        sd[key + ".bias"] = 0.1 * torch.randn(c, generator=gen)

    lin("embedding.stem.linear", IN_CHANNELS, CHANNELS[0], 0.5)
    ln("embedding.stem.norm", CHANNELS[0])
    sd["embedding.mask_token"] = torch.randn(1, CHANNELS[0], generator=gen) * 0.02
    for s, c in enumerate(CHANNELS):
        p = f"enc.enc{s}"
        if s > 0:
            lin(p + ".down.proj", CHANNELS[s - 1], c, 1.0 / math.sqrt(CHANNELS[s - 1]))
            ln(p + ".down.norm.0", c)
        chunk = HEAD_DIM // 3
        inv = 1.0 / (ROPE_BASE ** (torch.arange(0, chunk, 2).float() / chunk))
        for i in range(DEPTHS[s]):
            b = f"{p}.block{i}"
            sd[b + ".cpe.0.weight"] = torch.randn(c, 3, 3, 3, c, generator=gen) * (0.5 / math.sqrt(27 * c))
            sd[b + ".cpe.0.bias"] = torch.randn(c, generator=gen) * 0.1
            lin(b + ".cpe.1", c, c, 1.0 / math.sqrt(c))
            ln(b + ".cpe.2", c)
            ln(b + ".norm1.0", c)
            lin(b + ".attn.qkv", c, 3 * c, 1.0 / math.sqrt(c))
            lin(b + ".attn.proj", c, c, 1.0 / math.sqrt(c))
            sd[b + ".attn.rope.inv_freq"] = inv.clone()
            ln(b + ".norm2.0", c)
            lin(b + ".mlp.0.fc1", c, 4 * c, 1.0 / math.sqrt(c))
            lin(b + ".mlp.0.fc2", 4 * c, c, 0.5 / math.sqrt(4 * c))
    return sd


def surface_cloud(rng, n, size, phase):
    """n unique voxels on a wavy surface plus a wall, with coordinates inside the voxels."""
    cells = set()
    while len(cells) < n:
        x, y = rng.integers(0, size, 2)
        if rng.random() < 0.25:
            z = int(rng.integers(0, 12))
            x = 3
        else:
            z = int(round(6 + 3 * math.sin(x / 4 + phase) * math.cos(y / 5)))
        cells.add((int(x), int(y), z))
    grid = np.array(sorted(cells, key=lambda c: rng.random()), dtype=np.int64)
    grid -= grid.min(0)
    coord = ((grid + rng.random(grid.shape)) * GRID_SIZE).astype(np.float32)
    rgb = rng.random(grid.shape).astype(np.float32)
    normal = rng.normal(size=grid.shape)
    normal = (normal / np.linalg.norm(normal, axis=1, keepdims=True)).astype(np.float32)
    feat = np.concatenate([coord, rgb, normal], 1)
    return grid, coord, feat


def main():
    gen = torch.Generator().manual_seed(5)
    rng = np.random.default_rng(5)
    sd = random_state_dict(gen)
    clouds = [surface_cloud(rng, 420, 28, 0.0), surface_cloud(rng, 260, 22, 1.3)]
    grid = np.concatenate([c[0] for c in clouds])
    coord = np.concatenate([c[1] for c in clouds])
    feat = np.concatenate([c[2] for c in clouds])
    batch = np.concatenate([np.full(len(c[0]), b) for b, c in enumerate(clouds)])
    io = {
        "grid": torch.tensor(grid, dtype=torch.float32),
        "coord": torch.tensor(coord),
        "feat": torch.tensor(feat),
        "offsets": torch.tensor(np.cumsum([len(c[0]) for c in clouds]), dtype=torch.float32),
    }
    params = {k: v.clone().requires_grad_(not k.endswith("inv_freq")) for k, v in sd.items()}
    outs = forward(params, grid, coord, batch, torch.tensor(feat))
    for s, (x, geo) in enumerate(outs):
        io[f"stage{s}.feat"] = x.detach().clone()
        io[f"stage{s}.coord"] = torch.tensor(geo["coord"])
        io[f"stage{s}.grid"] = torch.tensor(geo["grid"], dtype=torch.float32)
        io[f"stage{s}.patch"] = torch.tensor([float(geo["layouts"][0][0])])
    last = outs[-1][0]
    weights = torch.randn(last.shape, generator=gen)
    io["loss_weights"] = weights
    (last * weights).sum().backward()
    for key in [
        "enc.enc2.block0.cpe.0.bias", "enc.enc2.block0.attn.qkv.weight", "enc.enc2.block0.mlp.0.fc2.weight",
        "enc.enc2.down.proj.weight", "enc.enc1.block0.cpe.0.weight", "enc.enc1.block0.attn.proj.weight",
        "enc.enc0.block3.norm2.0.weight", "enc.enc0.block0.cpe.0.weight",
        "embedding.stem.linear.weight",
    ]:
        io["grad." + key] = params[key].grad.clone()
    # The first cloud alone (a batch of one: the patch size follows that cloud only).
    n0 = len(clouds[0][0])
    single = forward(sd, grid[:n0], coord[:n0], batch[:n0], torch.tensor(feat[:n0]))
    io["single.stage2.feat"] = single[-1][0].detach().clone()
    if "--check" in sys.argv:
        for k, v in io.items():
            print(k, tuple(v.shape))
        return
    OUT.mkdir(parents=True, exist_ok=True)
    config = dict(in_channels=IN_CHANNELS, order=list(ORDERS), stride=[2, 2], enc_depths=list(DEPTHS),
                  enc_channels=list(CHANNELS), enc_num_head=[c // HEAD_DIM for c in CHANNELS],
                  enc_patch_size=list(PATCH), enc_mode=True, enable_flash=False, shuffle_orders=False,
                  mask_token=True)
    torch.save({"config": config, "state_dict": sd}, OUT / "tiny.pth")
    save_file({k: v.contiguous() for k, v in io.items()}, str(OUT / "tiny.io.safetensors"))
    for f in ("tiny.pth", "tiny.io.safetensors"):
        (OUT / f).chmod(0o644)
    for s, (x, geo) in enumerate(outs):
        print(f"stage {s}: {x.shape[0]} voxels, patch {geo['layouts'][0][0]}")
    print("written to", OUT)


if __name__ == "__main__":
    main()
