//! The on-disk index: build, reopen, append, search against brute force, and refusal
//! of damaged, truncated, mismatched and foreign files.

use std::path::Path;

use magvlaq_geo::{Hemisphere, UtmZone};
use magvlaq_retrieval::hnsw::HnswParams;
use magvlaq_retrieval::index::{Dtype, HnswPolicy, Index, IndexSpec, ModelStamp, SearchKind, StatsOptions, TileMeta};
use magvlaq_retrieval::{brute_force_knn, l2_normalise_rows, Descriptors, Metric, RetrievalError, SearchMode};

const DIM: usize = 24;
const ZONE: UtmZone = UtmZone { number: 32, hemisphere: Hemisphere::North };

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    fn unit_rows(&mut self, n: usize) -> Vec<f32> {
        let mut v: Vec<f32> = (0..n * DIM).map(|_| self.next()).collect();
        l2_normalise_rows(&mut v, DIM);
        v
    }
}

fn tiles(range: std::ops::Range<usize>) -> Vec<TileMeta> {
    range
        .map(|i| TileMeta {
            id: format!("seq/tile_{i:05}"),
            east: 690_000.0 + 20.0 * (i % 50) as f64,
            north: 5_335_000.0 + 20.0 * (i / 50) as f64,
            zone: ZONE,
            lat: 48.1,
            lon: 11.5,
            map_types: vec!["satellite".into()],
            sources: vec![format!("satellite/tile_{i:05}.png")],
        })
        .collect()
}

fn spec(dtype: Dtype, hnsw: HnswPolicy) -> IndexSpec {
    IndexSpec {
        dim: DIM,
        dtype,
        model: ModelStamp { hash: "model-a".into(), config_hash: "cfg-a".into(), source: "runs/a".into() },
        map_types: vec!["satellite".into()],
        hnsw,
        hnsw_params: HnswParams::default(),
    }
}

fn no_progress(_: usize, _: usize) {}

fn build(dir: &Path, rows: &[f32], dtype: Dtype, hnsw: HnswPolicy) -> Index {
    Index::create(dir, spec(dtype, hnsw), rows, tiles(0..rows.len() / DIM), &no_progress).unwrap()
}

/// The index's data files (not the writers' lock).
fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n != magvlaq_retrieval::index::LOCK_FILE)
        .collect();
    v.sort();
    v
}

#[test]
fn build_reopen_search_equals_brute_force() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Rng(7);
    let rows = rng.unit_rows(300);
    let index = build(dir.path(), &rows, Dtype::F32, HnswPolicy::Never);
    let queries = rng.unit_rows(9);
    let q = Descriptors::new(&queries, DIM).unwrap();
    let brute = brute_force_knn(Descriptors::new(&rows, DIM).unwrap(), q, 10, Metric::L2).unwrap();
    let (found, kind) = index.search(q, 10, SearchMode::Auto).unwrap();
    assert_eq!(kind, SearchKind::Exact);
    assert_eq!(found.indices, brute.indices);
    let reopened = Index::open(dir.path()).unwrap();
    assert_eq!(reopened.len(), 300);
    assert_eq!(reopened.tiles(), index.tiles());
    assert_eq!(reopened.search(q, 10, SearchMode::Exact).unwrap().0, found);
    assert_eq!(reopened.schema(), index.schema());
    assert_eq!(reopened.row_of("seq/tile_00042"), Some(42));
    // Only the current generation's files and the schema are there.
    assert_eq!(names(dir.path()), vec!["descriptors-000001.f32", "schema.json", "tiles-000001.jsonl"]);
    // No graph: approximate search is refused with a clear reason.
    let e = reopened.search(q, 10, SearchMode::Approx).unwrap_err();
    assert!(e.to_string().contains("no HNSW graph"), "{e}");
}

#[test]
fn f16_index_searches_the_rounded_values() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Rng(11);
    let rows = rng.unit_rows(200);
    let index = build(dir.path(), &rows, Dtype::F16, HnswPolicy::Never);
    let rounded: Vec<f32> = rows.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect();
    let queries = rng.unit_rows(5);
    let q = Descriptors::new(&queries, DIM).unwrap();
    let brute = brute_force_knn(Descriptors::new(&rounded, DIM).unwrap(), q, 7, Metric::L2).unwrap();
    let reopened = Index::open(dir.path()).unwrap();
    assert_eq!(reopened.schema().dtype, Dtype::F16);
    assert_eq!(reopened.schema().files.descriptors.bytes, (200 * DIM * 2) as u64);
    let (found, _) = reopened.search(q, 7, SearchMode::Exact).unwrap();
    assert_eq!(found.indices, brute.indices);
    for (a, b) in found.distances.iter().flatten().zip(brute.distances.iter().flatten()) {
        assert!((a - b).abs() < 1e-4, "{a} {b}");
    }
    assert_eq!(index.search(q, 7, SearchMode::Exact).unwrap().0.indices, found.indices);
}

#[test]
fn append_adds_a_generation_and_refuses_duplicates() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Rng(3);
    let first = rng.unit_rows(120);
    let second = rng.unit_rows(80);
    let mut index = build(dir.path(), &first, Dtype::F32, HnswPolicy::Never);
    index.append(&second, tiles(120..200), &no_progress).unwrap();
    assert_eq!(index.schema().generation, 2);
    assert_eq!(names(dir.path()), vec!["descriptors-000002.f32", "schema.json", "tiles-000002.jsonl"]);
    let all: Vec<f32> = first.iter().chain(&second).copied().collect();
    let q = Descriptors::new(&second[..3 * DIM], DIM).unwrap();
    let brute = brute_force_knn(Descriptors::new(&all, DIM).unwrap(), q, 5, Metric::L2).unwrap();
    let reopened = Index::open(dir.path()).unwrap();
    assert_eq!(reopened.len(), 200);
    assert_eq!(reopened.search(q, 5, SearchMode::Exact).unwrap().0.indices, brute.indices);
    // The appended rows find themselves first.
    assert_eq!(brute.indices.iter().map(|r| r[0]).collect::<Vec<_>>(), vec![120, 121, 122]);
    // A tile already there, or twice in one batch, is refused and nothing changes.
    let mut index = reopened;
    let e = index.append(&rng.unit_rows(1), tiles(5..6), &no_progress).unwrap_err();
    assert!(matches!(e, RetrievalError::DuplicateTile { ref id, row: 5 } if id == "seq/tile_00005"), "{e}");
    let mut twice = tiles(300..301);
    twice.extend(tiles(300..301));
    let e = index.append(&rng.unit_rows(2), twice, &no_progress).unwrap_err();
    assert!(matches!(e, RetrievalError::DuplicateTile { .. }), "{e}");
    // Rows and tiles must agree; NaN is refused.
    assert!(index.append(&rng.unit_rows(2), tiles(400..401), &no_progress).is_err());
    let mut nan = rng.unit_rows(1);
    nan[3] = f32::NAN;
    assert!(index.append(&nan, tiles(500..501), &no_progress).is_err());
    assert_eq!(index.schema().generation, 2);
    assert_eq!(Index::open(dir.path()).unwrap().len(), 200);
}

#[test]
fn creating_over_an_index_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let rows = Rng(5).unit_rows(10);
    build(dir.path(), &rows, Dtype::F32, HnswPolicy::Never);
    let e =
        Index::create(dir.path(), spec(Dtype::F32, HnswPolicy::Never), &rows, tiles(0..10), &no_progress).unwrap_err();
    assert!(matches!(e, RetrievalError::IndexExists { .. }), "{e}");
}

#[test]
fn damaged_truncated_and_missing_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let rows = Rng(9).unit_rows(64);
    build(dir.path(), &rows, Dtype::F32, HnswPolicy::Never);
    let desc = dir.path().join("descriptors-000001.f32");
    let original = std::fs::read(&desc).unwrap();
    // One flipped bit: same size, checksum differs.
    let mut flipped = original.clone();
    flipped[100] ^= 0x10;
    std::fs::write(&desc, &flipped).unwrap();
    let e = Index::open(dir.path()).unwrap_err().to_string();
    assert!(e.contains("checksum mismatch") && e.contains("descriptors-000001.f32"), "{e}");
    // Truncated.
    std::fs::write(&desc, &original[..original.len() - 4]).unwrap();
    let e = Index::open(dir.path()).unwrap_err().to_string();
    assert!(e.contains("truncated"), "{e}");
    // Missing.
    std::fs::remove_file(&desc).unwrap();
    let e = Index::open(dir.path()).unwrap_err().to_string();
    assert!(e.contains("missing"), "{e}");
    std::fs::write(&desc, &original).unwrap();
    Index::open(dir.path()).unwrap();
    // A damaged tile list.
    let tiles_path = dir.path().join("tiles-000001.jsonl");
    let mut t = std::fs::read(&tiles_path).unwrap();
    t[10] = b'#';
    std::fs::write(&tiles_path, &t).unwrap();
    assert!(Index::open(dir.path()).unwrap_err().to_string().contains("checksum mismatch"));
}

/// A tile list edited with its checksum recomputed (issue 18: UTM zone 0 and latitude 1234
/// opened and failed much later): refused at open, naming the file, the line and the field.
#[test]
fn tampered_tiles_with_a_matching_checksum_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let rows = Rng(21).unit_rows(8);
    build(dir.path(), &rows, Dtype::F32, HnswPolicy::Never);
    let tiles_path = dir.path().join("tiles-000001.jsonl");
    let schema_path = dir.path().join("schema.json");
    let (tiles_text, schema_text) =
        (std::fs::read_to_string(&tiles_path).unwrap(), std::fs::read_to_string(&schema_path).unwrap());
    let tamper = |line: usize, edit: &dyn Fn(&mut serde_json::Value)| {
        let mut lines: Vec<String> = tiles_text.lines().map(String::from).collect();
        let mut v: serde_json::Value = serde_json::from_str(&lines[line]).unwrap();
        edit(&mut v);
        lines[line] = serde_json::to_string(&v).unwrap();
        let text = lines.join("\n") + "\n";
        std::fs::write(&tiles_path, &text).unwrap();
        let mut schema: serde_json::Value = serde_json::from_str(&schema_text).unwrap();
        schema["files"]["tiles"]["sha256"] = magvlaq_retrieval::index::sha256_hex(text.as_bytes()).into();
        schema["files"]["tiles"]["bytes"] = text.len().into();
        std::fs::write(&schema_path, serde_json::to_string(&schema).unwrap()).unwrap();
        Index::open(dir.path()).map(|_| ()).map_err(|e| e.to_string())
    };
    // The harness itself: an edit that keeps the row valid opens.
    tamper(2, &|v| v["lat"] = 48.2.into()).unwrap();
    let e = tamper(2, &|v| v["zone"]["number"] = 0.into()).unwrap_err();
    assert!(e.contains("tiles-000001.jsonl") && e.contains("line 3") && e.contains("UTM zone 0"), "{e}");
    let e = tamper(5, &|v| v["lat"] = 1234.0.into()).unwrap_err();
    assert!(e.contains("line 6") && e.contains("out of range"), "{e}");
    let e = tamper(0, &|v| v["id"] = "".into()).unwrap_err();
    assert!(e.contains("line 1") && e.contains("empty tile id"), "{e}");
}

#[test]
fn schema_problems_are_refused_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let rows = Rng(13).unit_rows(16);
    build(dir.path(), &rows, Dtype::F32, HnswPolicy::Never);
    let schema_path = dir.path().join("schema.json");
    let original = std::fs::read_to_string(&schema_path).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&original).unwrap();
    v["version"] = 99.into();
    std::fs::write(&schema_path, serde_json::to_string(&v).unwrap()).unwrap();
    let e = Index::open(dir.path()).unwrap_err();
    assert!(matches!(e, RetrievalError::IndexMismatch { .. }) && e.to_string().contains("version 99"), "{e}");
    let mut v: serde_json::Value = serde_json::from_str(&original).unwrap();
    v["format"] = "something-else".into();
    std::fs::write(&schema_path, serde_json::to_string(&v).unwrap()).unwrap();
    assert!(matches!(Index::open(dir.path()).unwrap_err(), RetrievalError::IndexMismatch { .. }));
    // Rows that do not match the files.
    let mut v: serde_json::Value = serde_json::from_str(&original).unwrap();
    v["rows"] = 17.into();
    std::fs::write(&schema_path, serde_json::to_string(&v).unwrap()).unwrap();
    assert!(matches!(Index::open(dir.path()).unwrap_err(), RetrievalError::IndexCorrupt { .. }));
    // A file name escaping the folder.
    let mut v: serde_json::Value = serde_json::from_str(&original).unwrap();
    v["files"]["tiles"]["name"] = "../elsewhere.jsonl".into();
    std::fs::write(&schema_path, serde_json::to_string(&v).unwrap()).unwrap();
    assert!(Index::open(dir.path()).unwrap_err().to_string().contains("not a plain name"));
    // A huge dim whose byte size wraps to the file's size ("capacity overflow" in
    // `index stats`, `localize` and `serve` at start-up): refused as corrupt.
    for (rows, dim) in [(0u64, 1u64 << 62), (1, 1 << 62), (16, 1 << 17)] {
        let mut v: serde_json::Value = serde_json::from_str(&original).unwrap();
        v["rows"] = rows.into();
        v["dim"] = dim.into();
        std::fs::write(&schema_path, serde_json::to_string(&v).unwrap()).unwrap();
        let e = Index::open(dir.path()).unwrap_err();
        assert!(matches!(e, RetrievalError::IndexCorrupt { .. }) && e.to_string().contains("exceeds"), "{e}");
    }
    std::fs::write(&schema_path, &original[..original.len() / 2]).unwrap();
    assert!(Index::open(dir.path()).unwrap_err().to_string().contains("not valid JSON"));
    let e = Index::open(&dir.path().join("nothing")).unwrap_err();
    assert!(e.to_string().contains("not a magvlaq index"), "{e}");
}

/// Two jobs appending to one index: before the lock and the generation check both
/// exited 0 and one job's rows vanished. Now the second writer is refused with a clear
/// error, and writers that reopen and retry lose nothing.
#[test]
fn concurrent_appends_lose_no_rows() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Rng(23);
    build(dir.path(), &rng.unit_rows(4), Dtype::F32, HnswPolicy::Never);
    // Two handles opened at the same generation: the first commits, the second is refused.
    let mut a = Index::open(dir.path()).unwrap();
    let mut b = Index::open(dir.path()).unwrap();
    a.append(&rng.unit_rows(3), tiles(100..103), &no_progress).unwrap();
    let e = b.append(&rng.unit_rows(2), tiles(200..202), &no_progress).unwrap_err();
    assert!(matches!(e, RetrievalError::IndexChanged { expected: 1, found: 2, .. }), "{e}");
    assert!(e.to_string().contains("another writer"), "{e}");
    let now = Index::open(dir.path()).unwrap();
    assert_eq!(now.len(), 7, "the first job's rows are kept, the refused job wrote nothing");
    assert_eq!(names(dir.path()), vec!["descriptors-000002.f32", "schema.json", "tiles-000002.jsonl"]);

    // Four writers at once, each retrying on a change: every row arrives, and opening
    // while the others commit (and remove the generation being read) never fails.
    let writers: Vec<_> = (0..4)
        .map(|w| {
            let path = dir.path().to_path_buf();
            std::thread::spawn(move || {
                let rows = Rng(100 + w).unit_rows(5);
                let ids = 1000 * (w as usize + 1)..1000 * (w as usize + 1) + 5;
                let mut refused = 0;
                loop {
                    let mut index = Index::open(&path).unwrap();
                    match index.append(&rows, tiles(ids.clone()), &no_progress) {
                        Ok(()) => return refused,
                        Err(RetrievalError::IndexChanged { .. }) => refused += 1,
                        Err(e) => panic!("writer {w}: {e}"),
                    }
                }
            })
        })
        .collect();
    for w in writers {
        w.join().unwrap();
    }
    assert_eq!(Index::open(dir.path()).unwrap().len(), 7 + 4 * 5);
}

#[test]
fn stats_refuses_huge_probe_counts() {
    let dir = tempfile::tempdir().unwrap();
    let index = build(dir.path(), &Rng(19).unit_rows(8), Dtype::F32, HnswPolicy::Never);
    for queries in [usize::MAX, usize::MAX / 2, magvlaq_retrieval::index::MAX_STATS_QUERIES + 1] {
        let opts = magvlaq_retrieval::index::StatsOptions { queries, ..Default::default() };
        let e = index.stats(&opts).unwrap_err();
        assert!(e.to_string().contains("probe queries"), "{e}");
    }
    assert!(index.stats(&magvlaq_retrieval::index::StatsOptions::default()).is_ok());
}

#[test]
fn another_model_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let index = build(dir.path(), &Rng(17).unit_rows(8), Dtype::F32, HnswPolicy::Never);
    index.require_model("model-a").unwrap();
    let e = index.require_model("model-b").unwrap_err();
    assert!(matches!(e, RetrievalError::ModelMismatch { .. }));
    assert!(e.to_string().contains("model-a") && e.to_string().contains("model-b"), "{e}");
}

#[test]
fn an_interrupted_append_leaves_the_old_index() {
    // A crash after the next generation's data files but before schema.json: the old
    // generation is what opens, and the next append overwrites the orphans.
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Rng(19);
    let rows = rng.unit_rows(30);
    build(dir.path(), &rows, Dtype::F32, HnswPolicy::Never);
    std::fs::write(dir.path().join("descriptors-000002.f32"), b"half-written").unwrap();
    std::fs::write(dir.path().join("tiles-000002.jsonl"), b"{").unwrap();
    let mut index = Index::open(dir.path()).unwrap();
    assert_eq!((index.len(), index.schema().generation), (30, 1));
    index.append(&rng.unit_rows(5), tiles(30..35), &no_progress).unwrap();
    assert_eq!(Index::open(dir.path()).unwrap().len(), 35);
    assert_eq!(names(dir.path()), vec!["descriptors-000002.f32", "schema.json", "tiles-000002.jsonl"]);
}

#[test]
fn hnsw_graph_is_stored_extended_and_agrees_with_exact() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Rng(23);
    let rows = rng.unit_rows(600);
    let mut index = build(dir.path(), &rows, Dtype::F32, HnswPolicy::Always);
    assert!(index.has_hnsw());
    index.append(&rng.unit_rows(100), tiles(600..700), &no_progress).unwrap();
    let reopened = Index::open(dir.path()).unwrap();
    assert!(reopened.has_hnsw());
    assert!(names(dir.path()).contains(&"hnsw-000002.usearch".to_string()));
    let st = reopened.stats(&StatsOptions { queries: 50, ..Default::default() }).unwrap();
    let approx = st.approx.unwrap();
    assert!(approx.recall_at_10 >= 0.95, "recall {}", approx.recall_at_10);
    assert_eq!(st.rows, 700);
    // The appended rows are in the graph: each finds itself.
    let q = reopened.values().row_f32(650, DIM);
    let (found, kind) = reopened.search(Descriptors::new(&q, DIM).unwrap(), 1, SearchMode::Approx).unwrap();
    assert_eq!((kind, found.indices[0][0]), (SearchKind::Hnsw, 650));
    // A damaged graph is refused.
    let g = dir.path().join("hnsw-000002.usearch");
    let mut bytes = std::fs::read(&g).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xFF;
    std::fs::write(&g, &bytes).unwrap();
    assert!(Index::open(dir.path()).unwrap_err().to_string().contains("checksum mismatch"));
}
