#!/usr/bin/env python3
"""Times the official Utonia encoder (Pointcept/Utonia, PointTransformerV3 in encoder mode)
on the CPU, on the same sampled scan as `utonia_bench`, for issue 21's Utonia ratio.

    cargo run --release -p magvlaq-model --example utonia_bench -- base --dump /tmp/scan.safetensors
    tools/bench_utonia_official.py UTONIA_CHECKOUT /tmp/scan.safetensors [RUNS=3] [--mag-vlaq]

UTONIA_CHECKOUT is a work tree of github.com/Pointcept/Utonia (not part of this
repository; e.g. `git --git-dir=MIRROR archive HEAD | tar -x -C DIR`). Needs torch,
spconv (PyPI's CPU wheel, with cumm), addict, timm, huggingface_hub and safetensors.

What runs is the official code, as a CPU user gets it:
- flash attention is off (flash-attn has no CPU build), so attention takes the code's own
  non-flash branch (a batched q k^T softmax v per patch), with upcasting off;
- torch-scatter, whose only use is `segment_csr` in grid pooling, has no CPU wheel on
  PyPI for this torch; when it is not installed this script puts in a `segment_csr`
  made of PyTorch's native `torch.segment_reduce` (same CSR semantics), and says so;
- spconv's CPU convolution refuses a bias ("cpu don't support act and bias"), so on the
  CPU each sparse convolution runs without it and the bias is added to its output after
  (one elementwise add; the same result);
- random weights (the released ones are on Hugging Face, out of reach here), the
  utonia-base config of REFERENCE.md section 4 (patch 1024, or MAG-VLAQ's patches with
  --mag-vlaq), curves fixed (shuffle_orders off), drop path 0, eval mode.

Timing follows the official code's own way of measuring a forward: wall time around
`model(data_dict)` under `torch.inference_mode()` after an untimed warm-up run. The forward
includes serialisation and spconv's neighbour (indice) search, as utonia_bench's
`total` includes its geometry. spconv's CPU convolution is known to race with several
threads (REFERENCE.md section 4), which changes values, not the work done.

Prints one line per run (`forward N: S s`) and `peak RSS N MiB`.

`--save DIR` also writes the model's state dict (`DIR/official_weights.safetensors`) and
the last stage of one forward on one thread (`DIR/official_output.safetensors`: `feat`,
`grid_coord`); `utonia_bench base --weights DIR/official_weights.safetensors --compare
DIR/official_output.safetensors` then runs our encoder with the same weights on the same
scan and prints the difference (the whole-model parity check).
"""
import resource
import sys
import time
import types

import torch

BASE = dict(
    in_channels=9,
    order=("z", "z-trans", "hilbert", "hilbert-trans"),
    stride=(2, 2, 2, 2),
    enc_depths=(3, 3, 3, 12, 3),
    enc_channels=(54, 108, 216, 432, 576),
    enc_num_head=(3, 6, 12, 24, 32),
    enc_patch_size=(1024, 1024, 1024, 1024, 1024),
    mlp_ratio=4,
    qkv_bias=True,
    drop_path=0.0,
    pre_norm=True,
    shuffle_orders=False,
    enable_rpe=False,
    enable_flash=False,
    upcast_attention=False,
    upcast_softmax=False,
    mask_token=True,
    enc_mode=True,
    rope_base=10,
)
MAG_VLAQ_PATCHES = (256, 256, 512, 512, 1024)
GRID_SIZE = 0.01


def install_segment_csr_shim():
    """A `torch_scatter` module with `segment_csr` on torch.segment_reduce, if the real
    one is missing. Returns whether the shim went in."""
    try:
        import torch_scatter  # noqa: F401
        return False
    except ImportError:
        pass

    def segment_csr(src, indptr, reduce="sum"):
        return torch.segment_reduce(src, reduce, offsets=indptr, axis=0)

    shim = types.ModuleType("torch_scatter")
    shim.segment_csr = segment_csr
    sys.modules["torch_scatter"] = shim
    return True


def allow_conv_bias_on_cpu():
    """spconv's CPU convolution takes no bias: run it without and add the bias after."""
    from spconv.pytorch.conv import SparseConvolution

    def forward(self, input, add_input=None):
        if self.bias is None or input.features.is_cuda:
            bias = self.bias
        else:
            bias = None
        out = self._conv_forward(self.training, input, self.weight, bias, add_input,
                                 name=self.name, sparse_unique_name=self._sparse_unique_name,
                                 act_type=self.act_type, act_alpha=self.act_alpha,
                                 act_beta=self.act_beta)
        if bias is None and self.bias is not None:
            out = out.replace_feature(out.features + self.bias)
        return out

    SparseConvolution.forward = forward


def save_parity(model, data, save_dir):
    """The state dict and one single-threaded forward's last stage, for utonia_bench."""
    import os
    from safetensors.torch import save_file
    os.makedirs(save_dir, exist_ok=True)
    state = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()
             if v.dtype.is_floating_point}
    weights = os.path.join(save_dir, "official_weights.safetensors")
    save_file(state, weights)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with torch.inference_mode():
        out = model(data())
    torch.set_num_threads(threads)
    output = os.path.join(save_dir, "official_output.safetensors")
    save_file({"feat": out.feat.contiguous().float(),
               "grid_coord": out.grid_coord.contiguous().float()}, output)
    print(f"wrote {len(state)} tensors to {weights} and the last stage "
          f"({out.feat.shape[0]} x {out.feat.shape[1]}) to {output}")


def fix_pooling_curves():
    """GridPooling has its own shuffle flag (default on): fix the curves there too."""
    import utonia.model as official
    pool_init = official.GridPooling.__init__

    def fixed_pool_init(self, *a, **kw):
        kw["shuffle_orders"] = False
        pool_init(self, *a, **kw)

    official.GridPooling.__init__ = fixed_pool_init


def main():
    save_dir = None
    if "--save" in sys.argv:
        i = sys.argv.index("--save")
        if i + 1 >= len(sys.argv):
            raise SystemExit("--save needs a directory")
        save_dir = sys.argv[i + 1]
    args = [a for a in sys.argv[1:] if not a.startswith("--") and a != save_dir]
    if len(args) < 2:
        raise SystemExit(__doc__)
    checkout, scan_path = args[0], args[1]
    runs = int(args[2]) if len(args) > 2 else 3
    shim = install_segment_csr_shim()
    sys.path.insert(0, checkout)
    try:
        from utonia.model import PointTransformerV3
    except ImportError as e:
        raise SystemExit(f"{checkout}: cannot import the official utonia package ({e})")
    from safetensors.torch import load_file
    allow_conv_bias_on_cpu()

    config = dict(BASE)
    if "--mag-vlaq" in sys.argv:
        config["enc_patch_size"] = MAG_VLAQ_PATCHES
    fix_pooling_curves()

    scan = load_file(scan_path)
    n = scan["coord"].shape[0]
    torch.manual_seed(0)
    model = PointTransformerV3(**config).eval()
    params = sum(p.numel() for p in model.parameters())
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU capability "
          f"{torch.backends.cpu.get_cpu_capability()}; segment_csr: "
          f"{'torch.segment_reduce shim' if shim else 'torch_scatter'}")
    print(f"official PointTransformerV3 (encoder), {params} parameters, patches "
          f"{config['enc_patch_size']}; scan {n} voxels from {scan_path}")

    def data():
        return {
            "coord": scan["coord"].clone(),
            "grid_coord": scan["grid_coord"].round().to(torch.int64),
            "feat": scan["feat"].clone(),
            "offset": torch.tensor([n], dtype=torch.int64),
            "grid_size": torch.tensor(GRID_SIZE),
        }

    if save_dir is not None:
        save_parity(model, data, save_dir)

    with torch.inference_mode():
        out = model(data())
        print(f"warm-up done: {out.feat.shape[0]} voxels x {out.feat.shape[1]} at the last stage")
        for run in range(runs):
            d = data()
            t = time.perf_counter()
            out = model(d)
            checksum = float(out.feat.sum())
            print(f"forward {run}: {time.perf_counter() - t:.2f} s (checksum {checksum:.3f})")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
