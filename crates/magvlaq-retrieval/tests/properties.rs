//! Property tests over random cases (seeded, so a failure replays): any sequence of
//! appends reopens as the concatenation of its batches and searches as brute force over
//! it (f32 and f16); Recall@K equals a direct count of first positives.

use magvlaq_geo::{Hemisphere, UtmZone};
use magvlaq_retrieval::hnsw::HnswParams;
use magvlaq_retrieval::index::{Dtype, HnswPolicy, Index, IndexSpec, ModelStamp, TileMeta};
use magvlaq_retrieval::{
    brute_force_knn, compute_recall, l2_normalise_rows, Descriptors, Metric, NoPositivePolicy, RecallOptions,
    SearchMode,
};

/// Random index histories, and random recall problems.
const INDEX_CASES: usize = 24;
const RECALL_CASES: usize = 2_000;

/// xorshift64*.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    }
}

fn tile(i: usize) -> TileMeta {
    TileMeta {
        id: format!("t{i:05}"),
        east: 500_000.0 + i as f64,
        north: 4_000_000.0,
        zone: UtmZone { number: 10, hemisphere: Hemisphere::North },
        lat: 36.1,
        lon: -123.0,
        map_types: vec!["satellite".into()],
        sources: vec![format!("s/{i}.png")],
    }
}

#[test]
fn any_append_history_reopens_as_its_concatenation() {
    let mut rng = Rng(0xabcd_0001);
    for case in 0..INDEX_CASES {
        let dim = 1 + rng.below(17);
        let dtype = [Dtype::F32, Dtype::F16, Dtype::I8][rng.below(3)];
        let dir = tempfile::tempdir().unwrap();
        let spec = IndexSpec {
            dim,
            dtype,
            model: ModelStamp { hash: "m".into(), config_hash: "c".into(), source: "s".into() },
            map_types: vec!["satellite".into()],
            hnsw: HnswPolicy::Never,
            hnsw_params: HnswParams::default(),
        };
        let mut all: Vec<f32> = Vec::new();
        let batches = 1 + rng.below(4);
        let mut index: Option<Index> = None;
        for b in 0..batches {
            // The first batch has at least one row; later ones may be empty.
            let n = if b == 0 { 1 + rng.below(40) } else { rng.below(40) };
            let mut rows: Vec<f32> = (0..n * dim).map(|_| rng.unit()).collect();
            l2_normalise_rows(&mut rows, dim);
            let start = all.len() / dim;
            let tiles: Vec<TileMeta> = (start..start + n).map(tile).collect();
            match index.as_mut() {
                None => index = Some(Index::create(dir.path(), spec.clone(), &rows, tiles, &|_, _| {}).unwrap()),
                Some(ix) => ix.append(&rows, tiles, &|_, _| {}).unwrap(),
            }
            all.extend_from_slice(&rows);
            // Reopen after every batch: rows, tile order and search all match.
            let reopened = Index::open(dir.path()).unwrap_or_else(|e| panic!("case {case}, batch {b}: {e}"));
            let total = all.len() / dim;
            assert_eq!(reopened.len(), total, "case {case}, batch {b}");
            let ids: Vec<String> = reopened.tiles().iter().map(|t| t.id.clone()).collect();
            assert_eq!(ids, (0..total).map(|i| tile(i).id).collect::<Vec<_>>(), "case {case}");
            let stored: Vec<f32> = match dtype {
                Dtype::F32 => all.clone(),
                Dtype::F16 => all.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect(),
                // Each row through its own scale, as the index stores it.
                Dtype::I8 => {
                    let (mut q, mut s) = (Vec::new(), Vec::new());
                    magvlaq_retrieval::quant::quantize_rows(&all, dim, &mut q, &mut s);
                    let mut back = vec![0f32; all.len()];
                    magvlaq_retrieval::quant::dequantize_rows(&q, &s, dim, &mut back);
                    back
                }
            };
            let mut queries: Vec<f32> = (0..3 * dim).map(|_| rng.unit()).collect();
            l2_normalise_rows(&mut queries, dim);
            let q = Descriptors::new(&queries, dim).unwrap();
            let k = 1 + rng.below(total + 2);
            let brute = brute_force_knn(Descriptors::new(&stored, dim).unwrap(), q, k, Metric::L2).unwrap();
            let (found, _) = reopened.search(q, k, SearchMode::Exact).unwrap();
            // Ties may order differently: compare distances, then rows where they differ.
            for (qi, (f, b)) in found.distances.iter().zip(&brute.distances).enumerate() {
                assert_eq!(f.len(), b.len(), "case {case}: query {qi}");
                for (x, y) in f.iter().zip(b) {
                    assert!((x - y).abs() < 1e-4, "case {case}: query {qi}: {x} vs {y}");
                }
            }
            // Rows may differ only between tied distances.
            for (qi, (f, b)) in found.indices.iter().zip(&brute.indices).enumerate() {
                for (j, (x, y)) in f.iter().zip(b).enumerate() {
                    if x != y {
                        let (dx, dy) = (found.distances[qi][j], brute.distances[qi][j]);
                        assert!((dx - dy).abs() < 1e-5, "case {case}: query {qi} rank {j}: row {x} vs {y}");
                        assert!(b.contains(x) || j + 1 == b.len(), "case {case}: row {x} not in brute force");
                    }
                }
            }
        }
    }
}

/// Recall@K counted directly: the share of queries with a positive among their first K.
fn direct_recall(predictions: &[Vec<usize>], positives: &[Vec<usize>], k: usize, exclude_empty: bool) -> f64 {
    let evaluated: Vec<usize> =
        (0..predictions.len()).filter(|&i| !(exclude_empty && positives[i].is_empty())).collect();
    let hits = evaluated.iter().filter(|&&i| predictions[i].iter().take(k).any(|p| positives[i].contains(p))).count();
    100.0 * hits as f64 / evaluated.len() as f64
}

#[test]
fn recall_at_k_equals_a_direct_count() {
    let mut rng = Rng(0xabcd_0002);
    for case in 0..RECALL_CASES {
        let database = 1 + rng.below(60);
        let queries = 1 + rng.below(30);
        let predictions: Vec<Vec<usize>> =
            (0..queries).map(|_| (0..rng.below(12)).map(|_| rng.below(database)).collect()).collect();
        let mut positives: Vec<Vec<usize>> =
            (0..queries).map(|_| (0..rng.below(4)).map(|_| rng.below(database)).collect()).collect();
        // At least one query with a positive, so that "exclude" has a denominator.
        if positives.iter().all(|p| p.is_empty()) {
            positives[0].push(rng.below(database));
        }
        let ks = vec![1, 1 + rng.below(5), 1 + rng.below(20)];
        for policy in [NoPositivePolicy::CountAsMiss, NoPositivePolicy::Exclude] {
            let options = RecallOptions { ks: ks.clone(), one_percent: false, no_positive: policy };
            let report = compute_recall(&predictions, &positives, database, &options).unwrap();
            for &k in &ks {
                let want = direct_recall(&predictions, &positives, k, policy == NoPositivePolicy::Exclude);
                let got = report.recall_at.get(&k.to_string()).unwrap();
                assert!((got - want).abs() < 1e-9, "case {case}, {policy:?}, R@{k}: {got} vs {want}");
            }
        }
    }
}
