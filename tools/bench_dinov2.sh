#!/usr/bin/env bash
# Runs the burn-flex DINOv2 benchmark (crates/magvlaq-train/benches/dinov2.rs) and the
# PyTorch baseline (tools/bench_dinov2_torch.py, needs torch + transformers) on this
# machine, each ROUNDS times, and prints the best ms/image of each case and the ratio
# burn / PyTorch. The burn side runs with BURN_GLIBC_TUNABLES (default: large buffers
# come from the heap and stay mapped, which removes the mmap/munmap + page-fault churn of
# burn-flex's per-op allocations, ~15% of its forward); set BURN_GLIBC_TUNABLES= (empty)
# for the plain allocator. PyTorch runs with the environment as it is.
#   tools/bench_dinov2.sh [ROUNDS=2] [REPS=3]
set -euo pipefail
cd "$(dirname "$0")/.."
ROUNDS=${1:-2}
REPS=${2:-3}
BURN_TUNABLES=${BURN_GLIBC_TUNABLES-glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=1073741824}
FEATURES=${DINOV2_BENCH_FEATURES-}
OUT=$(mktemp -d)
cargo bench -p magvlaq-train --bench dinov2 ${FEATURES:+--features "$FEATURES"} --no-run >/dev/null 2>&1
for r in $(seq "$ROUNDS"); do
  GLIBC_TUNABLES=$BURN_TUNABLES DINOV2_BENCH_REPS=$REPS cargo bench -q -p magvlaq-train --bench dinov2 ${FEATURES:+--features "$FEATURES"} 2>/dev/null \
    | sed "s/^case=/round=$r case=/" | tee -a "$OUT/burn.txt"
  # PyTorch has no cache of ours: its cases are the uncached and the "prefix" ones.
  TORCH_CASES=$(echo "${DINOV2_BENCH_CASES:-}" | tr ',' '\n' | sed 's/-cached$//' | sort -u | paste -sd, -)
  DINOV2_BENCH_CASES=$TORCH_CASES python3 tools/bench_dinov2_torch.py "$REPS" | sed "s/^case=/round=$r case=/" | tee -a "$OUT/torch.txt"
done
python3 - "$OUT/burn.txt" "$OUT/torch.txt" <<'PY'
import re, sys
def parse(path):
    rows = []
    for line in open(path):
        m = re.match(r"round=(\d+) case=(\S+) ms_per_image=(\S+) peak_mb=(\S+)", line)
        if m:
            rows.append((int(m.group(1)), m.group(2), float(m.group(3)), float(m.group(4))))
    return rows
def best(rows):
    out = {}
    for _, c, ms, mb in rows:
        old = out.get(c)
        out[c] = (min(ms, old[0]) if old else ms, max(mb, old[1]) if old else mb)
    return out
br, tr = parse(sys.argv[1]), parse(sys.argv[2])
b, t = best(br), best(tr)
print(f"\n{'case':<16}{'burn ms/img':>12}{'torch ms/img':>14}{'ratio':>8}{'burn MB':>9}{'torch MB':>10}")
for c in ["fwd-s", "fwd-b", "train-s", "train-s-cached", "train-b", "train-b-cached"]:
    ref = c.replace("-cached", "") if c.endswith("-cached") else c
    if c in b and ref in t:
        print(f"{c:<16}{b[c][0]:>12.1f}{t[ref][0]:>14.1f}{b[c][0] / t[ref][0]:>8.2f}{b[c][1]:>9.0f}{t[ref][1]:>10.0f}")
# The machine's speed drifts between rounds; the ratio of the runs of one round (minutes
# apart) is steadier than the ratio of two bests taken at different times.
print(f"\n{'case':<16}{'per-round ratios':>40}{'median':>8}")
for c in ["fwd-s", "fwd-b", "train-s", "train-s-cached", "train-b", "train-b-cached"]:
    ref = c.replace("-cached", "")
    rs = sorted(bm / tm for (r1, c1, bm, _) in br if c1 == c for (r2, c2, tm, _) in tr if c2 == ref and r2 == r1)
    if rs:
        med = rs[len(rs) // 2] if len(rs) % 2 else (rs[len(rs) // 2 - 1] + rs[len(rs) // 2]) / 2
        print(f"{c:<16}{' '.join(f'{x:.2f}' for x in rs):>40}{med:>8.2f}")
for c in ["train-s-prefix", "train-b-prefix"]:
    if c in t:
        print(f"{c:<16}{'':>12}{t[c][0]:>14.1f}{'':>8}{'':>9}{t[c][1]:>10.0f}")
print("ratio: burn / PyTorch uncached (cached rows: burn cached / PyTorch uncached step);")
print("train-*-prefix: PyTorch on a precomputed frozen prefix, for reference.")
PY
