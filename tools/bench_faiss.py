#!/usr/bin/env python3
"""faiss-cpu baselines on the data written by the Rust index benchmark.

Reads the .npy files that `cargo bench -p magvlaq-retrieval --bench index` writes when
MAGVLAQ_BENCH_NPY_DIR is set, and times, with the same k and thread count:

- exact: IndexFlatL2 (f32) top-10 for query batches 1, 10 and 1000, and
  IndexScalarQuantizer QT_fp16 (f16 storage) for batches up to --sq-max-batch (it has
  no BLAS path: 1000 queries take minutes) (exact_db.npy, exact_queries.npy);
- HNSW: IndexHNSWFlat (M = 32, efConstruction = 200) build time, recall@10 against
  IndexFlatL2, batch-1000 throughput and single-thread batch-1 latency for an efSearch
  sweep, on hnsw_{uniform,clustered}_{db,queries}.npy.

Setup (outside the repository):
    python3 -m venv /work/venv-faiss && /work/venv-faiss/bin/pip install faiss-cpu numpy
Run:
    /work/venv-faiss/bin/python tools/bench_faiss.py --dir /tmp/magvlaq-bench [--part exact|hnsw|all]

Timings are best-of-N after one warm-up run; nothing is asserted.
"""

import argparse
import gc
import os
import time

import faiss
import numpy as np

K = 10
LATENCY_QUERIES = 300


def best_of(repeats, f):
    f()
    best = float("inf")
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best


def load(dir_, name):
    a = np.load(os.path.join(dir_, name))
    assert a.dtype == np.float32 and a.ndim == 2, (name, a.dtype, a.shape)
    return np.ascontiguousarray(a)


def recall(approx, exact, k=K):
    return float(np.mean([len(set(a[:k]) & set(e[:k])) / min(k, len(e)) for a, e in zip(approx, exact)]))


def bench_exact(args):
    db = load(args.dir, "exact_db.npy")
    qs = load(args.dir, "exact_queries.npy")
    n, d = db.shape
    print(f"faiss exact: {n} x {d}, {faiss.omp_get_max_threads()} threads")
    print("| index | batch | time (ms) | per query (ms) |")
    print("|---|---:|---:|---:|")
    flat = faiss.IndexFlatL2(d)
    flat.add(db)
    for b in args.batches:
        t = best_of(args.repeats, lambda: flat.search(qs[:b], K))
        print(f"| IndexFlatL2 | {b} | {t * 1e3:.1f} | {t * 1e3 / b:.3f} |", flush=True)
    del flat
    gc.collect()
    sq = faiss.IndexScalarQuantizer(d, faiss.ScalarQuantizer.QT_fp16, faiss.METRIC_L2)
    sq.train(db[:1000])
    sq.add(db)
    del db
    gc.collect()
    # No BLAS path for the scalar quantizer: a batch of 1000 takes minutes; cap it.
    for b in [b for b in args.batches if b <= args.sq_max_batch]:
        t = best_of(args.repeats, lambda: sq.search(qs[:b], K))
        print(f"| IndexScalarQuantizer fp16 | {b} | {t * 1e3:.1f} | {t * 1e3 / b:.3f} |", flush=True)


def bench_hnsw(args):
    for kind in args.kinds:
        db = load(args.dir, f"hnsw_{kind}_db.npy")
        qs = load(args.dir, f"hnsw_{kind}_queries.npy")
        n, d = db.shape
        flat = faiss.IndexFlatL2(d)
        flat.add(db)
        _, truth = flat.search(qs, K)
        del flat
        index = faiss.IndexHNSWFlat(d, args.m)
        index.hnsw.efConstruction = args.ef_construction
        t = time.perf_counter()
        index.add(db)
        build = time.perf_counter() - t
        print()
        print(
            f"faiss HNSW, {kind}: {n} x {d}, M = {args.m}, efConstruction = {args.ef_construction}, "
            f"build {build:.1f} s ({faiss.omp_get_max_threads()} threads)"
        )
        print(f"| data | efSearch | recall@10 | batch {len(qs)} (ms) | queries/s | batch 1, 1 thread (us/query) |")
        print("|---|---:|---:|---:|---:|---:|")
        for ef in args.efs:
            index.hnsw.efSearch = ef
            out = {}

            def batch():
                out["i"] = index.search(qs, K)[1]

            tb = best_of(min(args.repeats, 2), batch)
            r = recall(out["i"], truth)
            threads = faiss.omp_get_max_threads()
            faiss.omp_set_num_threads(1)
            lq = qs[:LATENCY_QUERIES]

            def one_by_one():
                for i in range(len(lq)):
                    index.search(lq[i : i + 1], K)

            tl = best_of(min(args.repeats, 2), one_by_one)
            faiss.omp_set_num_threads(threads)
            print(
                f"| {kind} | {ef} | {r:.4f} | {tb * 1e3:.1f} | {len(qs) / tb:.0f} | {tl * 1e6 / len(lq):.0f} |",
                flush=True,
            )
        del index, db
        gc.collect()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dir", required=True, help="folder of the .npy files (MAGVLAQ_BENCH_NPY_DIR)")
    p.add_argument("--part", default="all", choices=["exact", "hnsw", "all"])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--batches", default="1,10,1000")
    p.add_argument("--efs", default="16,32,64,128,256,512")
    p.add_argument("--sq-max-batch", type=int, default=10, help="largest batch timed for the fp16 index")
    p.add_argument("--kinds", default="uniform,clustered", help="HNSW data kinds")
    p.add_argument("--m", type=int, default=32)
    p.add_argument("--ef-construction", type=int, default=200)
    args = p.parse_args()
    args.batches = [int(v) for v in args.batches.split(",")]
    args.efs = [int(v) for v in args.efs.split(",")]
    args.kinds = [v.strip() for v in args.kinds.split(",") if v.strip()]
    faiss.omp_set_num_threads(args.threads)
    print(f"faiss {faiss.__version__}")
    if args.part in ("exact", "all"):
        bench_exact(args)
    if args.part in ("hnsw", "all"):
        bench_hnsw(args)


if __name__ == "__main__":
    main()
