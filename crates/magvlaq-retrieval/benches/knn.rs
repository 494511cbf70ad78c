//! Exact k-NN throughput against the matrix-product floor.
//!
//! 100,000 x 512 random unit f32 database, 1,000 queries, k = 10. Prints the k-NN time,
//! the time of one `gemm` product of the same size (1000x512 times 512x100000, same
//! threads) and their ratio (target <= 2.0), then the 1-query latency against the time
//! to stream the database once (a parallel sum over it).
//!
//! `cargo bench -p magvlaq-retrieval`; `MAGVLAQ_BENCH_SWEEP=1` also times other block
//! sizes, query chunks and the gemm-threads strategy.

use std::hint::black_box;
use std::time::{Duration, Instant};

use magvlaq_kernels::gemm::inner_products;
use magvlaq_retrieval::{exact_knn, l2_normalise_rows, DescriptorStore, Descriptors, KnnConfig, ParallelStrategy};
use rayon::prelude::*;

const DB_ROWS: usize = 100_000;
const QUERIES: usize = 1_000;
const DIM: usize = 512;
const K: usize = 10;
const REPEATS: usize = 5;
const LATENCY_REPEATS: usize = 20;

/// xorshift64 floats in [-1, 1), rows normalised to unit length.
fn unit_rows(rows: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut v: Vec<f32> = (0..rows * DIM)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    l2_normalise_rows(&mut v, DIM);
    v
}

/// Best wall time of `repeats` runs after one warm-up run (`repeats = 0`: the time of
/// that one run).
fn best_of(repeats: usize, mut f: impl FnMut()) -> Duration {
    let t = Instant::now();
    f();
    let first = t.elapsed();
    if repeats == 0 {
        return first;
    }
    (0..repeats)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed()
        })
        .min()
        .unwrap_or_default()
}

/// The bare product `Q D^T` on `threads` threads (the kernels crate's block product).
fn gemm_full(db: &[f32], queries: &[f32], out: &mut [f32], threads: usize) {
    inner_products(queries, db, DIM, out, threads);
}

/// Sum with independent lanes so that the loop vectorises and is bound by memory, not by
/// the latency of one running sum.
fn lane_sum(x: &[f32]) -> f32 {
    const LANES: usize = 16;
    let mut acc = [0.0f32; LANES];
    for c in x.chunks_exact(LANES) {
        for l in 0..LANES {
            acc[l] += c[l];
        }
    }
    acc.iter().sum::<f32>() + x.chunks_exact(LANES).remainder().iter().sum::<f32>()
}

fn gemm_part(db: &[f32], queries: &[f32], out: &mut [f32]) {
    inner_products(queries, db, DIM, out, 1);
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn main() {
    let threads = rayon::current_num_threads();
    let db = unit_rows(DB_ROWS, 1);
    let queries = unit_rows(QUERIES, 2);
    let ids: Vec<String> = (0..DB_ROWS).map(|i| format!("tile_{i:06}")).collect();
    let store = match DescriptorStore::new(DIM, db.clone(), ids, vec![[0.0, 0.0]; DB_ROWS]) {
        Ok(s) => s,
        Err(e) => panic!("bench store: {e}"),
    };
    let qv = match Descriptors::new(&queries, DIM) {
        Ok(v) => v,
        Err(e) => panic!("bench queries: {e}"),
    };
    println!("exact k-NN bench: database {DB_ROWS} x {DIM}, {QUERIES} queries, k = {K}, {threads} threads");

    let search = |config: &KnnConfig, q: Descriptors<'_>| match store.search(q, K, config) {
        Ok(r) => black_box(r),
        Err(e) => panic!("search: {e}"),
    };
    let default = KnnConfig::default();
    // Interleaved, best of each: the machine's speed drifts between runs.
    let mut out = vec![0.0f32; QUERIES * DB_ROWS];
    let (mut t_gemm, mut t_knn) = (Duration::MAX, Duration::MAX);
    gemm_full(&db, &queries, &mut out, threads);
    search(&default, qv);
    for _ in 0..REPEATS {
        t_gemm = t_gemm.min(best_of(0, || gemm_full(&db, &queries, &mut out, threads)));
        t_knn = t_knn.min(best_of(0, || {
            search(&default, qv);
        }));
    }
    black_box(&out);
    drop(out);
    let flops = 2.0 * (QUERIES * DB_ROWS * DIM) as f64;
    println!();
    println!("| what | time (ms) | GFLOP/s |");
    println!("|---|---:|---:|");
    println!(
        "| gemm 1000x512 . 512x100000 (baseline) | {:.1} | {:.1} |",
        ms(t_gemm),
        flops / t_gemm.as_secs_f64() / 1e9
    );
    println!("| exact k-NN, default config | {:.1} | {:.1} |", ms(t_knn), flops / t_knn.as_secs_f64() / 1e9);
    println!("ratio knn / gemm = {:.3} (target <= 2.0)", t_knn.as_secs_f64() / t_gemm.as_secs_f64());

    let one = match Descriptors::new(&queries[..DIM], DIM) {
        Ok(v) => v,
        Err(e) => panic!("bench query: {e}"),
    };
    let t_one = best_of(LATENCY_REPEATS, || {
        search(&default, one);
    });
    let t_stream = best_of(LATENCY_REPEATS, || {
        let s: f32 = db.par_chunks(DIM * 1024).map(lane_sum).sum();
        black_box(s);
    });
    let t_stream1 = best_of(LATENCY_REPEATS, || {
        black_box(lane_sum(&db));
    });
    let gib = (DB_ROWS * DIM * 4) as f64 / (1u64 << 30) as f64;
    println!();
    println!("| what | time (ms) | GiB/s |");
    println!("|---|---:|---:|");
    println!("| 1-query k-NN latency | {:.2} | {:.1} |", ms(t_one), gib / t_one.as_secs_f64());
    println!(
        "| stream database once ({threads} threads, sum) | {:.2} | {:.1} |",
        ms(t_stream),
        gib / t_stream.as_secs_f64()
    );
    println!("| stream database once (1 thread, sum) | {:.2} | {:.1} |", ms(t_stream1), gib / t_stream1.as_secs_f64());
    println!("latency / stream = {:.2}", t_one.as_secs_f64() / t_stream.as_secs_f64());

    if std::env::var_os("MAGVLAQ_BENCH_SWEEP").is_some() {
        println!();
        println!("| strategy | block_rows | query_chunk | time (ms) | ratio to gemm run beside it |");
        println!("|---|---:|---:|---:|---:|");
        for strategy in [ParallelStrategy::Tasks, ParallelStrategy::GemmThreads] {
            for block_rows in [512, 1024, 2048, 4096, 8192] {
                for query_chunk in [64, 128, 256, 512] {
                    let c = KnnConfig { block_rows, query_chunk, strategy, ..KnnConfig::default() };
                    // A fresh baseline beside every row: the machine's speed drifts.
                    let mut out = vec![0.0f32; QUERIES * DB_ROWS];
                    let base = best_of(0, || gemm_full(&db, &queries, &mut out, threads));
                    drop(out);
                    let t = best_of(0, || {
                        search(&c, qv);
                    });
                    println!(
                        "| {strategy:?} | {block_rows} | {query_chunk} | {:.1} | {:.3} |",
                        ms(t),
                        t.as_secs_f64() / base.as_secs_f64()
                    );
                }
            }
        }
        // The blocked products alone (no selection), same tiling as the Tasks strategy.
        for block_rows in [512, 1024, 2048, 4096] {
            for query_chunk in [250, 500] {
                let t = best_of(1, || {
                    queries.par_chunks(query_chunk * DIM).for_each(|q| {
                        let mut scores = vec![0.0f32; query_chunk * block_rows];
                        for d in db.chunks(block_rows * DIM) {
                            let n = d.len() / DIM;
                            let m = q.len() / DIM;
                            gemm_part(d, q, &mut scores[..m * n]);
                            black_box(&scores);
                        }
                    })
                });
                println!("products only, block {block_rows}, chunk {query_chunk}: {:.1} ms", ms(t));
            }
        }
        // The free-function path (norms computed per call) for comparison.
        let t_free = best_of(1, || {
            black_box(exact_knn(store.descriptors(), qv, K, &default).ok());
        });
        println!("exact_knn (norms per call): {:.1} ms", ms(t_free));
    }
}
