//! Cached LiDAR tokens of a frozen Utonia: when no stage up to the last output stage
//! trains, a cloud's output-stage features depend only on the cloud and the weights, so
//! they are computed once per cloud (keyed by the cloud's bytes and a digest of the
//! weights) and reused by every later step, mining refresh and evaluation. Clouds change
//! with LiDAR augmentation, so a cache only pays off without it. A disk-backed cache keeps
//! each entry as one safetensors file under its directory as well, so a later process
//! (another training, an evaluation, a rerun of the demo) skips the encoder; a file that
//! cannot be read (torn by a crash, foreign) is recomputed and rewritten, never an error.
//!
//! A cloud read from a file can also be found by where it came from (its *source*: the
//! files and settings it was prepared from, see `magvlaq_model::embed::scan_source`):
//! the cache then remembers which entry the source gave (`sources/` on disk), and a later
//! [`lookup_source`](LidarCache::lookup_source) serves the entry without the scan being
//! read, coloured or given normals again, which cost more than the rest of a cached
//! training step.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_data::lidar::features::UTONIA_IN_CHANNELS;
use magvlaq_data::lidar::UtoniaInput;
use rayon::prelude::*;

use crate::cache::{CacheStats, Fingerprint, SharedMap, SourceMemo};
use crate::encoders::utonia::{CurveOrder, DropPathDraw, PatchRule, StageOutput, UtoniaEncoder};
use crate::error::{ModelError, Result};
use crate::weights::state_dict::{read_safetensors, write_safetensors, RawTensor, StateDict};

/// Key prefix of one output stage inside a disk entry (`stage.<s>`, `[n_s, c_s]`).
const STAGE_PREFIX: &str = "stage.";
/// Key prefix of one output stage's token coordinates (`coord.<s>`, `[n_s, 3]`).
const COORD_PREFIX: &str = "coord.";

/// One output stage of one cloud: `[n_s, c_s]` features and `[n_s]` scaled coordinates.
#[derive(Debug, Clone)]
struct CachedStage {
    stage: usize,
    feat: Vec<f32>,
    coord: Vec<[f32; 3]>,
}

/// One cloud's output stages.
#[derive(Debug, Clone)]
struct Entry {
    stages: Vec<CachedStage>,
}

/// The tokens of one cloud found by its source (see [`LidarCache::lookup_source`]).
#[derive(Debug, Clone)]
pub struct CachedScan(Entry);

/// One cloud as [`LidarCache::tokens_for`] takes it.
#[derive(Debug, Clone, Copy)]
pub enum ScanRef<'a> {
    /// A cloud read and prepared; `source` (present when the cloud is exactly what its
    /// files and settings give, not augmented) is remembered with its entry.
    Loaded { cloud: &'a UtoniaInput, source: Option<&'a str> },
    /// An entry found by source; the scan was not read.
    Cached(&'a CachedScan),
}

/// An owned [`ScanRef`]: what a loader hands the model for one query.
#[derive(Debug, Clone)]
pub enum Scan {
    Loaded { cloud: UtoniaInput, source: Option<String> },
    Cached(CachedScan),
}

impl Scan {
    pub fn as_ref(&self) -> ScanRef<'_> {
        match self {
            Scan::Loaded { cloud, source } => ScanRef::Loaded { cloud, source: source.as_deref() },
            Scan::Cached(c) => ScanRef::Cached(c),
        }
    }
}

/// The cache (in memory; clones share the entries).
#[derive(Debug, Default, Clone)]
pub struct LidarCache {
    /// Shared by clones.
    memory: SharedMap<Entry>,
    /// Which entry each scan's source gave (shared by clones).
    sources: SourceMemo,
    /// Directory of the disk entries (none: memory only).
    disk: Option<PathBuf>,
    bound_ids: Vec<u64>,
    context: String,
    pub stats: CacheStats,
}

fn floats(t: Tensor<2>) -> Result<Vec<f32>> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().map_err(ModelError::readback)
}

impl LidarCache {
    pub fn new() -> Self {
        Self::default()
    }

    /// A memory cache backed by one file per cloud under `dir` (created).
    pub fn on_disk(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
        Ok(Self { disk: Some(dir.to_path_buf()), sources: SourceMemo::new(Some(dir)), ..Self::default() })
    }

    fn path(&self, key: &str) -> Option<PathBuf> {
        self.disk.as_ref().map(|d| d.join(format!("{key}.safetensors")))
    }

    /// The disk entry of `key` when it exists and holds `stages` with `channels` columns
    /// each; anything else (missing, torn, foreign) is a miss.
    fn read_disk(&self, key: &str, stages: &[usize], channels: &[usize]) -> Option<Entry> {
        let path = self.path(key).filter(|p| p.is_file())?;
        let dict = match read_safetensors(&path) {
            Ok(d) => d,
            Err(e) => {
                tracing::warn!("LiDAR cache entry {} unreadable ({e}); recomputing it", path.display());
                return None;
            }
        };
        decode_entry(&dict, stages, channels)
    }

    /// Binds `encoder` and says whether its tokens can be served (see
    /// [`applies`](Self::applies)); call before [`lookup_source`](Self::lookup_source).
    pub fn prepare(&mut self, encoder: &UtoniaEncoder) -> bool {
        let ok = Self::applies(encoder);
        if ok {
            self.bind(encoder);
        }
        ok
    }

    /// The entry that `source` gave before, under the weights bound by
    /// [`prepare`](Self::prepare) (in memory or on disk), or None: never seen, the entry
    /// is gone or unreadable, or nothing is bound.
    pub fn lookup_source(&self, source: &str, encoder: &UtoniaEncoder) -> Option<CachedScan> {
        if self.context.is_empty() {
            return None;
        }
        let key = self.sources.get(&self.context, source)?;
        let entry = self.memory.get(&key).or_else(|| {
            let entry = self.read_disk(&key, &encoder.out_stages, &encoder.model.config.channels)?;
            self.memory.insert(key.clone(), entry.clone());
            Some(entry)
        })?;
        Some(CachedScan(entry))
    }

    /// Remembers that `source` gave the entry `key` (memory, and disk when on disk).
    fn remember_source(&self, source: &str, key: &str) -> Result<()> {
        self.sources.remember(&self.context, source, key)
    }

    pub fn len(&self) -> usize {
        self.memory.len()
    }

    pub fn is_empty(&self) -> bool {
        self.memory.is_empty()
    }

    /// Whether `encoder` can be served: nothing up to its last output stage trains.
    pub fn applies(encoder: &UtoniaEncoder) -> bool {
        let last = encoder.out_stages.iter().copied().max().unwrap_or(0);
        encoder.frozen_prefix() > last
    }

    fn bind(&mut self, encoder: &UtoniaEncoder) {
        // The precision is among the ids, so a change of it alone rebinds.
        let mut f = Fingerprint { ids: vec![encoder.model.frozen_precision as u64], hasher: None };
        encoder.model.visit(&mut f);
        if f.ids == self.bound_ids && !self.context.is_empty() {
            return;
        }
        let mut full = Fingerprint { ids: Vec::new(), hasher: Some(blake3::Hasher::new()) };
        encoder.model.visit(&mut full);
        let mut h = full.hasher.unwrap_or_default();
        h.update(format!("{:?}", encoder.out_stages).as_bytes());
        // Per-cloud patches give other tokens than the batch minimum (the default, whose
        // entries keep their old keys).
        if encoder.model.config.patch_rule != PatchRule::BatchMin {
            h.update(format!("{:?}", encoder.model.config.patch_rule).as_bytes());
        }
        // So does a shuffled curve order (the fixed one keeps the old keys).
        if encoder.model.config.curve_order != CurveOrder::Fixed {
            h.update(format!("{:?}", encoder.model.config.curve_order).as_bytes());
        }
        // So does the frozen blocks' arithmetic (f32 keeps the old keys).
        if !encoder.model.frozen_precision.is_default() {
            h.update(format!("|frozen_precision={}", encoder.model.frozen_precision.name()).as_bytes());
        }
        self.context = h.finalize().to_hex().to_string();
        self.bound_ids = f.ids;
        self.stats.rebinds += 1;
    }

    fn key(&self, cloud: &UtoniaInput) -> String {
        // One buffer, one update: BLAKE3 pays per call, and a cloud has ~10^5 points.
        let mut bytes = Vec::with_capacity(8 + cloud.len() * 4 * (3 + 3 + UTONIA_IN_CHANNELS));
        bytes.extend_from_slice(&(cloud.len() as u64).to_le_bytes());
        for (c, (g, f)) in cloud.coord.iter().zip(cloud.grid.iter().zip(&cloud.feat)) {
            for v in c.iter().chain(f.iter()) {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            for v in g {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        let mut h = blake3::Hasher::new();
        h.update(self.context.as_bytes());
        h.update(&bytes);
        h.finalize().to_hex().to_string()
    }

    /// The encoder's output stages for `clouds`, each cloud computed once. Falls back to
    /// the plain forward when the encoder trains a stage it outputs (a training forward
    /// with stochastic depth when `draw` is given; a frozen Utonia never drops).
    /// clouds: B inputs -> one `[N_s, C_s]` per output stage, with B cumulative offsets
    pub fn tokens(
        &mut self,
        encoder: &UtoniaEncoder,
        clouds: &[UtoniaInput],
        device: &Device,
        draw: Option<DropPathDraw>,
    ) -> Result<Vec<StageOutput>> {
        if !Self::applies(encoder) {
            return encoder.tokens_dropping(clouds, device, draw);
        }
        let scans: Vec<ScanRef<'_>> = clouds.iter().map(|cloud| ScanRef::Loaded { cloud, source: None }).collect();
        self.tokens_for(encoder, &scans, device, None)
    }

    /// As [`tokens`](Self::tokens) for clouds read or found by source; a read cloud with
    /// a source is remembered under it. An encoder that trains an output stage cannot
    /// take found entries (an error) and runs on the read clouds.
    /// scans: B clouds -> one `[N_s, C_s]` per output stage, with B cumulative offsets
    pub fn tokens_for(
        &mut self,
        encoder: &UtoniaEncoder,
        scans: &[ScanRef<'_>],
        device: &Device,
        draw: Option<DropPathDraw>,
    ) -> Result<Vec<StageOutput>> {
        if !Self::applies(encoder) {
            return encoder.tokens_dropping(&loaded_clouds(scans)?, device, draw);
        }
        self.bind(encoder);
        let (stages, channels) = (&encoder.out_stages, &encoder.model.config.channels);
        // Keys, disk reads and the encoder runs of the misses are per cloud: in parallel,
        // each cloud alone (its tokens never depend on the batch), results in input order.
        // A found entry needs no key (it is already in memory).
        let keys: Vec<Option<String>> = scans
            .par_iter()
            .map(|s| match s {
                ScanRef::Loaded { cloud, .. } => Some(self.key(cloud)),
                ScanRef::Cached(_) => None,
            })
            .collect();
        // (entry, whether memory must store it: read from disk or computed)
        let mut found: Vec<Option<(Entry, bool)>> = scans
            .par_iter()
            .zip(&keys)
            .map(|(s, k)| match (s, k) {
                (ScanRef::Cached(c), _) => Some((c.0.clone(), false)),
                (_, Some(k)) => self
                    .memory
                    .get(k)
                    .map(|e| (e, false))
                    .or_else(|| self.read_disk(k, stages, channels).map(|e| (e, true))),
                (_, None) => None,
            })
            .collect();
        let missing: Vec<usize> = (0..scans.len()).filter(|&i| found[i].is_none()).collect();
        self.stats.hits += scans.len() - missing.len();
        self.stats.misses += missing.len();
        let computed = missing
            .par_iter()
            .map(|&i| {
                let (ScanRef::Loaded { cloud, .. }, Some(key)) = (&scans[i], &keys[i]) else {
                    return Err(ModelError::Internal("LiDAR cache: a found entry was missing".into()));
                };
                let out = encoder.tokens(std::slice::from_ref(*cloud), device)?;
                let stages = out
                    .into_iter()
                    .map(|s| Ok(CachedStage { stage: s.stage, feat: floats(s.feat)?, coord: s.coord }))
                    .collect::<Result<_>>()?;
                let entry = Entry { stages };
                if let Some(path) = self.path(key) {
                    write_safetensors(&path, &encode_entry(&entry, channels)?)?;
                }
                Ok((i, entry))
            })
            .collect::<Result<Vec<_>>>()?;
        for (i, entry) in computed {
            found[i] = Some((entry, true));
        }
        let mut entries = Vec::with_capacity(scans.len());
        for ((scan, key), entry) in scans.iter().zip(keys).zip(found) {
            let (entry, store) =
                entry.ok_or_else(|| ModelError::Internal("LiDAR cache: a cloud was not computed".into()))?;
            if let Some(key) = key {
                if let ScanRef::Loaded { source: Some(source), .. } = scan {
                    self.remember_source(source, &key)?;
                }
                if store {
                    self.memory.insert(key, entry.clone());
                }
            }
            entries.push(entry);
        }
        let mut out = Vec::with_capacity(encoder.out_stages.len());
        for (k, &stage) in encoder.out_stages.iter().enumerate() {
            let mut data = Vec::new();
            let mut coord = Vec::new();
            let mut offsets = Vec::with_capacity(entries.len());
            let channels = encoder.model.config.channels[stage];
            let mut rows = 0;
            for e in &entries {
                let s = e.stages.get(k).ok_or_else(|| ModelError::Cache("LiDAR cache entry lacks a stage".into()))?;
                if s.stage != stage {
                    return Err(ModelError::Cache(format!("LiDAR cache entry holds stage {}, not {stage}", s.stage)));
                }
                rows += s.feat.len() / channels.max(1);
                offsets.push(rows);
                data.extend_from_slice(&s.feat);
                coord.extend_from_slice(&s.coord);
            }
            let feat = Tensor::<2>::from_data(TensorData::new(data, [rows, channels]), device);
            out.push(StageOutput { stage, feat, coord, grid: Vec::new(), offsets });
        }
        Ok(out)
    }
}

fn encode_entry(e: &Entry, channels: &[usize]) -> Result<StateDict> {
    let mut dict = StateDict::new();
    for s in &e.stages {
        let c = channels.get(s.stage).copied().unwrap_or(1).max(1);
        dict.insert(format!("{STAGE_PREFIX}{}", s.stage), RawTensor::new(vec![s.feat.len() / c, c], s.feat.clone())?);
        let xyz = s.coord.iter().flatten().copied().collect();
        dict.insert(format!("{COORD_PREFIX}{}", s.stage), RawTensor::new(vec![s.coord.len(), 3], xyz)?);
    }
    Ok(dict)
}

/// The entry of a disk file, or `None` unless it holds exactly `stages`, each with its
/// stage's channel count and one coordinate per row (an entry of an older version,
/// without coordinates, is a miss and gets rewritten).
fn decode_entry(dict: &StateDict, stages: &[usize], channels: &[usize]) -> Option<Entry> {
    if dict.len() != 2 * stages.len() {
        return None;
    }
    let stages = stages
        .iter()
        .map(|&s| {
            let t = dict.get(&format!("{STAGE_PREFIX}{s}"))?;
            let xyz = dict.get(&format!("{COORD_PREFIX}{s}"))?;
            let ok = t.shape.len() == 2
                && Some(&t.shape[1]) == channels.get(s)
                && xyz.shape == [t.shape[0], 3]
                && xyz.data.len() == 3 * t.shape[0];
            ok.then(|| CachedStage {
                stage: s,
                feat: t.data.clone(),
                coord: xyz.data.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect(),
            })
        })
        .collect::<Option<Vec<_>>>()?;
    Some(Entry { stages })
}

/// The clouds of scans that were all read (a Utonia that trains cannot take cached
/// tokens: an error).
fn loaded_clouds(scans: &[ScanRef<'_>]) -> Result<Vec<UtoniaInput>> {
    scans
        .iter()
        .map(|s| match s {
            ScanRef::Loaded { cloud, .. } => Ok((*cloud).clone()),
            ScanRef::Cached(_) => {
                Err(ModelError::Unsupported("cached LiDAR tokens given to a Utonia that trains".into()))
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoders::utonia::{Utonia, UtoniaAdapt, UtoniaConfig, UtoniaPreset};

    /// A small deterministic cloud: a 6 x 6 x 2 block of voxels.
    fn cloud(shift: f32) -> UtoniaInput {
        let mut c = UtoniaInput { coord: Vec::new(), grid: Vec::new(), feat: Vec::new() };
        for x in 0..6 {
            for y in 0..6 {
                for z in 0..2 {
                    let p = [x as f32 * 0.1 + shift, y as f32 * 0.1, z as f32 * 0.1];
                    c.coord.push(p);
                    c.grid.push([x, y, z]);
                    c.feat.push([p[0], p[1], p[2], 0.5, 0.5, 0.5, 0.0, 0.0, 1.0]);
                }
            }
        }
        c
    }

    fn encoder(device: &Device) -> UtoniaEncoder {
        let model = Utonia::new(&UtoniaConfig::preset(UtoniaPreset::Tiny), 7, device).expect("config");
        UtoniaEncoder::new(model, UtoniaAdapt::Frozen, Some(vec![0, 2])).expect("encoder")
    }

    /// Each stage's features and coordinates.
    fn values(out: Vec<StageOutput>) -> Vec<(Vec<f32>, Vec<[f32; 3]>)> {
        out.into_iter()
            .map(|s| (s.feat.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32"), s.coord))
            .collect()
    }

    #[test]
    fn disk_entries_serve_a_new_process_and_a_torn_file_is_recomputed() {
        let device = Device::flex();
        let enc = encoder(&device);
        let dir = tempfile::tempdir().expect("tempdir");
        let clouds = [cloud(0.0), cloud(0.35)];
        let direct = values(enc.tokens(&clouds, &device).expect("forward"));

        let mut first = LidarCache::on_disk(dir.path()).expect("cache");
        assert_eq!(values(first.tokens(&enc, &clouds, &device, None).expect("cached")), direct);
        assert_eq!((first.stats.hits, first.stats.misses), (0, 2));
        let files: Vec<_> = std::fs::read_dir(dir.path()).expect("dir").map(|e| e.expect("entry").path()).collect();
        assert_eq!(files.len(), 2, "one file per cloud");

        // A second cache on the same directory (a later process) reads, computes nothing.
        let mut second = LidarCache::on_disk(dir.path()).expect("cache");
        assert_eq!(values(second.tokens(&enc, &clouds, &device, None).expect("from disk")), direct);
        assert_eq!((second.stats.hits, second.stats.misses), (2, 0));

        // Torn files (a crash mid-write of an older version) are misses, then rewritten.
        for f in &files {
            let bytes = std::fs::read(f).expect("read");
            std::fs::write(f, &bytes[..bytes.len() / 2]).expect("tear");
        }
        let mut third = LidarCache::on_disk(dir.path()).expect("cache");
        assert_eq!(values(third.tokens(&enc, &clouds, &device, None).expect("recomputed")), direct);
        assert_eq!((third.stats.hits, third.stats.misses), (0, 2));
        let mut fourth = LidarCache::on_disk(dir.path()).expect("cache");
        fourth.tokens(&enc, &clouds, &device, None).expect("from disk again");
        assert_eq!((fourth.stats.hits, fourth.stats.misses), (2, 0), "the torn files were rewritten");
    }

    #[test]
    fn a_source_finds_its_entry_under_the_same_weights_only() {
        let device = Device::flex();
        let enc = encoder(&device);
        let dir = tempfile::tempdir().expect("tempdir");
        let c = cloud(0.1);
        let direct = values(enc.tokens(std::slice::from_ref(&c), &device).expect("forward"));
        let mut cache = LidarCache::on_disk(dir.path()).expect("cache");
        assert!(cache.prepare(&enc));
        assert!(cache.lookup_source("scan-a", &enc).is_none(), "never seen");
        let loaded = [ScanRef::Loaded { cloud: &c, source: Some("scan-a") }];
        assert_eq!(values(cache.tokens_for(&enc, &loaded, &device, None).expect("computed")), direct);

        // Another process: found by source, the same tokens; other sources are not.
        let mut later = LidarCache::on_disk(dir.path()).expect("cache");
        assert!(later.prepare(&enc));
        let found = later.lookup_source("scan-a", &enc).expect("remembered on disk");
        assert!(later.lookup_source("scan-b", &enc).is_none());
        let served = later.tokens_for(&enc, &[ScanRef::Cached(&found)], &device, None).expect("served");
        assert_eq!(values(served), direct);
        assert_eq!((later.stats.hits, later.stats.misses), (1, 0));

        // Other weights: the source is unknown to them.
        let model = Utonia::new(&UtoniaConfig::preset(UtoniaPreset::Tiny), 8, &device).expect("config");
        let other = UtoniaEncoder::new(model, UtoniaAdapt::Frozen, Some(vec![0, 2])).expect("encoder");
        let mut third = LidarCache::on_disk(dir.path()).expect("cache");
        assert!(third.prepare(&other));
        assert!(third.lookup_source("scan-a", &other).is_none(), "keyed by the weights too");
        // Nothing bound: nothing found.
        assert!(LidarCache::on_disk(dir.path()).expect("cache").lookup_source("scan-a", &enc).is_none());
    }

    #[test]
    fn per_cloud_patches_are_other_entries_than_the_batch_minimum() {
        let device = Device::flex();
        let batch_min = encoder(&device);
        let mut per_cloud = encoder(&device);
        per_cloud.model.config.patch_rule = PatchRule::PerCloud;
        // Beside a smaller cloud the batch minimum shrinks a cloud's patches and per-cloud
        // patches do not, so one key for both rules could serve another rule's tokens.
        let clouds = [cloud(0.0), cloud(0.35)];
        let mut cache = LidarCache::new();
        cache.tokens(&batch_min, &clouds, &device, None).expect("batch-min");
        assert_eq!(cache.stats.misses, 2);
        let got = values(cache.tokens(&per_cloud, &clouds, &device, None).expect("per-cloud"));
        assert_eq!(cache.stats.misses, 4, "the patch rule is part of the key");
        assert_eq!(got, values(per_cloud.tokens(&clouds, &device).expect("direct")));
        cache.tokens(&batch_min, &clouds, &device, None).expect("batch-min again");
        assert_eq!((cache.stats.hits, cache.stats.misses), (2, 4), "the old keys still hit");
    }

    #[test]
    fn a_shuffled_curve_order_is_other_entries_than_the_fixed_one() {
        let device = Device::flex();
        let fixed = encoder(&device);
        let mut shuffled = encoder(&device);
        shuffled.model.config.curve_order = CurveOrder::Shuffled { seed: 3 };
        let clouds = [cloud(0.0)];
        let mut cache = LidarCache::new();
        let a = values(cache.tokens(&fixed, &clouds, &device, None).expect("fixed"));
        let b = values(cache.tokens(&shuffled, &clouds, &device, None).expect("shuffled"));
        assert_eq!(cache.stats.misses, 2, "the curve order is part of the key");
        assert_ne!(a, b, "another curve order gives other tokens");
        assert_eq!(b, values(shuffled.tokens(&clouds, &device).expect("direct")));
    }

    #[test]
    fn a_disk_entry_with_other_stages_is_a_miss() {
        let device = Device::flex();
        let enc = encoder(&device);
        let channels = &enc.model.config.channels;
        let entry = Entry {
            stages: vec![CachedStage { stage: 0, feat: vec![0.0; 2 * channels[0]], coord: vec![[1.0, 2.0, 3.0]; 2] }],
        };
        let dict = encode_entry(&entry, channels).expect("encode");
        assert!(decode_entry(&dict, &[0], channels).is_some());
        assert!(decode_entry(&dict, &[0, 2], channels).is_none(), "a stage missing");
        assert!(decode_entry(&dict, &[2], channels).is_none(), "another stage");
        let decoded = decode_entry(&dict, &[0], channels).expect("decoded");
        assert_eq!(decoded.stages[0].coord, vec![[1.0, 2.0, 3.0]; 2], "coordinates round-trip");
        // An entry of the older format (features only) is a miss, so it is recomputed.
        let mut old = StateDict::new();
        old.insert(
            format!("{STAGE_PREFIX}0"),
            RawTensor::new(vec![2, channels[0]], vec![0.0; 2 * channels[0]]).unwrap(),
        );
        assert!(decode_entry(&old, &[0], channels).is_none(), "no coordinates");
    }
}
