#!/usr/bin/env python3
"""Fixtures for magvlaq-cli's preprocess tests: what the OFFICIAL MAG-VLAQ loaders give the
model for one test query of magvlaq's tiny synthetic worlds and for its nearest tile
(datasets/datasets_ws_kitti360.py + datasets/kitti360_calib.py, and
datasets/datasets_ws_nuscenes.py of the checkout).

Usage (the settings are the tests'; tiny.toml's input side is 28):
  magvlaq synth --preset tiny --seed 2 --out KW
  magvlaq preprocess --dataset kitti360-ag --root KW --split test --index 3 \\
      --config configs/tiny.toml --set aerial.center_crop=40 \\
      --set image.normalization='"MagVlaqLoader"' --set aerial.normalization='"MagVlaqLoader"' \\
      --set lidar.colours='"fisheye_pair"' --out K.safetensors
  /usr/bin/python3 tools/make_preprocess_fixtures.py kitti360-ag CHECKOUT KW K.safetensors OUT_DIR

  magvlaq synth --preset tiny --seed 0 --layout nuscenes-ag --out NW
  magvlaq preprocess --dataset nuscenes-ag --root NW --split test --index 0 \\
      --config configs/tiny.toml --set image.panels=6 --out N.safetensors
  /usr/bin/python3 tools/make_preprocess_fixtures.py nuscenes-ag CHECKOUT NW N.safetensors OUT_DIR

Needs torch + torchvision (Debian: python3-torch, python3-torchvision), numpy, pillow and
open3d (its wheel; its notebook viewer's imports are stubbed out). Nothing of the checkout
is copied here: the loaders' functions and the datasets' `__getitem__` are compiled from the
checkout's files at run time (importing the modules would drag in faiss, sklearn, utm,
matplotlib and the nuScenes devkit); kitti360_calib is imported as it is. What the script
does itself, and why:
  - which query: magvlaq's file names its files; for KITTI360-AG the official test split
    (`[int(n * train_ratio):]` of each drive's sorted names) must give the same image at
    that index, for nuScenes-AG the sample is the one whose LIDAR_TOP file magvlaq read;
  - the KITTI fisheye pair: the synthetic world stores 02 | 03 side by side
    (data_2d_cat0203); the official loader reads them apart from
    data_2d_raw_resize320/<seq>/image_0{2,3}, so the halves are written there (a temporary
    root holding them and a copy of the calibration);
  - nuScenes tables: tools/make_nuscenes_colour_fixture.py's stand-in for the devkit's
    `NuScenes` (`get`, `dataroot`); LiDAR files are read by the loader's own fallback;
  - UtoniaFE.forward's input step (network_mm/utonia_fe.py ~169-181): grid_coord minus its
    per-cloud minimum, feat = cat(coord, rgb, normal); the network itself is not run.
Output: OUT_DIR/official_<dataset>_sample.safetensors with `ground.image` [1, 3, H, W]
(nuScenes: the six cameras side by side, W = 6 H), `aerial.satellite` [1, 3, H, H],
`lidar.coord` [M, 3], `lidar.grid_coord` [M, 3] (i32), `lidar.feat` [M, 9], and metadata
naming the query, the tile and the settings.
"""
import argparse
import ast
import json
import os
import shutil
import subprocess
import sys
import tempfile
import types

import numpy as np
from PIL import Image
import torch
import torchvision.transforms as TVT


class _Stub(types.ModuleType):
    """Open3D imports plotly and dash for its notebook viewer, addict for its ML add-on; unused here."""

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _Stub(name)


for _m in ["plotly", "plotly.graph_objects", "dash", "addict"]:
    sys.modules.setdefault(_m, _Stub(_m))
import open3d as o3d  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from fixture_io import read_magvlaq_metadata, write_safetensors  # noqa: E402
from make_nuscenes_colour_fixture import Devkit  # noqa: E402

LOADERS = {
    "kitti360-ag": {
        "file": "datasets_ws_kitti360.py",
        "class": "KITTI360BaseDataset",
        "functions": ["load_qimage", "load_dbimage", "load_pc_sph_bev", "estimate_normals_o3d", "_dedup_grid",
                      "kitti360_collate_fn_cache_q"],
        "collate": "kitti360_collate_fn_cache_q",
    },
    "nuscenes-ag": {
        "file": "datasets_ws_nuscenes.py",
        "class": "NuScenesBaseDataset",
        "functions": ["load_dbimage", "estimate_normals_o3d", "_dedup_grid", "_build_utonia_batch",
                      "nuscenes_collate_fn_cache_q", "load_sensordata_from_sampletoken", "_camnames_from_args",
                      "_load_lidar_points", "_quat_to_rotmat", "_transform_points", "_inverse_transform_points",
                      "_lidar_to_global", "_global_to_camera", "_sensor_file_path", "_resized_camera_path",
                      "colorize_lidar_points_nuscenes", "_rand_rotation_outdoor_scene", "_rand_scale_jitter",
                      "_rand_anisotropic_jitter", "_causal_modality_blind"],
        "collate": "nuscenes_collate_fn_cache_q",
    },
}
CONSTANTS = ["UTONIA_GLOBAL_SCALE", "UTONIA_GRID_SIZE"]
TRAIN_RATIO = 0.85  # configs/kitti360.yaml train_ratio (magvlaq's --train-ratio default)
NUSCENES_CAMNAMES = "fl_f_fr_bl_b_br"  # configs/nuscenes.yaml


def official(checkout, dataset):
    """The loader's functions and its dataset's __getitem__, compiled from the checkout."""
    spec = LOADERS[dataset]
    sys.path.insert(0, checkout)
    path = os.path.join(checkout, "datasets", spec["file"])
    tree = ast.parse(open(path).read())
    body = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name in spec["functions"]]
    body += [
        n for n in tree.body
        if isinstance(n, ast.Assign) and any(getattr(t, "id", None) in CONSTANTS for t in n.targets)
    ]
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == spec["class"])
    body += [n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "__getitem__"]
    missing = (set(spec["functions"]) | {"__getitem__"}) - {n.name for n in body if isinstance(n, ast.FunctionDef)}
    if missing:
        sys.exit(f"{path}: missing {sorted(missing)}")
    scope = {"np": np, "os": os, "torch": torch, "TVT": TVT, "T": TVT, "Image": Image, "o3d": o3d}
    if dataset == "kitti360-ag":
        from datasets import kitti360_calib  # numpy + PIL only

        scope["get_calibration"] = kitti360_calib.get_calibration
        scope["colorize_points"] = kitti360_calib.colorize_points
    exec(compile(ast.Module(body=body, type_ignores=[]), path, "exec"), scope)
    return scope


def kitti_test_queries(world):
    """The official test queries in order: each drive's sorted names, the last 15 %."""
    out = []
    for seq in sorted(os.listdir(os.path.join(world, "data_2d_cat0203"))):
        names = sorted(os.listdir(os.path.join(world, "data_2d_cat0203", seq, "image_0203", "data_rgb")))
        out += [(seq, n) for n in names[int(len(names) * TRAIN_RATIO):]]
    return out


def kitti_sample(f, a, meta):
    """Query and tile through KITTI360BaseDataset.__getitem__ (split 'test'), then its collate."""
    index = meta["query"]["index"]
    seq, name = kitti_test_queries(a.world)[index]
    q00 = os.path.join(a.world, "data_2d_raw_resize320", seq, "image_00", "data_rect", name)
    if os.path.realpath(q00) != os.path.realpath(meta["query"]["images"][0]):
        sys.exit(f"official test query {index} is {q00}, magvlaq's is {meta['query']['images'][0]}")
    tile = meta["nearest_tile"]["images"][0]
    root = tempfile.mkdtemp()
    try:
        raw = os.path.join(root, "data_2d_raw_resize320", seq)
        pair = Image.open(os.path.join(a.world, "data_2d_cat0203", seq, "image_0203", "data_rgb", name)).convert("RGB")
        half = pair.width // 2
        for cam, box in [("image_02", (0, 0, half, pair.height)), ("image_03", (half, 0, 2 * half, pair.height))]:
            os.makedirs(os.path.join(raw, cam, "data_rgb"))
            pair.crop(box).save(os.path.join(raw, cam, "data_rgb", name))
        shutil.copytree(os.path.join(a.world, "calibration"), os.path.join(root, "calibration"))
        args = types.SimpleNamespace(camnames="00", read_pc=True, dataroot=root, maptype="satellite",
                                     q_resize=a.q_resize, db_resize=a.db_resize, db_cropsize=a.db_cropsize)
        infos = [
            {"db_satellite_path": tile},
            {
                "qimage00path": q00,
                "qimage02path": os.path.join(raw, "image_02", "data_rgb", name),
                "qimage03path": os.path.join(raw, "image_03", "data_rgb", name),
                "qpcpath": os.path.join(a.world, "data_3d_voxel0.5", seq, "velodyne_points", "data",
                                        name.replace(".png", ".bin")),
                "east": 0.0, "north": 0.0,
            },
        ]
        this = types.SimpleNamespace(args=args, split="test", database_num=1, database_queries_infos=infos,
                                     queries_infos=infos[1:])
        query = f["__getitem__"](this, 1)
        db, _ = f["__getitem__"](this, 0)
        batch, _ = f["kitti360_collate_fn_cache_q"]([query])
    finally:
        shutil.rmtree(root)
    info = {"query": f"data_2d_raw_resize320/{seq}/image_00/data_rect/{name}", "index": index,
            "q_resize": a.q_resize, "db_resize": a.db_resize, "db_cropsize": a.db_cropsize}
    return batch, db, tile, info


def nuscenes_sample(f, a, meta):
    """Query and tile through NuScenesBaseDataset.__getitem__ (split 'test'), then its collate."""
    nusc = None
    lidar_file = os.path.realpath(meta["query"]["lidar"])
    for version in ["v1.0-test", "v1.0-trainval"]:
        kit = Devkit(a.world, version)
        token = next((sd["sample_token"] for sd in kit.tables["sample_data"].values()
                      if os.path.realpath(os.path.join(a.world, sd["filename"])) == lidar_file), None)
        if token is not None:
            nusc = kit
            break
    if nusc is None:
        sys.exit(f"no sample of {a.world} has the LIDAR_TOP file {lidar_file}")
    tile = meta["nearest_tile"]["images"][0]
    args = types.SimpleNamespace(camnames=NUSCENES_CAMNAMES, maptype="satellite", q_resize=a.q_resize,
                                 db_resize=a.db_resize)
    infos = [{"db_satellite_path": tile, "location": "", "east": 0.0, "north": 0.0},
             {"sampletoken": token, "location": "", "east": 0.0, "north": 0.0}]
    this = types.SimpleNamespace(args=args, split="test", database_num=1, database_queries_infos=infos, nusc=nusc)
    query = f["__getitem__"](this, 1)
    db, _ = f["__getitem__"](this, 0)
    batch, _ = f["nuscenes_collate_fn_cache_q"]([query])
    info = {"sample": token, "lidar": os.path.relpath(lidar_file, os.path.realpath(a.world)),
            "camnames": NUSCENES_CAMNAMES, "q_resize": a.q_resize, "db_resize": a.db_resize}
    return batch, db, tile, info


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", choices=sorted(LOADERS))
    ap.add_argument("checkout")
    ap.add_argument("world")
    ap.add_argument("sample", help="magvlaq preprocess's file for the same query (it names the files)")
    ap.add_argument("out_dir")
    ap.add_argument("--commit", default="")
    ap.add_argument("--q-resize", type=int, default=28, help="q_resize (the tiny preset's input side)")
    ap.add_argument("--db-resize", type=int, default=28, help="db_resize")
    ap.add_argument("--db-cropsize", type=int, default=40, help="db_cropsize (KITTI360-AG; the test's aerial.center_crop)")
    a = ap.parse_args()
    meta = read_magvlaq_metadata(a.sample)
    f = official(a.checkout, a.dataset)
    batch, db, tile, info = (kitti_sample if a.dataset == "kitti360-ag" else nuscenes_sample)(f, a, meta)

    # UtoniaFE.forward's input: the grid shifted to its per-cloud minimum, 9 channels.
    grid = batch["utonia_grid_coord"]
    grid = grid - grid.min(dim=0)[0]
    feat = torch.cat([batch["utonia_coord"], batch["utonia_rgb"], batch["utonia_normal"]], dim=1)
    tensors = {
        "ground.image": batch["query_image"].numpy().astype(np.float32),
        "aerial.satellite": db["db_map"][:1].numpy().astype(np.float32),
        "lidar.coord": batch["utonia_coord"].numpy().astype(np.float32),
        "lidar.grid_coord": grid.numpy().astype(np.int32),
        "lidar.feat": feat.numpy().astype(np.float32),
    }
    info.update({"dataset": a.dataset, "tile": os.path.relpath(tile, a.world),
                 "checkout_commit": a.commit or git_head(a.checkout), "torch": torch.__version__,
                 "open3d": o3d.__version__})
    os.makedirs(a.out_dir, exist_ok=True)
    out = os.path.join(a.out_dir, f"official_{a.dataset.split('-')[0]}_sample.safetensors")
    write_safetensors(out, tensors, {"official": json.dumps(info)})
    print(out, {k: list(v.shape) for k, v in tensors.items()})


def git_head(checkout):
    try:
        return subprocess.run(["git", "-C", checkout, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return ""


if __name__ == "__main__":
    main()
