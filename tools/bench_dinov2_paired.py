#!/usr/bin/env python3
"""Step-by-step paired comparison of a burn-flex DINOv2 case and a PyTorch case.

This VM's speed drifts by up to 2x within minutes, so bests taken minutes apart (as in
tools/bench_dinov2.sh) can be 1.5x off. Here both sides stay loaded in their own process
(crates/magvlaq-train/benches/dinov2.rs and tools/bench_dinov2_torch.py in serve mode)
and take turns, one step each, a short pause between steps (so neither side's idle
threads still spin when the other starts), in the order A B B A A B ... (so a steady
drift favours neither side). Each pair of neighbouring steps gives a ratio burn / PyTorch;
the median of those ratios is the figure to quote, their spread shows how far to trust it.

    tools/bench_dinov2_paired.py [PAIRS=12] [BURN_CASE=train-s-cached] [TORCH_CASE=train-s]

TORCH_CASE `burn:<case>` pairs two burn cases instead (fwd-s-bf16 against burn:fwd-s:
the bf16 path against f32 in the same pairing); with `DINOV2_BENCH_BASELINE=<binary>` that
side runs another build's bench binary (a copy of an older commit's), to pair a change
against what it replaces.

The burn benchmark binary must be built first (tools/bench_dinov2.sh builds it; or
`cargo bench -p magvlaq-train --bench dinov2 --no-run`); its path is
found from cargo's JSON messages. Needs torch + transformers.
"""
import json
import os
import statistics
import subprocess
import sys
import time

BATCH = 8
PAUSE_S = 0.5
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BURN_TUNABLES = "glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=1073741824"


def burn_binary():
    features = os.environ.get("DINOV2_BENCH_FEATURES", "")
    cmd = ["cargo", "bench", "-p", "magvlaq-train", "--bench", "dinov2", "--no-run",
           "--message-format=json"] + (["--features", features] if features else [])
    out = subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True).stdout
    for line in out.splitlines():
        msg = json.loads(line)
        if msg.get("reason") == "compiler-artifact" and msg.get("target", {}).get("name") == "dinov2" \
                and msg.get("executable"):
            return msg["executable"]
    raise SystemExit("tools/bench_dinov2_paired.py: cargo reported no dinov2 bench executable")


class Side:
    def __init__(self, name, cmd, case, env):
        self.name, self.times = name, []
        env = dict(os.environ, DINOV2_BENCH_SERVE=case, **env)
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, bufsize=1)
        self.expect("ready")

    def expect(self, prefix):
        line = self.proc.stdout.readline()
        if not line.startswith(prefix):
            raise SystemExit(f"{self.name} side: expected {prefix!r}, got {line!r} "
                             f"(exit status {self.proc.poll()})")
        return line.strip()

    def step(self):
        self.proc.stdin.write("step\n")
        self.proc.stdin.flush()
        ms = float(self.expect("ms=")[3:])
        self.times.append(ms)
        time.sleep(PAUSE_S)
        return ms

    def close(self):
        self.proc.stdin.close()
        peak = self.expect("peak_mb=")[8:]
        self.proc.wait()
        return float(peak)


def main():
    pairs = int(sys.argv[1]) if len(sys.argv) > 1 else 12
    burn_case = sys.argv[2] if len(sys.argv) > 2 else "train-s-cached"
    torch_case = sys.argv[3] if len(sys.argv) > 3 else "train-s"
    exe = burn_binary()
    tunables = os.environ.get("BURN_GLIBC_TUNABLES", BURN_TUNABLES)
    burn = Side("burn", [exe], burn_case, {"GLIBC_TUNABLES": tunables} if tunables else {})
    if torch_case.startswith("burn:"):
        torch_case = torch_case[len("burn:"):]
        baseline = os.environ.get("DINOV2_BENCH_BASELINE", exe)
        torch = Side("burn-b", [baseline], torch_case, {"GLIBC_TUNABLES": tunables} if tunables else {})
    else:
        torch = Side("torch", [sys.executable, os.path.join(ROOT, "tools", "bench_dinov2_torch.py")],
                     torch_case, {})
    ratios = []
    for i in range(pairs):
        first, second = (burn, torch) if i % 2 == 0 else (torch, burn)
        a, b = first.step(), second.step()
        ratios.append(a / b if first is burn else b / a)
        print(f"pair {i + 1:>2}: burn {burn.times[-1] / BATCH:7.1f} ms/img  "
              f"torch {torch.times[-1] / BATCH:7.1f} ms/img  ratio {ratios[-1]:.3f}", flush=True)
    peaks = burn.close(), torch.close()
    q = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else ratios * 3
    other = "burn" if torch.name == "burn-b" else "PyTorch"
    print(f"\nburn {burn_case} / {other} {torch_case}, {pairs} pairs, batch {BATCH}")
    print(f"| | burn {burn_case} | {other} {torch_case} |")
    print("|---|---:|---:|")
    print(f"| best ms/img | {min(burn.times) / BATCH:.1f} | {min(torch.times) / BATCH:.1f} |")
    print(f"| median ms/img | {statistics.median(burn.times) / BATCH:.1f} | "
          f"{statistics.median(torch.times) / BATCH:.1f} |")
    print(f"| peak MB | {peaks[0]:.0f} | {peaks[1]:.0f} |")
    print(f"ratio per pair: median {statistics.median(ratios):.3f}, quartiles {q[0]:.3f} - {q[2]:.3f}, "
          f"range {min(ratios):.3f} - {max(ratios):.3f}")


if __name__ == "__main__":
    main()
