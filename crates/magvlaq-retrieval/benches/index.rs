//! Index benchmarks: exact top-10 against the memory and matrix-product floors, and HNSW
//! (usearch) build time, latency, throughput and recall@10.
//!
//! Exact part (`MAGVLAQ_BENCH_ROWS` x 512 seeded random unit rows, default 1,000,000; f32,
//! f16 and int8, with the recall@10 of f16 and int8 against f32): for query batches `MAGVLAQ_BENCH_BATCHES` (default `1,10,1000`) the search
//! time, its ratio to streaming the same matrix once from memory (a parallel XOR fold of
//! its bytes over all threads, measured beside it), and for batches above the streaming threshold the
//! ratio to the same blocked matrix products without the selection (the compute floor).
//!
//! HNSW part (`MAGVLAQ_BENCH_HNSW_ROWS` x 512, default 100,000; 1,000 queries): uniform
//! random unit rows (the hard case) and a clustered mixture (1,000 centres + noise, like
//! real descriptors): build time, recall@10 against the exact search, throughput at
//! batch 1000 and single-thread latency at batch 1, for ef in `MAGVLAQ_BENCH_EFS`
//! (default `16,32,64,128,256,512`).
//!
//! `MAGVLAQ_BENCH_HNSW_KINDS=uniform,clustered` picks the HNSW data kinds;
//! `MAGVLAQ_BENCH_PART=exact|hnsw|all` (default all); `MAGVLAQ_BENCH_REPEATS` timed runs
//! after a warm-up (best kept, default 3); `MAGVLAQ_BENCH_NPY_DIR=DIR` writes the data as
//! `.npy` for `tools/bench_faiss.py`; `MAGVLAQ_BENCH_SWEEP=1` also times both exact paths
//! for batch sizes 1..64 (the streaming threshold). No thresholds: figures only.
//!
//! `cargo bench -p magvlaq-retrieval --bench index`

use std::hint::black_box;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use half::f16;
use magvlaq_kernels::gemm::inner_products;
use magvlaq_retrieval::npy::write_npy;
use magvlaq_retrieval::quant::quantize_rows;
use magvlaq_retrieval::{
    exact_knn_rows, l2_normalise_rows, recall_against, squared_norms_rows, Descriptors, Hnsw, HnswParams, KnnConfig,
    KnnResult, RowData, DEFAULT_BLOCK_ROWS, DEFAULT_QUERY_CHUNK,
};
use rayon::prelude::*;

const DIM: usize = 512;
const K: usize = 10;
const QUERIES: usize = 1000;
const DEFAULT_ROWS: usize = 1_000_000;
const DEFAULT_HNSW_ROWS: usize = 100_000;
const CENTRES: usize = 1000;
/// Norm of the noise added to a centre, relative to the unit centre.
const NOISE_NORM: f32 = 0.5;
/// Rows generated per parallel task (each with its own seed).
const GEN_CHUNK_ROWS: usize = 4096;
/// Queries timed one at a time for the batch-1 HNSW latency.
const LATENCY_QUERIES: usize = 300;
/// Rows summed per task when streaming the matrix.
const STREAM_CHUNK: usize = 1 << 16;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn env_list(name: &str, default: &[usize]) -> Vec<usize> {
    match std::env::var(name) {
        Ok(v) => v.split(',').filter_map(|s| s.trim().parse().ok()).collect(),
        Err(_) => default.to_vec(),
    }
}

struct XorShift(u64);

impl XorShift {
    fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    fn uniform(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn below(&mut self, n: usize) -> usize {
        ((self.uniform() * 0.5 + 0.5) * n as f32) as usize % n
    }
}

/// `rows` seeded rows made by `row(rng, out)` in parallel chunks, then unit-normalised.
fn generate(rows: usize, seed: u64, row: impl Fn(&mut XorShift, &mut [f32]) + Sync) -> Vec<f32> {
    let mut v = vec![0.0f32; rows * DIM];
    v.par_chunks_mut(GEN_CHUNK_ROWS * DIM).enumerate().for_each(|(c, chunk)| {
        let mut rng = XorShift::new(seed ^ ((c as u64 + 1) << 20));
        chunk.chunks_exact_mut(DIM).for_each(|r| row(&mut rng, r));
        l2_normalise_rows(chunk, DIM);
    });
    v
}

/// Uniform random directions (coordinates uniform in [-1, 1), normalised).
fn uniform_rows(rows: usize, seed: u64) -> Vec<f32> {
    generate(rows, seed, |rng, r| r.iter_mut().for_each(|x| *x = rng.uniform()))
}

/// Unit rows near one of `centres` (`[c, DIM]`, chosen uniformly): centre + noise of norm
/// about [`NOISE_NORM`], normalised.
fn clustered_rows(rows: usize, centres: &[f32], seed: u64) -> Vec<f32> {
    let n_centres = centres.len() / DIM;
    // Uniform in [-1, 1) has variance 1/3: scale so that the noise vector has NOISE_NORM.
    let scale = NOISE_NORM * (3.0 / DIM as f32).sqrt();
    generate(rows, seed, |rng, r| {
        let c = rng.below(n_centres);
        for (x, m) in r.iter_mut().zip(&centres[c * DIM..(c + 1) * DIM]) {
            *x = m + scale * rng.uniform();
        }
    })
}

fn best_of(repeats: usize, mut f: impl FnMut()) -> Duration {
    f();
    (0..repeats.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed()
        })
        .min()
        .unwrap_or_default()
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Streams a matrix once from memory: a parallel XOR fold of its bytes as u64 words in
/// independent lanes (one vector instruction per 16 bytes even with SSE2, so that the
/// loop is bound by memory and the same for f32 and f16 rows).
fn stream_bytes<T: Sync>(x: &[T]) -> u64 {
    const LANES: usize = 16;
    // SAFETY: the matrix's elements are plain f32 or f16 values: every bit pattern is a
    // valid u64 and the view does not outlive `x`; align_to keeps the alignment.
    let (head, words, tail) = unsafe { x.align_to::<u64>() };
    let edge = (std::mem::size_of_val(head) + std::mem::size_of_val(tail)) as u64;
    words
        .par_chunks(STREAM_CHUNK * LANES)
        .map(|part| {
            let mut acc = [0u64; LANES];
            for c in part.chunks_exact(LANES) {
                for l in 0..LANES {
                    acc[l] ^= c[l];
                }
            }
            acc.iter().fold(0, |a, b| a ^ b)
        })
        .reduce(|| edge, |a, b| a ^ b)
}

/// The products of the blocked search without the selection: rayon tasks over (query
/// chunk x database block), single-threaded gemm into a reused score block.
fn products_only(db: &[f32], queries: &[f32]) {
    let chunk = DEFAULT_QUERY_CHUNK.min((queries.len() / DIM).div_ceil(rayon::current_num_threads()));
    queries.par_chunks(chunk * DIM).for_each(|q| {
        let m = q.len() / DIM;
        let mut scores = vec![0.0f32; m * DEFAULT_BLOCK_ROWS];
        for d in db.chunks(DEFAULT_BLOCK_ROWS * DIM) {
            let n = d.len() / DIM;
            let out = &mut scores[..m * n];
            inner_products(q, d, DIM, out, 1);
            black_box(&scores);
        }
    });
}

fn view(q: &[f32]) -> Descriptors<'_> {
    match Descriptors::new(q, DIM) {
        Ok(v) => v,
        Err(e) => panic!("queries: {e}"),
    }
}

fn exact(data: RowData<'_>, norms: &[f32], q: &[f32], config: &KnnConfig) -> KnnResult {
    match exact_knn_rows(data, DIM, norms, view(q), K, config) {
        Ok(r) => r,
        Err(e) => panic!("exact search: {e}"),
    }
}

fn npy_dir() -> Option<PathBuf> {
    let dir = PathBuf::from(std::env::var_os("MAGVLAQ_BENCH_NPY_DIR")?);
    if let Err(e) = std::fs::create_dir_all(&dir) {
        panic!("{}: {e}", dir.display());
    }
    Some(dir)
}

fn save(name: &str, data: &[f32]) {
    if let Some(dir) = npy_dir() {
        let path = dir.join(name);
        if let Err(e) = write_npy(&path, data, data.len() / DIM, DIM) {
            panic!("{e}");
        }
        println!("wrote {}", path.display());
    }
}

fn bench_exact(repeats: usize) {
    let n = env_usize("MAGVLAQ_BENCH_ROWS", DEFAULT_ROWS);
    let batches = env_list("MAGVLAQ_BENCH_BATCHES", &[1, 10, 1000]);
    let threads = rayon::current_num_threads();
    let t = Instant::now();
    let db = uniform_rows(n, 1);
    let queries = uniform_rows(QUERIES, 2);
    println!(
        "exact: {n} x {DIM} uniform unit rows, {threads} threads, data made in {:.1} s",
        t.elapsed().as_secs_f64()
    );
    save("exact_db.npy", &db);
    save("exact_queries.npy", &queries);
    let h: Vec<f16> = db.par_iter().map(|&v| f16::from_f32(v)).collect();
    let (norms, norms16) = match (squared_norms_rows(RowData::F32(&db), DIM), squared_norms_rows(RowData::F16(&h), DIM))
    {
        (Ok(a), Ok(b)) => (a, b),
        (Err(e), _) | (_, Err(e)) => panic!("norms: {e}"),
    };
    let (mut q8, mut s8) = (Vec::new(), Vec::new());
    quantize_rows(&db, DIM, &mut q8, &mut s8);
    let i8_rows = RowData::I8 { q: &q8, scales: &s8 };
    let norms8 = squared_norms_rows(i8_rows, DIM).unwrap_or_else(|e| panic!("norms: {e}"));
    let config = KnnConfig::default();
    // Recall@10 of each storage type against the f32 search, over every query.
    let truth = exact(RowData::F32(&db), &norms, &queries, &config);
    for (label, data, norms) in [("f16", RowData::F16(&h), &norms16), ("i8", i8_rows, &norms8)] {
        let found = exact(data, norms, &queries, &config);
        println!(
            "recall@{K} of {label} rows against f32 ({QUERIES} queries): {:.4}",
            recall_against(&found, &truth, K)
        );
    }
    println!();
    println!("| rows | batch | time (ms) | per query (ms) | stream once (ms) | ratio to stream | products only (ms) | ratio to products |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for (label, data, norms) in
        [("f32", RowData::F32(&db), &norms), ("f16", RowData::F16(&h), &norms16), ("i8", i8_rows, &norms8)]
    {
        for &b in &batches {
            let q = &queries[..b.min(QUERIES) * DIM];
            let t_knn = best_of(repeats, || {
                black_box(exact(data, norms, q, &config));
            });
            let t_stream = best_of(repeats, || match data {
                RowData::F32(d) => {
                    black_box(stream_bytes(d));
                }
                RowData::F16(d) => {
                    black_box(stream_bytes(d));
                }
                RowData::I8 { q, scales } => {
                    black_box((stream_bytes(q), stream_bytes(scales)));
                }
            });
            let ratio = t_knn.as_secs_f64() / t_stream.as_secs_f64();
            if b > config.stream_max_queries && label == "f32" {
                let t_prod = best_of(repeats.min(2), || products_only(&db, q));
                let gflops = 2.0 * (b * n * DIM) as f64 / t_prod.as_secs_f64() / 1e9;
                println!(
                    "| {label} | {b} | {:.1} | {:.3} | {:.1} | {ratio:.2} | {:.1} ({gflops:.0} GFLOP/s) | {:.2} |",
                    ms(t_knn),
                    ms(t_knn) / b as f64,
                    ms(t_stream),
                    ms(t_prod),
                    t_knn.as_secs_f64() / t_prod.as_secs_f64()
                );
            } else {
                println!(
                    "| {label} | {b} | {:.1} | {:.3} | {:.1} | {ratio:.2} | | |",
                    ms(t_knn),
                    ms(t_knn) / b as f64,
                    ms(t_stream)
                );
            }
        }
    }
    if std::env::var_os("MAGVLAQ_BENCH_SWEEP").is_some() {
        println!();
        println!("| batch | streaming (ms) | blocked products (ms) | stream once (ms) |");
        println!("|---:|---:|---:|---:|");
        for b in [1, 2, 4, 8, 16, 32, 64, 128, 256] {
            let q = &queries[..b * DIM];
            let s = KnnConfig { stream_max_queries: usize::MAX, ..config };
            let g = KnnConfig { stream_max_queries: 0, ..config };
            let ts = best_of(repeats.min(2), || {
                black_box(exact(RowData::F32(&db), &norms, q, &s));
            });
            let tg = best_of(repeats.min(2), || {
                black_box(exact(RowData::F32(&db), &norms, q, &g));
            });
            let t_stream = best_of(repeats.min(2), || {
                black_box(stream_bytes(&db));
            });
            println!("| {b} | {:.1} | {:.1} | {:.1} |", ms(ts), ms(tg), ms(t_stream));
        }
    }
}

fn bench_hnsw(repeats: usize) {
    let n = env_usize("MAGVLAQ_BENCH_HNSW_ROWS", DEFAULT_HNSW_ROWS);
    let efs = env_list("MAGVLAQ_BENCH_EFS", &[16, 32, 64, 128, 256, 512]);
    let params = HnswParams::default();
    let one = match rayon::ThreadPoolBuilder::new().num_threads(1).build() {
        Ok(p) => p,
        Err(e) => panic!("1-thread pool: {e}"),
    };
    let centres = uniform_rows(CENTRES, 100);
    let kinds = std::env::var("MAGVLAQ_BENCH_HNSW_KINDS").unwrap_or_else(|_| "uniform,clustered".into());
    for kind in kinds.split(',').map(str::trim).filter(|k| matches!(*k, "uniform" | "clustered")) {
        let (db, qs) = match kind {
            "uniform" => (uniform_rows(n, 11), uniform_rows(QUERIES, 12)),
            _ => (clustered_rows(n, &centres, 21), clustered_rows(QUERIES, &centres, 22)),
        };
        save(&format!("hnsw_{kind}_db.npy"), &db);
        save(&format!("hnsw_{kind}_queries.npy"), &qs);
        let norms = match squared_norms_rows(RowData::F32(&db), DIM) {
            Ok(v) => v,
            Err(e) => panic!("norms: {e}"),
        };
        let t = Instant::now();
        let truth = exact(RowData::F32(&db), &norms, &qs, &KnnConfig::default());
        let t_exact = t.elapsed();
        let t = Instant::now();
        let g = match Hnsw::build(RowData::F32(&db), DIM, &params, &|_, _| {}) {
            Ok(g) => g,
            Err(e) => panic!("build: {e}"),
        };
        let t_build = t.elapsed();
        let size = g.to_bytes().map(|b| b.len()).unwrap_or(0);
        println!();
        println!(
            "HNSW, {kind}: {n} x {DIM}, M = {}, efConstruction = {}, build {:.1} s ({} threads), {:.0} MiB serialised; \
             exact batch {QUERIES}: {:.0} ms",
            params.connectivity,
            params.expansion_add,
            t_build.as_secs_f64(),
            rayon::current_num_threads(),
            size as f64 / (1u64 << 20) as f64,
            ms(t_exact)
        );
        println!("| data | ef | recall@10 | batch {QUERIES} (ms) | queries/s | batch 1, 1 thread (us/query) |");
        println!("|---|---:|---:|---:|---:|---:|");
        for &ef in &efs {
            let mut approx = KnnResult::default();
            let t_batch = best_of(repeats.min(2), || {
                approx = match g.search(view(&qs), K, Some(ef)) {
                    Ok(r) => r,
                    Err(e) => panic!("search: {e}"),
                };
            });
            let recall = recall_against(&approx, &truth, K);
            let lat = one.install(|| {
                best_of(repeats.min(2), || {
                    for q in qs.chunks_exact(DIM).take(LATENCY_QUERIES) {
                        black_box(g.search(view(q), K, Some(ef)).ok());
                    }
                })
            });
            println!(
                "| {kind} | {ef} | {recall:.4} | {:.1} | {:.0} | {:.0} |",
                ms(t_batch),
                QUERIES as f64 / t_batch.as_secs_f64(),
                lat.as_secs_f64() * 1e6 / LATENCY_QUERIES.min(QUERIES) as f64
            );
        }
    }
}

fn main() {
    let part = std::env::var("MAGVLAQ_BENCH_PART").unwrap_or_else(|_| "all".into());
    let repeats = env_usize("MAGVLAQ_BENCH_REPEATS", 3);
    if part == "exact" || part == "all" {
        bench_exact(repeats);
    }
    if part == "hnsw" || part == "all" {
        bench_hnsw(repeats);
    }
}
