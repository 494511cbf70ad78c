use super::*;
use crate::knn::{exact_knn, KnnConfig};
use crate::rows::l2_normalise_rows;
use crate::testutil::XorShift;

const DIM: usize = 64;
const K: usize = 10;

fn view(data: &[f32], dim: usize) -> Descriptors<'_> {
    Descriptors::new(data, dim).unwrap()
}

/// `n` unit rows around `centres` random unit centres (noise 0.3 per coordinate before
/// normalising): clustered like real descriptors. Seeded.
fn clustered(n: usize, centres: usize, seed: u64) -> Vec<f32> {
    let mut rng = XorShift::new(seed);
    let mut c = rng.floats(centres * DIM);
    l2_normalise_rows(&mut c, DIM);
    let mut out = Vec::with_capacity(n * DIM);
    for _ in 0..n {
        let k = (rng.next_u64() % centres as u64) as usize;
        out.extend(c[k * DIM..(k + 1) * DIM].iter().map(|v| v + 0.3 * rng.uniform() / (DIM as f32).sqrt()));
    }
    l2_normalise_rows(&mut out, DIM);
    out
}

fn no_progress(_: usize, _: usize) {}

fn build(data: &[f32]) -> Hnsw {
    Hnsw::build(RowData::F32(data), DIM, &HnswParams::default(), &no_progress).unwrap()
}

#[test]
fn is_send_and_sync() {
    fn check<T: Send + Sync>() {}
    check::<Hnsw>();
}

#[test]
fn recall_at_10_on_clustered_data() {
    let (n, nq) = (5000, 200);
    // Database and queries from the same 100 centres (same seed), queries drawn after.
    let all = clustered(n + nq, 100, 7);
    let (db, qs) = all.split_at(n * DIM);
    let calls = AtomicUsize::new(0);
    let last = AtomicUsize::new(0);
    let progress = |done: usize, total: usize| {
        assert!(done <= total && total == n);
        calls.fetch_add(1, Ordering::Relaxed);
        last.fetch_max(done, Ordering::Relaxed);
    };
    let g = Hnsw::build(RowData::F32(db), DIM, &HnswParams::default(), &progress).unwrap();
    assert_eq!((g.len(), g.dim()), (n, DIM));
    assert!(calls.load(Ordering::Relaxed) >= n / PROGRESS_EVERY && last.load(Ordering::Relaxed) == n);
    let approx = g.search(view(qs, DIM), K, None).unwrap();
    let exact = exact_knn(view(db, DIM), view(qs, DIM), K, &KnnConfig::default()).unwrap();
    let recall = recall_against(&approx, &exact, K);
    assert!(recall >= 0.99, "recall@10 = {recall}");
    // A narrow search is measurably worse: the breadth reaches usearch.
    let narrow = recall_against(&g.search(view(qs, DIM), K, Some(K)).unwrap(), &exact, K);
    assert!(narrow < recall, "ef = k gives {narrow}, default {recall}");
    for (rows, dists) in approx.indices.iter().zip(&approx.distances) {
        assert_eq!(rows.len(), K);
        assert!(dists.windows(2).all(|w| w[0] <= w[1]), "ascending");
    }
    // Distances are squared L2 of the returned rows.
    let (r, d) = (approx.indices[0][0], approx.distances[0][0]);
    let want: f32 = db[r * DIM..(r + 1) * DIM].iter().zip(&qs[..DIM]).map(|(a, b)| (a - b) * (a - b)).sum();
    assert!((d - want).abs() < 1e-4, "{d} vs {want}");
}

#[test]
fn appended_rows_are_found_under_their_row_numbers() {
    let data = clustered(3000, 50, 8);
    let (first, rest) = data.split_at(2000 * DIM);
    let mut g = build(first);
    // Appended as f16 (the values are rounded; the row still comes first).
    let rest16: Vec<half::f16> = rest.iter().map(|&v| half::f16::from_f32(v)).collect();
    g.add(RowData::F16(&rest16), DIM, &no_progress).unwrap();
    assert_eq!(g.len(), 3000);
    let picks = [2000, 2001, 2500, 2999, 5];
    let qs: Vec<f32> = picks.iter().flat_map(|&r| data[r * DIM..(r + 1) * DIM].to_vec()).collect();
    let got = g.search(view(&qs, DIM), 3, None).unwrap();
    for (p, rows) in picks.iter().zip(&got.indices) {
        assert_eq!(rows[0], *p, "row {p} is its own nearest neighbour");
    }
    assert!(matches!(g.add(RowData::F32(&[0.0; 3]), 3, &no_progress), Err(RetrievalError::DimMismatch { .. })));
    assert!(matches!(g.add(RowData::F32(&[0.0; 65]), DIM, &no_progress), Err(RetrievalError::RaggedBuffer { .. })));
    let mut bad = vec![0.0f32; DIM];
    bad[3] = f32::NAN;
    assert!(matches!(g.add(RowData::F32(&bad), DIM, &no_progress), Err(RetrievalError::NotFinite { .. })));
}

#[test]
fn bytes_round_trip_gives_identical_results() {
    let data = clustered(2000, 40, 9);
    let qs = clustered(50, 40, 10);
    let g = build(&data);
    let bytes = g.to_bytes().unwrap();
    let back = Hnsw::from_bytes(&bytes, DIM, g.params()).unwrap();
    assert_eq!((back.len(), back.dim(), back.params()), (g.len(), g.dim(), g.params()));
    for ef in [None, Some(16), Some(300)] {
        assert_eq!(back.search(view(&qs, DIM), K, ef).unwrap(), g.search(view(&qs, DIM), K, ef).unwrap());
    }
    assert_eq!(back.to_bytes().unwrap(), bytes);
    // Another default breadth is applied on load; the graph is the same.
    let wide = HnswParams { expansion_search: 300, ..HnswParams::default() };
    let back = Hnsw::from_bytes(&bytes, DIM, &wide).unwrap();
    assert_eq!(back.search(view(&qs, DIM), K, None).unwrap(), g.search(view(&qs, DIM), K, Some(300)).unwrap());
}

#[test]
fn bad_bytes_are_errors_not_crashes() {
    let data = clustered(500, 10, 11);
    let g = build(&data);
    let bytes = g.to_bytes().unwrap();
    let p = HnswParams::default();
    let mut rng = XorShift::new(12);
    let garbage: Vec<u8> = (0..bytes.len()).map(|_| rng.next_u64() as u8).collect();
    let mut header_then_garbage = bytes[..MIN_SERIALISED_BYTES].to_vec();
    header_then_garbage.extend(&garbage[MIN_SERIALISED_BYTES..]);
    let zeros = vec![0u8; bytes.len()];
    let cases: Vec<(&str, &[u8])> = vec![
        ("empty", &[]),
        ("ten bytes", &bytes[..10]),
        ("header only", &bytes[..MIN_SERIALISED_BYTES]),
        ("half", &bytes[..bytes.len() / 2]),
        ("one byte short", &bytes[..bytes.len() - 1]),
        ("random", &garbage),
        ("zeros", &zeros),
    ];
    for (what, b) in cases {
        assert!(matches!(Hnsw::from_bytes(b, DIM, &p), Err(RetrievalError::HnswBytes { .. })), "{what}");
    }
    // A valid header in front of garbage: rejected or, if usearch accepts it, still not a crash.
    let _ = Hnsw::from_bytes(&header_then_garbage, DIM, &p);
    let mut longer = bytes.clone();
    longer.extend([0u8; 16]);
    assert!(matches!(Hnsw::from_bytes(&longer, DIM, &p), Err(RetrievalError::HnswBytes { .. })), "trailing bytes");
    assert!(matches!(Hnsw::from_bytes(&bytes, DIM + 1, &p), Err(RetrievalError::HnswBytes { .. })), "dim");
    let m16 = HnswParams { connectivity: 16, ..p.clone() };
    assert!(matches!(Hnsw::from_bytes(&bytes, DIM, &m16), Err(RetrievalError::HnswBytes { .. })), "connectivity");
    assert!(matches!(Hnsw::from_bytes(&bytes, 0, &p), Err(RetrievalError::ZeroDimension)));
}

/// Damaged links with a valid everything else (what a graph file edited with its checksum
/// recomputed holds): usearch's loader took them and the first search read out of bounds
/// (a segmentation fault found by fuzzing the index). The layout check refuses them.
#[test]
fn damaged_links_are_refused_before_usearch_reads_them() {
    let n = 300;
    let data = clustered(n, 10, 21);
    let g = build(&data);
    let bytes = g.to_bytes().unwrap();
    let p = HnswParams::default();
    // Node 0's first level-0 neighbour count and slot.
    let node0 = 8 + n * DIM * 4 + 64 + 40 + 2 * n + 8 + 2;
    let count = u32::from_le_bytes(bytes[node0..node0 + 4].try_into().unwrap());
    assert!(count > 0, "node 0 has neighbours");
    let mut far = bytes.clone();
    far[node0 + 4..node0 + 8].copy_from_slice(&(n as u32 + 7).to_le_bytes());
    let e = Hnsw::from_bytes(&far, DIM, &p).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(e.contains("neighbour slot"), "{e}");
    let mut crowded = bytes.clone();
    crowded[node0..node0 + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    let e = Hnsw::from_bytes(&crowded, DIM, &p).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(e.contains("neighbours, room for"), "{e}");
    // The level table and the node disagree.
    let mut level = bytes.clone();
    let levels = 8 + n * DIM * 4 + 64 + 40;
    level[levels..levels + 2].copy_from_slice(&7i16.to_le_bytes());
    assert!(matches!(Hnsw::from_bytes(&level, DIM, &p), Err(RetrievalError::HnswBytes { .. })));
    // The intact graph passes the same check.
    assert!(layout::check_layout(&bytes, n, DIM * 4).is_ok());
}

#[test]
fn one_thread_builds_are_reproducible() {
    let data = clustered(1500, 20, 13);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let a = pool.install(|| build(&data).to_bytes().unwrap());
    let b = pool.install(|| build(&data).to_bytes().unwrap());
    assert!(a == b, "two 1-thread builds differ");
}

/// Callers on several threads with different breadths get what each would get alone.
#[test]
fn concurrent_searches_at_different_breadths() {
    let data = clustered(3000, 30, 14);
    let qs = clustered(40, 30, 15);
    let g = build(&data);
    let efs = [10, 40, 200];
    let want: Vec<KnnResult> = efs.iter().map(|&ef| g.search(view(&qs, DIM), K, Some(ef)).unwrap()).collect();
    std::thread::scope(|s| {
        for t in 0..6 {
            let (g, qs, want) = (&g, &qs, &want);
            s.spawn(move || {
                for round in 0..10 {
                    let i = (t + round) % efs.len();
                    assert_eq!(g.search(view(qs, DIM), K, Some(efs[i])).unwrap(), want[i], "thread {t} round {round}");
                }
            });
        }
    });
}

#[test]
fn search_errors_and_small_graphs() {
    let data = clustered(5, 2, 16);
    let g = build(&data);
    let q = &data[..DIM];
    assert!(matches!(g.search(view(q, DIM), 0, None), Err(RetrievalError::ZeroK)));
    assert!(matches!(g.search(view(&q[..32], 32), 1, None), Err(RetrievalError::DimMismatch { .. })));
    assert!(matches!(g.search(view(q, DIM), 1, Some(0)), Err(RetrievalError::BadConfig { .. })));
    let mut nan = q.to_vec();
    nan[0] = f32::NAN;
    assert!(matches!(g.search(view(&nan, DIM), 1, None), Err(RetrievalError::NotFinite { .. })));
    // k beyond the graph: every row once.
    let all = g.search(view(q, DIM), 50, None).unwrap();
    let mut rows = all.indices[0].clone();
    rows.sort_unstable();
    assert_eq!(rows, vec![0, 1, 2, 3, 4]);
    let empty = Hnsw::build(RowData::F32(&[]), DIM, &HnswParams::default(), &no_progress).unwrap();
    assert!(empty.is_empty());
    assert_eq!(empty.search(view(q, DIM), 3, None).unwrap().indices, vec![Vec::<usize>::new()]);
    let bad = HnswParams { connectivity: 0, ..HnswParams::default() };
    assert!(matches!(Hnsw::build(RowData::F32(&data), DIM, &bad, &no_progress), Err(RetrievalError::BadConfig { .. })));
}

#[test]
fn recall_against_counts_overlaps() {
    let r = |v: Vec<Vec<usize>>| KnnResult { distances: v.iter().map(|x| vec![0.0; x.len()]).collect(), indices: v };
    let exact = r(vec![vec![1, 2, 3], vec![4, 5, 6]]);
    let approx = r(vec![vec![3, 2, 9], vec![7, 8, 9]]);
    assert!((recall_against(&approx, &exact, 3) - (2.0 / 3.0) / 2.0).abs() < 1e-12);
    assert!((recall_against(&approx, &exact, 1) - 0.0).abs() < 1e-12);
    assert_eq!(recall_against(&exact, &exact, 3), 1.0);
    // Fewer exact neighbours than k (tiny database): the denominator is what exists.
    assert_eq!(recall_against(&r(vec![vec![1]]), &r(vec![vec![1]]), 10), 1.0);
    assert_eq!(recall_against(&KnnResult::default(), &KnnResult::default(), 10), 1.0);
}
