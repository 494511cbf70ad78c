//! End to end: a store of geo-referenced tiles, exact search, Recall@K from positions,
//! JSON and Markdown reports on disk.

use magvlaq_retrieval::{
    brute_force_knn, parse_markdown_table, recall_from_positions, reports_from_json, write_json_report,
    write_markdown_report, DescriptorStore, Descriptors, KnnConfig, Metric, NamedReport, NoPositivePolicy,
    RecallOptions, DEFAULT_TEST_RADIUS_M,
};

const DIM: usize = 16;
const E0: f64 = 690_000.0;
const N0: f64 = 5_335_000.0;

/// Deterministic xorshift64 values in [-1, 1).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// 400 tiles on a 20 x 20 grid, 20 m apart, each with a random unit descriptor.
fn grid_store(rng: &mut Rng) -> DescriptorStore {
    let n = 400;
    let data: Vec<f32> = (0..n * DIM).map(|_| rng.next()).collect();
    let ids = (0..n).map(|i| format!("tile_{i:03}")).collect();
    let utm = (0..n).map(|i| [E0 + 20.0 * (i % 20) as f64, N0 + 20.0 * (i / 20) as f64]).collect();
    let mut store = DescriptorStore::new(DIM, data, ids, utm).unwrap();
    assert_eq!(store.l2_normalise(), 0);
    store
}

#[test]
fn search_recall_and_reports() {
    let mut rng = Rng(0x5EED);
    let store = grid_store(&mut rng);
    // Queries: 60 tiles' descriptors plus noise, positioned 3 m from their tile; the last
    // 10 are placed far outside the grid (no positive within 25 m).
    let mut queries = Vec::new();
    let mut utm = Vec::new();
    for q in 0..60 {
        let tile = (q * 37) % store.len();
        let row = store.row(tile).unwrap();
        queries.extend(row.iter().map(|v| v + 0.05 * rng.next()));
        let p = store.utm()[tile];
        utm.push(if q < 50 { [p[0] + 3.0, p[1]] } else { [p[0] + 10_000.0, p[1]] });
    }
    let qv = Descriptors::new(&queries, DIM).unwrap();
    let hits = store.search(qv, 20, &KnnConfig { block_rows: 64, ..KnnConfig::default() }).unwrap();
    // Float data: the same ranking as the f64 reference (distances agree to rounding).
    assert_eq!(hits.indices, brute_force_knn(store.descriptors(), qv, 20, Metric::L2).unwrap().indices);
    // Near-duplicates: every query's own tile comes first.
    assert!((0..60).all(|q| hits.indices[q][0] == (q * 37) % store.len()));

    let honest =
        recall_from_positions(&hits.indices, &utm, None, &store, DEFAULT_TEST_RADIUS_M, &RecallOptions::default())
            .unwrap();
    assert_eq!(honest.recall_at.get("1"), Some(100.0 * 50.0 / 60.0));
    assert_eq!((honest.queries_without_positive, honest.one_percent_k), (10, Some(4)));
    let excluded = RecallOptions { no_positive: NoPositivePolicy::Exclude, ..RecallOptions::default() };
    let lenient = recall_from_positions(&hits.indices, &utm, None, &store, DEFAULT_TEST_RADIUS_M, &excluded).unwrap();
    assert_eq!(lenient.recall_at.get("1"), Some(100.0));

    let dir = tempfile::tempdir().unwrap();
    let reports = vec![NamedReport::new("grid, honest", honest), NamedReport::new("grid, excluded", lenient)];
    write_json_report(dir.path().join("results.json"), &reports).unwrap();
    write_markdown_report(dir.path().join("results.md"), &reports).unwrap();
    let json = std::fs::read_to_string(dir.path().join("results.json")).unwrap();
    assert_eq!(reports_from_json(&json).unwrap(), reports);
    let rows = parse_markdown_table(&std::fs::read_to_string(dir.path().join("results.md")).unwrap()).unwrap();
    assert_eq!(rows[0].setting, "grid, honest");
    assert_eq!(rows[0].values[0], ("1".to_string(), Some(83.3)));
    assert_eq!(rows[1].values[4], ("1%".to_string(), Some(100.0)));
}

/// A database many blocks long, sharded across threads for few queries: still exact.
#[test]
fn database_far_larger_than_a_block() {
    let mut rng = Rng(77);
    let n = 30_000;
    let to_int = |v: f32| (v * 3.0).round();
    let data: Vec<f32> = (0..n * DIM).map(|_| to_int(rng.next())).collect();
    let queries: Vec<f32> = (0..3 * DIM).map(|_| to_int(rng.next())).collect();
    let (db, qv) = (Descriptors::new(&data, DIM).unwrap(), Descriptors::new(&queries, DIM).unwrap());
    let want = brute_force_knn(db, qv, 50, Metric::L2).unwrap();
    for threads in [1, 4] {
        let config = KnnConfig { block_rows: 100, threads: Some(threads), ..KnnConfig::default() };
        assert_eq!(magvlaq_retrieval::exact_knn(db, qv, 50, &config).unwrap(), want, "threads {threads}");
    }
}
