#!/usr/bin/env python3
"""Whole-model fixture from the OFFICIAL Utonia code (Pointcept/Utonia, PointTransformerV3
in encoder mode) for `crates/magvlaq-model/tests/utonia_parity.rs`:

    tools/make_utonia_official_fixture.py UTONIA_CHECKOUT

runs the official model, built from the config stored in
`crates/magvlaq-model/tests/fixtures/utonia/tiny.pth` and loaded with its state dict, on
the two clouds of `tiny.io.safetensors` (one batch, as the Rust test runs them), and
writes every stage's output to `tiny.official.safetensors`: `stage{s}.feat` `[M_s, C_s]`,
`stage{s}.grid` `[M_s, 3]` (the official grid coordinates after pooling) and
`stage{s}.coord` `[M_s, 3]`. The Rust test matches rows by grid coordinate and cloud.

The official code on the CPU needs the two shims `tools/bench_utonia_official.py`
describes (torch.segment_reduce for torch_scatter.segment_csr; spconv's CPU convolution
without a bias, the bias added after) and its fixed pooling curves; all are taken from
that script. Runs on one
thread (spconv's CPU convolution races with several). Needs torch, spconv, addict, timm,
safetensors.
"""
import pathlib
import sys

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import bench_utonia_official as shims  # noqa: E402

FIXTURES = pathlib.Path(__file__).resolve().parent.parent / "crates/magvlaq-model/tests/fixtures/utonia"
GRID_SIZE = 0.01


def main():
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    shims.install_segment_csr_shim()
    sys.path.insert(0, sys.argv[1])
    from utonia.model import PointTransformerV3
    from safetensors.torch import load_file, save_file
    shims.allow_conv_bias_on_cpu()
    shims.fix_pooling_curves()
    torch.set_num_threads(1)

    checkpoint = torch.load(FIXTURES / "tiny.pth", map_location="cpu", weights_only=False)
    config = dict(checkpoint["config"], drop_path=0.0, enable_rpe=False, upcast_attention=False,
                  upcast_softmax=False)
    model = PointTransformerV3(**config).eval()
    missing, unexpected = model.load_state_dict(checkpoint["state_dict"], strict=False)
    if missing or unexpected:
        raise SystemExit(f"tiny.pth does not fit the official model: missing {missing}, "
                         f"unexpected {unexpected}")

    io = load_file(FIXTURES / "tiny.io.safetensors")
    offsets = io["offsets"].round().to(torch.int64)
    captured = []
    for stage in model.enc.children():
        stage.register_forward_hook(lambda _m, _i, out: captured.append(out))
    with torch.inference_mode():
        model({
            "coord": io["coord"].clone(),
            "grid_coord": io["grid"].round().to(torch.int64),
            "feat": io["feat"].clone(),
            "offset": offsets,
            "grid_size": torch.tensor(GRID_SIZE),
        })
    out = {}
    for s, point in enumerate(captured):
        out[f"stage{s}.feat"] = point.feat.contiguous().float()
        out[f"stage{s}.grid"] = point.grid_coord.contiguous().float()
        out[f"stage{s}.coord"] = point.coord.contiguous().float()
        out[f"stage{s}.batch"] = point.batch.contiguous().float()
        print(f"stage {s}: {point.feat.shape[0]} voxels x {point.feat.shape[1]}")
    path = FIXTURES / "tiny.official.safetensors"
    save_file(out, path)
    print(f"wrote {path} (torch {torch.__version__})")


if __name__ == "__main__":
    main()
