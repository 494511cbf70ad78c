use super::*;
use crate::brute::brute_force_knn;
use crate::store::DescriptorStore;
use crate::testutil::XorShift;

fn view(data: &[f32], dim: usize) -> Descriptors<'_> {
    Descriptors::new(data, dim).unwrap()
}

fn config(
    metric: Metric,
    block_rows: usize,
    query_chunk: usize,
    threads: usize,
    strategy: ParallelStrategy,
) -> KnnConfig {
    // The blocked products for every batch size; the streaming path has its own tests.
    KnnConfig { metric, block_rows, query_chunk, threads: Some(threads), strategy, stream_max_queries: 0 }
}

/// Every combination of sizes, blocks, chunks, threads and strategies on integer data
/// (exact in f32): the blocked search equals the brute force bit for bit, ties included.
#[test]
fn equals_brute_force_exactly_on_integer_data() {
    let mut rng = XorShift::new(1);
    for &(n, q, dim) in &[(1, 1, 1), (7, 3, 2), (100, 17, 8), (333, 40, 5), (1000, 9, 33)] {
        let db = rng.small_ints(n * dim);
        let qs = rng.small_ints(q * dim);
        for metric in [Metric::L2, Metric::InnerProduct] {
            for k in [1, 3, 10, n, n + 5] {
                let want = brute_force_knn(view(&db, dim), view(&qs, dim), k, metric).unwrap();
                for &(block, chunk) in &[(1, 1), (7, 4), (64, 256), (4096, 3)] {
                    for threads in [1, 3] {
                        for strategy in [ParallelStrategy::Tasks, ParallelStrategy::GemmThreads] {
                            let c = config(metric, block, chunk, threads, strategy);
                            let got = exact_knn(view(&db, dim), view(&qs, dim), k, &c).unwrap();
                            assert_eq!(got, want, "n={n} q={q} dim={dim} k={k} {c:?}");
                        }
                    }
                }
            }
        }
    }
}

/// The brute-force value of one pair, in f64.
fn reference_value(d: &[f32], q: &[f32], metric: Metric) -> f64 {
    match metric {
        Metric::L2 => d.iter().zip(q).map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2)).sum(),
        Metric::InnerProduct => d.iter().zip(q).map(|(a, b)| f64::from(*a) * f64::from(*b)).sum(),
    }
}

/// Float data: same neighbours as the f64 brute force up to rounding, distances close.
#[test]
fn matches_brute_force_on_float_data() {
    let mut rng = XorShift::new(2);
    let (n, q, dim, k) = (5000, 50, 64, 10);
    let mut db = rng.floats(n * dim);
    let mut qs = rng.floats(q * dim);
    crate::rows::l2_normalise_rows(&mut db, dim);
    crate::rows::l2_normalise_rows(&mut qs, dim);
    for metric in [Metric::L2, Metric::InnerProduct] {
        let want = brute_force_knn(view(&db, dim), view(&qs, dim), k, metric).unwrap();
        let c = KnnConfig { block_rows: 512, query_chunk: 16, ..KnnConfig::with_metric(metric) };
        let got = exact_knn(view(&db, dim), view(&qs, dim), k, &c).unwrap();
        for (qi, (gi, wi)) in got.indices.iter().zip(&want.indices).enumerate() {
            for (r, (g, w)) in gi.iter().zip(wi).enumerate() {
                let (dg, dw) = (got.distances[qi][r], want.distances[qi][r]);
                assert!((dg - dw).abs() < 1e-5, "query {qi} rank {r}: {dg} vs {dw}");
                // An index may differ only where two distances are equal up to rounding.
                if g != w {
                    let dg64 = reference_value(&db[g * dim..(g + 1) * dim], &qs[qi * dim..(qi + 1) * dim], metric);
                    assert!((dg64 - f64::from(dw)).abs() < 1e-5, "query {qi} rank {r}: row {g} vs {w}");
                }
            }
        }
        assert!(got.distances.iter().all(|d| d.windows(2).all(|w| match metric {
            Metric::L2 => w[0] <= w[1],
            Metric::InnerProduct => w[0] >= w[1],
        })));
    }
}

#[test]
fn duplicate_rows_rank_lower_index_first() {
    let dim = 4;
    let row = [0.5f32, -1.0, 2.0, 0.25];
    let mut db = Vec::new();
    for _ in 0..50 {
        db.extend_from_slice(&[9.0, 9.0, 9.0, 9.0]);
        db.extend_from_slice(&row);
    }
    for metric in [Metric::L2, Metric::InnerProduct] {
        let c = KnnConfig { block_rows: 3, query_chunk: 1, metric, threads: Some(2), ..Default::default() };
        let got = exact_knn(view(&db, dim), view(&row, dim), 5, &c).unwrap();
        let want: Vec<usize> = match metric {
            Metric::L2 => vec![1, 3, 5, 7, 9],
            // The far rows have the largest inner product.
            Metric::InnerProduct => vec![0, 2, 4, 6, 8],
        };
        assert_eq!(got.indices, vec![want]);
    }
    let c = KnnConfig { block_rows: 3, ..Default::default() };
    let got = exact_knn(view(&db, dim), view(&row, dim), 2, &c).unwrap();
    assert_eq!(got.distances, vec![vec![0.0, 0.0]], "self distance clamps to exactly 0");
}

#[test]
fn inner_product_scores_are_returned() {
    let db = [1.0, 0.0, 0.0, 1.0, 0.6, 0.8];
    let got = exact_knn(view(&db, 2), view(&[0.8, 0.6], 2), 3, &KnnConfig::with_metric(Metric::InnerProduct)).unwrap();
    assert_eq!(got.indices, vec![vec![2, 0, 1]]);
    let want = [0.96f32, 0.8, 0.6];
    assert!(got.distances[0].iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6));
}

#[test]
fn empty_inputs_and_errors() {
    let c = KnnConfig::default();
    let got = exact_knn(view(&[], 3), view(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 3), 4, &c).unwrap();
    assert_eq!(got.indices, vec![Vec::<usize>::new(); 2]);
    assert_eq!(got.distances.len(), 2);
    let got = exact_knn(view(&[1.0; 6], 3), view(&[], 3), 4, &c).unwrap();
    assert!(got.is_empty());

    let db = [1.0f32; 6];
    let huge = exact_knn(view(&db, 3), view(&[1.0; 3], 3), usize::MAX, &c).unwrap();
    assert_eq!(huge.indices, vec![vec![0, 1]]);
    assert!(matches!(exact_knn(view(&db, 3), view(&[1.0; 3], 3), 0, &c), Err(RetrievalError::ZeroK)));
    let e = exact_knn(view(&db, 3), view(&[1.0; 2], 2), 1, &c).unwrap_err();
    assert!(matches!(e, RetrievalError::DimMismatch { expected: 3, found: 2, .. }));
    let e = exact_knn(view(&db, 3), view(&[1.0, f32::NAN, 0.0], 3), 1, &c).unwrap_err();
    assert!(matches!(e, RetrievalError::NotFinite { what: "queries", row: 0, col: 1, .. }));
    let e = exact_knn(view(&[0.0, f32::INFINITY], 2), view(&[1.0; 2], 2), 1, &c).unwrap_err();
    assert!(matches!(e, RetrievalError::NotFinite { what: "database descriptors", .. }));
    for bad in
        [KnnConfig { block_rows: 0, ..c }, KnnConfig { query_chunk: 0, ..c }, KnnConfig { threads: Some(0), ..c }]
    {
        assert!(matches!(exact_knn(view(&db, 3), view(&[1.0; 3], 3), 1, &bad), Err(RetrievalError::BadConfig { .. })));
    }
    assert!(matches!(brute_force_knn(view(&db, 3), view(&[1.0; 3], 3), 0, Metric::L2), Err(RetrievalError::ZeroK)));
    assert!(matches!(Descriptors::new(&db, 4), Err(RetrievalError::RaggedBuffer { .. })));
}

#[test]
fn store_search_uses_cached_norms_and_maps_ids() {
    let mut rng = XorShift::new(3);
    let (n, dim) = (300, 6);
    let data = rng.small_ints(n * dim);
    let ids: Vec<String> = (0..n).map(|i| format!("tile_{i}")).collect();
    let store = DescriptorStore::new(dim, data.clone(), ids, vec![[0.0; 2]; n]).unwrap();
    let qs = rng.small_ints(4 * dim);
    let c = KnnConfig { block_rows: 50, ..Default::default() };
    let got = store.search(view(&qs, dim), 7, &c).unwrap();
    assert_eq!(got, exact_knn(view(&data, dim), view(&qs, dim), 7, &c).unwrap());
    let names = store.ids_of(&got);
    assert_eq!(names[0][0], format!("tile_{}", got.indices[0][0]));
    assert!(matches!(store.search(view(&qs, 2), 7, &c), Err(RetrievalError::DimMismatch { .. })));
}

/// Integer data with few distinct values (ties everywhere, duplicate rows): the streaming
/// kernel equals the brute force bit for bit for batch sizes around its tiles (1, 3, 17,
/// 33), several shards and blocks, k beyond N, both metrics and thread counts.
#[test]
fn streaming_equals_brute_force_exactly() {
    let mut rng = XorShift::new(21);
    for &(n, dim) in &[(1, 5), (70, 3), (5000, 33), (9000, 16)] {
        let db = rng.small_ints(n * dim);
        for q in [1, 3, 17, 33] {
            let qs = rng.small_ints(q * dim);
            for metric in [Metric::L2, Metric::InnerProduct] {
                for k in [1, 10, n + 5] {
                    let want = brute_force_knn(view(&db, dim), view(&qs, dim), k, metric).unwrap();
                    for threads in [1, 3] {
                        let c = KnnConfig {
                            threads: Some(threads),
                            stream_max_queries: 64,
                            ..KnnConfig::with_metric(metric)
                        };
                        let got = exact_knn(view(&db, dim), view(&qs, dim), k, &c).unwrap();
                        assert_eq!(got, want, "n={n} q={q} dim={dim} k={k} {metric:?} threads={threads}");
                    }
                }
            }
        }
    }
}

/// The default configuration streams small batches: equal results to the blocked path
/// on float data up to rounding (the summation orders differ).
#[test]
fn default_small_batches_stream_and_agree_with_blocked_path() {
    let mut rng = XorShift::new(22);
    let (n, dim, k) = (6000, 64, 10);
    let mut db = rng.floats(n * dim);
    let mut qs = rng.floats(5 * dim);
    crate::rows::l2_normalise_rows(&mut db, dim);
    crate::rows::l2_normalise_rows(&mut qs, dim);
    assert!(KnnConfig::default().stream_max_queries >= 5);
    let streamed = exact_knn(view(&db, dim), view(&qs, dim), k, &KnnConfig::default()).unwrap();
    let blocked =
        exact_knn(view(&db, dim), view(&qs, dim), k, &KnnConfig { stream_max_queries: 0, ..Default::default() })
            .unwrap();
    for (s, b) in streamed.distances.iter().zip(&blocked.distances) {
        assert!(s.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5), "{s:?} vs {b:?}");
    }
    let same = streamed.indices.iter().zip(&blocked.indices).flat_map(|(a, b)| a.iter().zip(b)).filter(|(a, b)| a == b);
    assert!(same.count() >= 5 * k - 2, "neighbours differ beyond rounding");
}

fn to_f16(v: &[f32]) -> Vec<half::f16> {
    v.iter().map(|&x| half::f16::from_f32(x)).collect()
}

/// `rows` (f16 or int8) searched on both paths equal the brute force over `db`, their
/// values as f32, for a few query batches and both metrics.
fn assert_narrow_rows_equal_brute_force(rows: RowData<'_>, db: &[f32], n: usize, dim: usize, rng: &mut XorShift) {
    let norms = squared_norms_rows(rows, dim).unwrap();
    assert_eq!(norms, squared_norms_rows(RowData::F32(db), dim).unwrap());
    for q in [1, 3, 17, 40] {
        let qs = rng.small_ints(q * dim);
        for metric in [Metric::L2, Metric::InnerProduct] {
            let want = brute_force_knn(view(db, dim), view(&qs, dim), 10, metric).unwrap();
            for stream_max_queries in [0, 64] {
                let c = KnnConfig {
                    stream_max_queries,
                    block_rows: 100,
                    threads: Some(2),
                    ..KnnConfig::with_metric(metric)
                };
                let got = exact_knn_rows(rows, dim, &norms, view(&qs, dim), 10, &c).unwrap();
                assert_eq!(got, want, "n={n} dim={dim} q={q} {metric:?} stream<={stream_max_queries}");
            }
        }
    }
}

/// f16 rows, both paths: equal to the brute force on the f16 values widened to f32
/// (integer and quarter values are exact in f16 and in every f32 product and sum).
#[test]
fn f16_rows_equal_brute_force_on_rounded_values() {
    let mut rng = XorShift::new(23);
    for &(n, dim) in &[(3, 7), (4100, 24), (1500, 65)] {
        let db: Vec<f32> = rng.small_ints(n * dim).iter().map(|v| v * 0.25).collect();
        let h = to_f16(&db);
        assert_narrow_rows_equal_brute_force(RowData::F16(&h), &db, n, dim, &mut rng);
    }
}

/// Float data rounded to f16: the f16 search equals the f32 search over the rounded
/// values (same kernels after widening), and the f32 rows API equals `exact_knn`.
#[test]
fn f16_search_equals_f32_search_of_rounded_values() {
    let mut rng = XorShift::new(24);
    let (n, dim) = (3000, 48);
    let h = to_f16(&rng.floats(n * dim));
    let widened: Vec<f32> = h.iter().map(|v| v.to_f32()).collect();
    let norms = squared_norms_rows(RowData::F16(&h), dim).unwrap();
    assert_eq!(norms, squared_norms_rows(RowData::F32(&widened), dim).unwrap());
    for q in [2, 50] {
        let qs = rng.floats(q * dim);
        for metric in [Metric::L2, Metric::InnerProduct] {
            let c = KnnConfig::with_metric(metric);
            let want = exact_knn(view(&widened, dim), view(&qs, dim), 7, &c).unwrap();
            let got = exact_knn_rows(RowData::F16(&h), dim, &norms, view(&qs, dim), 7, &c).unwrap();
            assert_eq!(got, want);
            let got = exact_knn_rows(RowData::F32(&widened), dim, &norms, view(&qs, dim), 7, &c).unwrap();
            assert_eq!(got, want);
        }
    }
}

/// int8 rows with power-of-two scales over small integers (every dequantised value,
/// product and sum exact in f32), both paths (in registers for one query group,
/// widened per block otherwise): equal to the brute force on the dequantised rows.
#[test]
fn i8_rows_equal_brute_force_on_dequantised_values() {
    let mut rng = XorShift::new(25);
    for &(n, dim) in &[(3, 7), (4100, 24), (1500, 65)] {
        let q8: Vec<i8> = rng.small_ints(n * dim).iter().map(|&v| v as i8).collect();
        let scales: Vec<f32> = (0..n).map(|j| [1.0, 0.5, 0.25, 2.0][j % 4]).collect();
        let db: Vec<f32> = q8.iter().enumerate().map(|(i, &b)| b as f32 * scales[i / dim]).collect();
        assert_narrow_rows_equal_brute_force(RowData::I8 { q: &q8, scales: &scales }, &db, n, dim, &mut rng);
    }
}

#[test]
fn rows_search_checks_its_inputs() {
    let c = KnnConfig::default();
    let db = [1.0f32; 6];
    let norms = [3.0f32; 2];
    let q = [1.0f32; 3];
    assert!(matches!(
        exact_knn_rows(RowData::F32(&db[..5]), 3, &norms, view(&q, 3), 1, &c),
        Err(RetrievalError::RaggedBuffer { .. })
    ));
    assert!(matches!(
        exact_knn_rows(RowData::F32(&db), 3, &norms[..1], view(&q, 3), 1, &c),
        Err(RetrievalError::CountMismatch { what: "database norms", expected: 2, found: 1 })
    ));
    // Norms are not needed for the inner product.
    let ip = KnnConfig::with_metric(Metric::InnerProduct);
    assert_eq!(exact_knn_rows(RowData::F32(&db), 3, &[], view(&q, 3), 1, &ip).unwrap().indices, vec![vec![0]]);
    assert!(matches!(
        exact_knn_rows(RowData::F32(&db), 2, &norms, view(&q, 3), 1, &c),
        Err(RetrievalError::DimMismatch { .. })
    ));
    assert!(matches!(exact_knn_rows(RowData::F32(&db), 3, &norms, view(&q, 3), 0, &c), Err(RetrievalError::ZeroK)));
    let e = exact_knn_rows(RowData::F32(&db), 3, &norms, view(&[0.0, f32::NAN, 0.0], 3), 1, &c).unwrap_err();
    assert!(matches!(e, RetrievalError::NotFinite { what: "queries", .. }));
    let empty = exact_knn_rows(RowData::F16(&[]), 3, &[], view(&q, 3), 4, &c).unwrap();
    assert_eq!(empty.indices, vec![Vec::<usize>::new()]);
}
