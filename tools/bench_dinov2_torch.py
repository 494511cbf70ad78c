#!/usr/bin/env python3
"""PyTorch baseline for crates/magvlaq-train/benches/dinov2.rs (same cases, same output).

HF transformers Dinov2Model (SDPA attention where available, else eager) with random weights, 224 x 224, batch 8,
torch.set_num_threads(2): forward (inference mode) of ViT-S/14 and ViT-B/14, and the
training step (forward + backward + AdamW step, loss = mean of the final-normed patch
tokens) with the last 2 blocks and the final norm trainable. "train-*-prefix" runs the
same step on a precomputed frozen prefix (PyTorch with a cache of its own), for reference.
Each case runs in a child process; peak memory is the child's VmHWM.

    python3 tools/bench_dinov2_torch.py [reps]
Prints `case=<name> ms_per_image=<best> peak_mb=<VmHWM>` per case.
DINOV2_BENCH_SERVE=<case> serves one case step by step on stdin instead (see
tools/bench_dinov2_paired.py).
"""
import os
import subprocess
import sys
import time

BATCH, SIZE, THREADS, TRAINABLE, WARMUP, LR, SEED = 8, 224, 2, 2, 1, 1e-5, 17
PRESETS = {"s": (384, 12, 6), "b": (768, 12, 12)}
CASES = ["fwd-s", "fwd-b", "train-s", "train-s-prefix", "train-b", "train-b-prefix"]


def peak_mb():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return 0.0


def best_ms(fn, reps):
    for _ in range(WARMUP):
        fn()
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        best = min(best, (time.perf_counter() - t) * 1e3)
    return best


def case_step(case):
    """The step function of a case (model and inputs built, nothing run yet)."""
    import torch
    from transformers import Dinov2Config, Dinov2Model

    torch.set_num_threads(THREADS)
    torch.manual_seed(SEED)
    kind, p, *rest = case.split("-")
    dim, depth, heads = PRESETS[p]
    # SDPA where this torch + transformers pair has it for DINOv2 (torch >= 2.0 and
    # transformers >= 4.41); eager attention otherwise (Debian's torch 1.13), said on stderr.
    model = None
    for attn in ("sdpa", "eager"):
        cfg = Dinov2Config(hidden_size=dim, num_hidden_layers=depth, num_attention_heads=heads,
                           intermediate_size=4 * dim, image_size=518, patch_size=14,
                           layer_norm_eps=1e-6, hidden_act="gelu", attn_implementation=attn)
        try:
            model = Dinov2Model(cfg)
            break
        except (ValueError, ImportError) as e:
            print(f"bench_dinov2_torch: no {attn} attention here ({str(e)[:80]}...)", file=sys.stderr)
    print(f"bench_dinov2_torch: torch {torch.__version__}, {attn} attention", file=sys.stderr)
    x = torch.randn(BATCH, 3, SIZE, SIZE)
    if kind == "fwd":
        model.eval()

        def step():
            with torch.inference_mode():
                model(pixel_values=x).last_hidden_state
    else:
        model.train()
        cfg_drop = [m for m in model.modules() if isinstance(m, torch.nn.Dropout)]
        assert all(m.p == 0.0 for m in cfg_drop)
        trainable = [f"encoder.layer.{i}." for i in range(depth - TRAINABLE, depth)] + ["layernorm."]
        for name, prm in model.named_parameters():
            prm.requires_grad_(any(name.startswith(t) for t in trainable))
        opt = torch.optim.AdamW([q for q in model.parameters() if q.requires_grad], lr=LR)
        layers = model.encoder.layer
        if rest == ["prefix"]:
            with torch.no_grad():
                h = model.embeddings(x)
                for blk in layers[: depth - TRAINABLE]:
                    h = blk(h)
                    h = h[0] if isinstance(h, tuple) else h
            prefix = h.detach()

            def tokens():
                h = prefix
                for blk in layers[depth - TRAINABLE:]:
                    h = blk(h)
                    h = h[0] if isinstance(h, tuple) else h
                return model.layernorm(h)
        else:
            def tokens():
                return model(pixel_values=x).last_hidden_state

        def step():
            loss = tokens()[:, 1:].mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return step


def run_case(case, reps):
    ms = best_ms(case_step(case), reps)
    print(f"case={case} ms_per_image={ms / BATCH:.2f} peak_mb={peak_mb():.0f}", flush=True)


def serve(case):
    """Serve mode, for tools/bench_dinov2_paired.py: warm up, print `ready`, then run one
    step per `step` line on stdin and print `ms=<wall ms per batch>`; at EOF `peak_mb=`."""
    step = case_step(case)
    for _ in range(WARMUP):
        step()
    print("ready", flush=True)
    for line in iter(sys.stdin.readline, ""):
        if line.strip() != "step":
            raise SystemExit("serve mode reads `step` lines")
        t = time.perf_counter()
        step()
        print(f"ms={(time.perf_counter() - t) * 1e3:.3f}", flush=True)
    print(f"peak_mb={peak_mb():.0f}", flush=True)


def main():
    if os.environ.get("DINOV2_BENCH_SERVE"):
        serve(os.environ["DINOV2_BENCH_SERVE"])
        return
    reps = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    case = os.environ.get("DINOV2_BENCH_CASE")
    if case:
        run_case(case, reps)
        return
    import torch
    print(f"# PyTorch {torch.__version__} DINOv2 (HF, SDPA), {SIZE}x{SIZE}, batch {BATCH}, "
          f"{THREADS} threads, best of {reps}", flush=True)
    wanted = os.environ.get("DINOV2_BENCH_CASES") or ",".join(CASES)
    for c in [c for c in wanted.split(",") if c]:
        env = dict(os.environ, DINOV2_BENCH_CASE=c)
        subprocess.run([sys.executable, __file__, str(reps)], env=env, check=True)


if __name__ == "__main__":
    main()
