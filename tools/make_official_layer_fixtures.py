#!/usr/bin/env python3
"""Fixtures from the OFFICIAL MAG-VLAQ and Utonia code for the pieces of issue 17 row 9
that are not whole modules of their own:

  head  -> crates/magvlaq-model/tests/fixtures/head/aux.safetensors
    - the auxiliary heads of network_mm/mm.py: image-only `image_proj(GeM(featmap))` with
      GeM from network_mm/image_pooling.py and mm.py's `MLP` (Linear-LN-ReLU-Linear), then
      F.normalize (`output_l2`); LiDAR-only `vox_proj(MinkGeM(projs[-1](stage)))` with
      MinkGeM from layers/pooling.py on SimpleSparse clouds;
    - the two-layer LiDAR projection: UtoniaFE.projs (nn.Linear, network_mm/utonia_fe.py
      ~134, 209) then the chart Chart3D (network_mm/chart.py);
    - Utonia's stochastic depth: the per-block rates of utonia/model.py ~716
      (`torch.linspace(0, drop_path, sum(enc_depths))`) for two depth lists, and timm's
      DropPath (the module Utonia's Block uses) on a [N, C] feature in training mode.
  plateau -> crates/magvlaq-train/tests/fixtures/official_plateau.json
    - the learning rates, epoch by epoch, of lit/module.py's two ReduceLROnPlateau
      schedulers (mode max, factor 0.5, patience 3, min_lr 1e-7, as configure_optimizers
      builds them) stepped by `maybe_step_r1_schedulers` (only from the first epoch whose
      R@1 reached `r1_schedule_threshold` 50) over a made-up R@1 history;
  image_fe -> crates/magvlaq-model/tests/fixtures/official_image_fe.safetensors
    - network_mm/image_fe.py's `ImageFE.forward_dino` (blocks kept as the raw residual
      stream, only the network's last block final-normed; patch tokens) over torch-hub's
      DinoVisionTransformer (the checkout of facebookresearch/dinov2 given with
      --dinov2; hub's `interpolate_offset = 0.1`, no antialias, as `dinov2_vitl14` is
      built) holding the tiny weights of tests/fixtures/mlp.hub.pth, on the input of
      tests/fixtures/mlp.io.safetensors. torch 1.13 lacks
      F.scaled_dot_product_attention, which the hub attention calls: the plain
      softmax(q k^T / sqrt(d)) v stands in for it;
  settings -> crates/magvlaq-train/tests/fixtures/official_settings.json
    - the run settings the official entry point resolves for
      configs/base.yaml + configs/kitti360.yaml + configs/exp/kitti360_baseline_vlaq_odecq.yaml
      (lit/cli.py's `_deep_update`, `_config_to_legacy_argv`, then tools/options.py's
      `parse_arguments`), the KITTI360-AG sequence lists of datasets_ws_kitti360.py, and
      the learning rate lit/module.py's `build_param_groups` gives each module of the
      query model (MM) and the database model (DBVanilla2D) under those settings (run on
      stand-in modules that carry the official attribute names, one small Linear each);
  augment -> crates/magvlaq-data/tests/fixtures/official_augment.safetensors
    - DRAWS draws of the KITTI360-AG training augmentation
      (`_rand_rotation_outdoor_scene`, `_rand_scale_jitter`, `_rand_anisotropic_jitter` of
      datasets/datasets_ws_kitti360.py, called as kitti360_collate_fn does): the total
      per-axis scale s * aniso and the rotation matrix, numpy seeded with 0.

Usage: /usr/bin/python3 tools/make_official_layer_fixtures.py MAG_VLAQ_CHECKOUT UTONIA_CHECKOUT REPO_ROOT \
           --dinov2 DINOV2_CHECKOUT
Needs torch (Debian python3-torch), numpy and timm (`pip install --no-deps timm`). The
checkouts are read at run time only (classes and functions compiled from their files with
ast, as importing mm.py or utonia/model.py drags in the encoders, spconv and flash-attn);
nothing of them is copied here.
"""
import ast
import json
import os
import subprocess
import sys

import numpy as np
import torch
import torch.nn.functional as F
from timm.layers import DropPath

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fixture_io import write_safetensors  # noqa: E402

# The head test's sizes (crates/magvlaq-model/tests/head_aux_official.rs).
B, IMG_C, H, W = 2, 8, 2, 3
LIDAR_C, PLANE, TOKEN, OUT = 7, 9, 16, 12
COUNTS = [4, 2]
# Encoder depths: UtoniaFE's from-scratch network (utonia_fe.py ~75) and utonia/model.py's
# defaults; the rate UtoniaFE sets.
DEPTHS = {"scratch": [2, 2, 2, 6, 2], "model_default": [3, 3, 3, 12, 3]}
DROP_PATH = 0.1
DROP_TEST_RATE, DROP_TEST_POINTS = 0.3, 4096
DRAWS = 10000


def compile_from(path, names, scope):
    """Top-level classes / functions `names` of `path`, compiled into `scope`."""
    tree = ast.parse(open(path).read())
    body = [n for n in tree.body if isinstance(n, (ast.ClassDef, ast.FunctionDef)) and n.name in names]
    missing = set(names) - {n.name for n in body}
    if missing:
        sys.exit(f"{path}: missing {sorted(missing)}")
    exec(compile(ast.Module(body=body, type_ignores=[]), path, "exec"), scope)
    return scope


def head_fixture(checkout):
    sys.path.insert(0, checkout)
    from layers.sparse_utils import SimpleSparse
    from layers.pooling import MinkGeM
    from network_mm.chart import Chart3D
    from network_mm.image_pooling import GeM

    mm = compile_from(os.path.join(checkout, "network_mm", "mm.py"), ["MLP"], {"nn": torch.nn, "torch": torch})
    torch.manual_seed(0)
    t = {}
    image_proj, vox_proj = mm["MLP"](IMG_C, OUT), mm["MLP"](PLANE, OUT)
    proj, chart = torch.nn.Linear(LIDAR_C, PLANE), Chart3D(PLANE, TOKEN)
    for m in [image_proj, vox_proj]:  # LayerNorm's affine away from (1, 0), so the test sees it
        m.seq[1].weight.data.uniform_(0.5, 1.5)
        m.seq[1].bias.data.normal_(0.0, 0.1)
    featmap = torch.randn(B, IMG_C, H, W)
    lidar = torch.randn(sum(COUNTS), LIDAR_C)
    batch = torch.cat([torch.full((c, 1), i) for i, c in enumerate(COUNTS)])
    coords = torch.cat([batch, torch.zeros(sum(COUNTS), 3, dtype=batch.dtype)], 1).int()
    with torch.no_grad():
        t["image.out"] = F.normalize(image_proj(GeM(p=3)(featmap).flatten(1)), dim=-1)
        projected = SimpleSparse(features=proj(lidar), coordinates=coords)
        t["lidar.tokens"] = chart(projected).F
        t["lidar.out"] = F.normalize(vox_proj(MinkGeM(p=3)(projected)), dim=-1)
    t["image.featmap"] = featmap
    t["lidar.feat"] = lidar
    for name, m in [("image_proj", image_proj), ("vox_proj", vox_proj), ("projs", proj), ("chart", chart.proj)]:
        for k, v in m.state_dict().items():
            t[f"{name}.{k}"] = v
    # Utonia's per-block drop rates; timm's DropPath on ones in training mode.
    for name, depths in DEPTHS.items():
        t[f"drop_path.{name}.rates"] = torch.tensor([x.item() for x in torch.linspace(0, DROP_PATH, sum(depths))])
        t[f"drop_path.{name}.depths"] = torch.tensor(depths, dtype=torch.float32)  # the test reader takes floats
    dp = DropPath(DROP_TEST_RATE).train()
    t["drop_path.out"] = dp(torch.ones(DROP_TEST_POINTS, 2))
    return {k: v.detach().numpy() for k, v in t.items()}


def augment_fixture(checkout):
    path = os.path.join(checkout, "datasets", "datasets_ws_kitti360.py")
    f = compile_from(path, ["_rand_rotation_outdoor_scene", "_rand_scale_jitter", "_rand_anisotropic_jitter"],
                     {"np": np})
    np.random.seed(0)
    scales, rotations = [], []
    for _ in range(DRAWS):
        R = f["_rand_rotation_outdoor_scene"]()
        s = f["_rand_scale_jitter"](eta=1.1)
        aniso = f["_rand_anisotropic_jitter"](eta=1.1)
        rotations.append(R)
        scales.append(s * aniso)
    return {"axis_scale": np.asarray(scales, dtype=np.float32), "rotation": np.asarray(rotations, dtype=np.float32)}


# A validation history that exercises the gate (a long flat stretch below 50 that would
# trigger reductions if stepped), the crossing, plateaus, a dip below 50 after the start,
# and enough reductions that the smallest rate reaches min_lr.
R1_HISTORY = ([10.0, 20.0, 30.0, 30.0, 30.0, 30.0, 30.0, 30.0, 45.0, 52.0, 53.0, 53.0, 53.0, 53.0, 53.0, 60.0]
              + [60.0] * 6 + [48.0, 61.0, 61.0] + [61.0] * 12)
# Each optimiser's groups (the paper preset's encoder and head rates, one already near min_lr).
LR_DB, LR_Q = [1e-5, 1e-4], [1e-4, 3e-7]


def plateau_fixture(checkout):
    path = os.path.join(checkout, "lit", "module.py")
    tree = ast.parse(open(path).read())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "SCAModule")
    fn = [n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "maybe_step_r1_schedulers"]
    if not fn:
        sys.exit(f"{path}: SCAModule.maybe_step_r1_schedulers missing")
    scope = {"torch": torch}
    exec(compile(ast.Module(body=fn, type_ignores=[]), path, "exec"), scope)
    step = scope["maybe_step_r1_schedulers"]

    def optimiser(rates):
        return torch.optim.Adam([{"params": [torch.nn.Parameter(torch.zeros(1))], "lr": r} for r in rates])

    opt_db, opt_q = optimiser(LR_DB), optimiser(LR_Q)
    # configure_optimizers' two schedulers, as built there.
    schedulers = [torch.optim.lr_scheduler.ReduceLROnPlateau(o, mode="max", factor=0.5, patience=3, min_lr=1e-7)
                  for o in (opt_db, opt_q)]

    class Module:
        args = type("Args", (), {"r1_schedule_threshold": 50.0})()

        def lr_schedulers(self):
            return schedulers

    module, lrs = Module(), []
    for r1 in R1_HISTORY:
        step(module, r1)
        lrs.append([g["lr"] for o in (opt_db, opt_q) for g in o.param_groups])
    return {"r1": R1_HISTORY, "initial_lr": LR_DB + LR_Q, "lr_after_epoch": lrs,
            "settings": {"factor": 0.5, "patience": 3, "min_lr": 1e-7, "r1_schedule_threshold": 50.0}}


# tests/fixtures/mlp.hub.pth's architecture (tools/make_dinov2_fixtures.py: width 24, 2
# heads, 3 blocks, a 7 x 7 stored grid).
HUB_DIM, HUB_HEADS, HUB_DEPTH, HUB_IMAGE = 24, 2, 3, 98


def read_f32_safetensors(path):
    raw = open(path, "rb").read()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + n])
    out = {}
    for k, v in header.items():
        if k != "__metadata__":
            a, b = v["data_offsets"]
            out[k] = np.frombuffer(raw[8 + n + a:8 + n + b], dtype=np.float32).reshape(v["shape"])
    return out


def image_fe_fixture(checkout, dinov2, repo):
    import functools
    import types

    if not hasattr(F, "scaled_dot_product_attention"):
        def sdpa(q, k, v, attn_mask=None, dropout_p=0.0, is_causal=False):
            assert attn_mask is None and not is_causal
            return ((q @ k.transpose(-2, -1)) / q.shape[-1] ** 0.5).softmax(-1) @ v

        F.scaled_dot_product_attention = sdpa
    sys.path.insert(0, dinov2)
    from dinov2.layers import MemEffAttention, NestedTensorBlock
    from dinov2.models.vision_transformer import DinoVisionTransformer

    fixtures = os.path.join(repo, "crates", "magvlaq-model", "tests", "fixtures")
    vit = DinoVisionTransformer(
        img_size=HUB_IMAGE, patch_size=14, embed_dim=HUB_DIM, depth=HUB_DEPTH, num_heads=HUB_HEADS, mlp_ratio=4,
        init_values=1.0, block_fn=functools.partial(NestedTensorBlock, attn_class=MemEffAttention),
        ffn_layer="mlp", block_chunks=0, num_register_tokens=0, interpolate_antialias=False, interpolate_offset=0.1)
    vit.load_state_dict(torch.load(os.path.join(fixtures, "mlp.hub.pth"), map_location="cpu"), strict=True)
    vit.eval()
    path = os.path.join(checkout, "network_mm", "image_fe.py")
    tree = ast.parse(open(path).read())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "ImageFE")
    fn = [n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "forward_dino"]
    scope = {"torch": torch}
    exec(compile(ast.Module(body=fn, type_ignores=[]), path, "exec"), scope)
    x = torch.from_numpy(read_f32_safetensors(os.path.join(fixtures, "mlp.io.safetensors"))["pixel_values"].copy())
    this = types.SimpleNamespace(fe=vit, target_blocks=list(range(HUB_DEPTH)))
    with torch.no_grad():
        maps = scope["forward_dino"](this, x)
    t = {f"block.{i}": m.flatten(2).transpose(1, 2).contiguous().numpy() for i, m in enumerate(maps)}
    t["pixel_values"] = x.numpy()
    return t


OFFICIAL_CONFIGS = ["configs/base.yaml", "configs/kitti360.yaml", "configs/exp/kitti360_baseline_vlaq_odecq.yaml"]
# The query model's submodules that build_param_groups reads (vox_fe holds ptv3 and projs).
MM_MODULES = ["image_fe", "image_pool", "vox_pool", "fuseblocktoshallow", "image_proj", "vox_proj", "chart_img",
              "chart_vox_l", "delta_q", "vlaq"]


def settings_fixture(checkout):
    import typing

    sys.path.insert(0, checkout)
    cli_path = os.path.join(checkout, "lit", "cli.py")
    import argparse

    cli = compile_from(cli_path, ["_load_yaml", "_deep_update", "_flatten_legacy_config", "_value_to_argv",
                                  "_config_to_legacy_argv", "_parse_legacy_args"],
                       {"copy": __import__("copy"), "os": os, "sys": sys, "Path": __import__("pathlib").Path, "argparse": argparse,
                        **{t: getattr(typing, t) for t in ["Dict", "Any", "List", "Tuple", "Iterable"]}})
    tree = ast.parse(open(cli_path).read())
    consts = [n for n in tree.body if isinstance(n, ast.Assign)
              and any(getattr(t, "id", None) in ("RESERVED_CONFIG_KEYS", "STORE_TRUE_FLAGS") for t in n.targets)]
    exec(compile(ast.Module(body=consts, type_ignores=[]), cli_path, "exec"), cli)
    config = {}
    for rel in OFFICIAL_CONFIGS:
        cli["_deep_update"](config, cli["_load_yaml"](os.path.join(checkout, rel)))
    args = cli["_parse_legacy_args"](cli["_config_to_legacy_argv"](config))
    resolved = {k: v for k, v in vars(args).items() if isinstance(v, (int, float, str, bool, list)) or v is None}

    kitti = ast.parse(open(os.path.join(checkout, "datasets", "datasets_ws_kitti360.py")).read())
    lists = {}
    for n in kitti.body:
        if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", "") in ("trainselectlocationlist",
                                                                               "testselectlocationlist"):
            lists[n.targets[0].id] = ast.literal_eval(n.value)

    module_path = os.path.join(checkout, "lit", "module.py")

    class MM(torch.nn.Module):
        def __init__(self):
            super().__init__()
            for name in MM_MODULES:
                setattr(self, name, torch.nn.Linear(1, 1))
            self.vox_fe = torch.nn.Module()
            self.vox_fe.ptv3 = torch.nn.Linear(1, 1)
            self.vox_fe.projs = torch.nn.Linear(1, 1)
            self.stg2fuseblock = self.stg2fusefc = self.stg2image_proj = self.stg2vox_proj = None

    class DBVanilla2D(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.dbimage_fes = torch.nn.Linear(1, 1)
            self.chart_a = torch.nn.Linear(1, 1)

    from network_mm.vlaq import is_vlaq_only

    groups = compile_from(module_path, ["_trainable", "_add_group", "build_param_groups"],
                          {"torch": torch, "nn": torch.nn, "Iterable": typing.Iterable, "List": typing.List,
                           "Tuple": typing.Tuple,
                           "MM": MM, "DBVanilla2D": DBVanilla2D, "is_vlaq_only": is_vlaq_only})
    modelq, model = MM(), DBVanilla2D()
    params_db, params_q = groups["build_param_groups"](model, modelq, args)
    names = {}
    for prefix, m in [("", modelq), ("db.", model)]:
        for name, prm in m.named_parameters():
            names[id(prm)] = prefix + name.rsplit(".", 1)[0]
    rates = {}
    for group in params_db + params_q:
        for prm in group["params"]:
            rates[names[id(prm)]] = group["lr"]
    return {"configs": OFFICIAL_CONFIGS, "args": resolved, "sequences": lists, "module_lr": rates}


def git_head(checkout):
    try:
        return subprocess.run(["git", "-C", checkout, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return ""


def main():
    args = sys.argv[1:]
    if len(args) != 5 or args[3] != "--dinov2":
        sys.exit(__doc__)
    checkout, utonia, repo, _, dinov2 = args
    info = {"mag_vlaq": git_head(checkout), "utonia": git_head(utonia), "dinov2": git_head(dinov2),
            "torch": torch.__version__}
    head = os.path.join(repo, "crates", "magvlaq-model", "tests", "fixtures", "head", "aux.safetensors")
    write_safetensors(head, head_fixture(checkout), {"official": json.dumps(info)})
    aug = os.path.join(repo, "crates", "magvlaq-data", "tests", "fixtures", "official_augment.safetensors")
    os.makedirs(os.path.dirname(aug), exist_ok=True)
    write_safetensors(aug, augment_fixture(checkout), {"official": json.dumps({**info, "draws": DRAWS})})
    settings = os.path.join(repo, "crates", "magvlaq-train", "tests", "fixtures", "official_settings.json")
    os.makedirs(os.path.dirname(settings), exist_ok=True)
    with open(settings + ".tmp", "w") as fh:
        json.dump({"official": info, **settings_fixture(checkout)}, fh, indent=1, sort_keys=True)
    os.replace(settings + ".tmp", settings)
    image_fe = os.path.join(repo, "crates", "magvlaq-model", "tests", "fixtures", "official_image_fe.safetensors")
    write_safetensors(image_fe, image_fe_fixture(checkout, dinov2, repo), {"official": json.dumps(info)})
    plateau = os.path.join(repo, "crates", "magvlaq-train", "tests", "fixtures", "official_plateau.json")
    os.makedirs(os.path.dirname(plateau), exist_ok=True)
    with open(plateau + ".tmp", "w") as fh:
        json.dump({"official": info, **plateau_fixture(checkout)}, fh, indent=1)
    os.replace(plateau + ".tmp", plateau)
    print(head, aug, image_fe, plateau, settings)


if __name__ == "__main__":
    main()
