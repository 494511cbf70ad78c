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
  augment -> crates/magvlaq-data/tests/fixtures/official_augment.safetensors
    - DRAWS draws of the KITTI360-AG training augmentation
      (`_rand_rotation_outdoor_scene`, `_rand_scale_jitter`, `_rand_anisotropic_jitter` of
      datasets/datasets_ws_kitti360.py, called as kitti360_collate_fn does): the total
      per-axis scale s * aniso and the rotation matrix, numpy seeded with 0.

Usage: /usr/bin/python3 tools/make_official_layer_fixtures.py MAG_VLAQ_CHECKOUT UTONIA_CHECKOUT REPO_ROOT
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


def git_head(checkout):
    try:
        return subprocess.run(["git", "-C", checkout, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return ""


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    checkout, utonia, repo = sys.argv[1:]
    info = {"mag_vlaq": git_head(checkout), "utonia": git_head(utonia), "torch": torch.__version__}
    head = os.path.join(repo, "crates", "magvlaq-model", "tests", "fixtures", "head", "aux.safetensors")
    write_safetensors(head, head_fixture(checkout), {"official": json.dumps(info)})
    aug = os.path.join(repo, "crates", "magvlaq-data", "tests", "fixtures", "official_augment.safetensors")
    os.makedirs(os.path.dirname(aug), exist_ok=True)
    write_safetensors(aug, augment_fixture(checkout), {"official": json.dumps({**info, "draws": DRAWS})})
    print(head, aug)


if __name__ == "__main__":
    main()
