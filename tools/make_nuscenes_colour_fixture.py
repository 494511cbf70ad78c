#!/usr/bin/env python3
"""Fixture for magvlaq-synth's nuScenes test: LIDAR_TOP point colours computed by the
OFFICIAL MAG-VLAQ loader (`colorize_lidar_points_nuscenes` and its helpers in
datasets/datasets_ws_nuscenes.py) on magvlaq's tiny synthetic nuScenes-AG world.

Usage:
  magvlaq synth --preset tiny --seed 0 --layout nuscenes-ag --out WORLD
  python3 tools/make_nuscenes_colour_fixture.py MAG_VLAQ_CHECKOUT WORLD OUT_DIR

Needs numpy and pillow. The official functions are compiled from the checkout's file at
run time (importing it drags in torch, torchvision and the devkit); nothing of it is
copied into this repository. A small stand-in for the devkit's NuScenes object serves
the world's tables. Output: OUT_DIR/official_nuscenes_colours.f32 (little-endian f32,
each sample's [N, 3] colours in turn) and OUT_DIR/official_nuscenes_colours.json (the
samples' tokens and point counts, the checkout's commit if given).
"""
import ast
import json
import os
import sys

import numpy as np
from PIL import Image

FUNCTIONS = [
    "_quat_to_rotmat",
    "_transform_points",
    "_inverse_transform_points",
    "_lidar_to_global",
    "_global_to_camera",
    "_sensor_file_path",
    "_resized_camera_path",
    "colorize_lidar_points_nuscenes",
]
CAMERAS = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]
SAMPLES = 2


def official(checkout):
    path = os.path.join(checkout, "datasets", "datasets_ws_nuscenes.py")
    tree = ast.parse(open(path).read())
    body = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name in FUNCTIONS]
    missing = set(FUNCTIONS) - {n.name for n in body}
    if missing:
        sys.exit(f"{path}: missing {sorted(missing)}")
    scope = {"np": np, "os": os, "Image": Image}
    exec(compile(ast.Module(body=body, type_ignores=[]), path, "exec"), scope)
    return scope


class Devkit:
    """What the official functions read of nuscenes.NuScenes: `get` and `dataroot`."""

    def __init__(self, root, version):
        self.dataroot = root
        self.tables = {}
        for name in ["sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor"]:
            rows = json.load(open(os.path.join(root, version, f"{name}.json")))
            self.tables[name] = {r["token"]: r for r in rows}
        self.order = json.load(open(os.path.join(root, version, "sample.json")))
        channel = {c["token"]: self.tables["sensor"][c["sensor_token"]]["channel"]
                   for c in self.tables["calibrated_sensor"].values()}
        for s in self.tables["sample"].values():
            s["data"] = {}
        for sd in self.tables["sample_data"].values():
            if sd["is_key_frame"]:
                self.tables["sample"][sd["sample_token"]]["data"][channel[sd["calibrated_sensor_token"]]] = sd["token"]

    def get(self, table, token):
        return self.tables[table][token]


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    checkout, world, out = sys.argv[1:]
    f = official(checkout)
    nusc = Devkit(world, "v1.0-test")
    colours, meta = [], []
    for row in nusc.order[:SAMPLES]:
        sample = nusc.get("sample", row["token"])
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pts = np.fromfile(os.path.join(world, lidar["filename"]), dtype=np.float32).reshape(-1, 5)[:, :3]
        rgb = f["colorize_lidar_points_nuscenes"](nusc, sample, pts, CAMERAS)
        colours.append(rgb.astype("<f4"))
        meta.append({"sample": row["token"], "points": int(pts.shape[0]), "seen": int((rgb.sum(1) > 0).sum())})
    os.makedirs(out, exist_ok=True)
    np.concatenate(colours).tofile(os.path.join(out, "official_nuscenes_colours.f32"))
    json.dump({"world": "magvlaq synth --preset tiny --seed 0 --layout nuscenes-ag", "samples": meta},
              open(os.path.join(out, "official_nuscenes_colours.json"), "w"), indent=1)
    print(meta)


if __name__ == "__main__":
    main()
