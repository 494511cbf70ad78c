//! Frozen-prefix cache: the output of the frozen blocks of each image, keyed by the image
//! content, a fingerprint of the frozen weights and a preprocessing hash, kept in memory
//! and optionally on disk (one safetensors file per image and context).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use crate::encoders::dinov2::{PosInterpolation, TokenGrid};
use crate::encoders::ImageEncoder;
use crate::error::{ModelError, Result};
use crate::preprocess::Preprocess;
use crate::weights::state_dict::{read_safetensors, write_safetensors, RawTensor, StateDict};

/// Name of the hidden state inside a disk entry.
const HIDDEN_KEY: &str = "hidden";
/// Prefix of kept block outputs inside a disk entry.
const KEPT_PREFIX: &str = "kept.";

/// One image's frozen-prefix result: the hidden state after the prefix and the raw outputs
/// of the output blocks that lie inside it, each `[T, C]` row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct CachedPrefix {
    /// Token layout.
    pub grid: TokenGrid,
    /// `[T, C]` after the last frozen block.
    pub hidden: Vec<f32>,
    /// (block, `[T, C]` raw output) for output blocks inside the prefix.
    pub kept: Vec<(usize, Vec<f32>)>,
}

/// A string-keyed map behind `Arc<Mutex<..>>`: clones share the entries.
#[derive(Debug)]
pub struct SharedMap<V>(Arc<Mutex<HashMap<String, V>>>);

impl<V> Default for SharedMap<V> {
    fn default() -> Self {
        Self(Arc::new(Mutex::new(HashMap::new())))
    }
}

impl<V> Clone for SharedMap<V> {
    fn clone(&self) -> Self {
        Self(Arc::clone(&self.0))
    }
}

impl<V: Clone> SharedMap<V> {
    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, V>> {
        // A panic while holding the lock cannot leave a half-written entry (inserts are
        // single calls), so a poisoned map is still consistent.
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }
    pub fn get(&self, key: &str) -> Option<V> {
        self.lock().get(key).cloned()
    }
    pub fn insert(&self, key: String, value: V) {
        self.lock().insert(key, value);
    }
    pub fn len(&self) -> usize {
        self.lock().len()
    }
    pub fn is_empty(&self) -> bool {
        self.lock().is_empty()
    }
    pub fn clear(&self) {
        self.lock().clear();
    }
}

/// Subdirectory of a disk cache's source memo: one file per source, holding its entry key.
const SOURCES_DIR: &str = "sources";
/// Length of an entry key (BLAKE3, hex).
const KEY_HEX_LEN: usize = 64;

/// Where entries came from: a *source* (a string naming every file and setting an input
/// is prepared from, with each file's size and modification time) mapped to the key of
/// the entry it gave under one context, so that a later lookup serves the entry before
/// the input is read, decoded or prepared. In memory (shared by clones) and, for a disk
/// cache, one small file per source under `sources/` (a later process skips the read
/// too). An unreadable memo file is a miss, never an error.
#[derive(Debug, Clone, Default)]
pub(crate) struct SourceMemo {
    /// Source index key -> entry key.
    keys: SharedMap<String>,
    /// `<cache dir>/sources` (none: memory only).
    dir: Option<PathBuf>,
}

impl SourceMemo {
    /// A memo in memory, and under `<disk>/sources` when given.
    pub(crate) fn new(disk: Option<&Path>) -> Self {
        Self { keys: SharedMap::default(), dir: disk.map(|d| d.join(SOURCES_DIR)) }
    }

    /// The index key of `source` under `context`.
    fn index(context: &str, source: &str) -> String {
        let mut h = blake3::Hasher::new();
        h.update(context.as_bytes());
        h.update(b"\0source\0");
        h.update(source.as_bytes());
        h.finalize().to_hex().to_string()
    }

    fn path(&self, index: &str) -> Option<PathBuf> {
        self.dir.as_ref().map(|d| d.join(format!("{index}.key")))
    }

    /// The entry key `source` gave under `context`, from memory or disk.
    pub(crate) fn get(&self, context: &str, source: &str) -> Option<String> {
        let index = Self::index(context, source);
        if let Some(key) = self.keys.get(&index) {
            return Some(key);
        }
        let text = std::fs::read_to_string(self.path(&index)?).ok()?;
        let key = text.trim();
        let valid = key.len() == KEY_HEX_LEN && key.bytes().all(|b| b.is_ascii_hexdigit());
        valid.then(|| {
            self.keys.insert(index, key.to_string());
            key.to_string()
        })
    }

    /// Remembers that `source` gave the entry `key` under `context` (memory, and disk
    /// when the cache is on disk; written atomically).
    pub(crate) fn remember(&self, context: &str, source: &str, key: &str) -> Result<()> {
        let index = Self::index(context, source);
        if self.keys.get(&index).as_deref() == Some(key) {
            return Ok(());
        }
        if let Some(path) = self.path(&index) {
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
            }
            crate::weights::state_dict::write_file_atomic(&path, key.as_bytes())?;
        }
        self.keys.insert(index, key.to_string());
        Ok(())
    }
}

/// Hit/miss counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CacheStats {
    /// Entries served from memory or disk.
    pub hits: usize,
    /// Entries computed.
    pub misses: usize,
    /// Times the weight fingerprint was recomputed.
    pub rebinds: usize,
}

/// The cache. Create one per preprocessing setting; bind happens on use. Clones share
/// the stored entries (each keeps its own binding and counters).
#[derive(Debug, Clone)]
pub struct PrefixCache {
    preprocess_hash: String,
    disk: Option<PathBuf>,
    /// Shared by clones (several runs, or threads, serve from one store).
    memory: SharedMap<CachedPrefix>,
    /// Which entry each image file gave (see [`lookup_source`](Self::lookup_source)).
    sources: SourceMemo,
    /// Prefix length, frozen precision and parameter ids of the encoder the fingerprint was computed for.
    bound_ids: Vec<u64>,
    context: String,
    /// Counters.
    pub stats: CacheStats,
}

/// Parameter ids (and, with a hasher, a digest of their values) of visited modules.
pub(crate) struct Fingerprint {
    pub(crate) ids: Vec<u64>,
    pub(crate) hasher: Option<blake3::Hasher>,
}

impl ModuleVisitor for Fingerprint {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.ids.push(param.id.val());
        if let Some(h) = self.hasher.as_mut() {
            let data = param.val().into_data();
            h.update(format!("{:?}", data.shape()).as_bytes());
            h.update(&data.bytes()[..]);
        }
    }
}

impl PrefixCache {
    /// A memory cache; `preprocess_hash` identifies the preprocessing (see
    /// [`crate::preprocess::Preprocess::hash`]).
    pub fn in_memory(preprocess_hash: &str) -> Self {
        Self {
            preprocess_hash: preprocess_hash.to_string(),
            disk: None,
            memory: SharedMap::default(),
            sources: SourceMemo::default(),
            bound_ids: Vec::new(),
            context: String::new(),
            stats: CacheStats::default(),
        }
    }

    /// A memory cache for images preprocessed by `preprocess` (keyed by its hash).
    pub fn for_preprocess(preprocess: &Preprocess) -> Self {
        Self::in_memory(&preprocess.hash())
    }

    /// A disk-backed cache under `dir` for images preprocessed by `preprocess`.
    pub fn on_disk_for(preprocess: &Preprocess, dir: &Path) -> Result<Self> {
        Self::on_disk(&preprocess.hash(), dir)
    }

    /// A memory cache backed by files under `dir`.
    pub fn on_disk(preprocess_hash: &str, dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| ModelError::io(dir, e))?;
        let mut cache = Self::in_memory(preprocess_hash);
        cache.disk = Some(dir.to_path_buf());
        cache.sources = SourceMemo::new(Some(dir));
        Ok(cache)
    }

    /// Entries in memory.
    pub fn len(&self) -> usize {
        self.memory.len()
    }

    /// Whether memory holds no entry.
    pub fn is_empty(&self) -> bool {
        self.memory.is_empty()
    }

    /// The current context digest (weights of the prefix, its length, output blocks and
    /// preprocessing).
    pub fn context(&self) -> &str {
        &self.context
    }

    fn prefix_params(encoder: &ImageEncoder, prefix: usize, hash: bool) -> Fingerprint {
        // The precision is among the ids, so a change of it alone rebinds.
        let ids = vec![prefix as u64, encoder.vit.frozen_precision as u64];
        let mut f = Fingerprint { ids, hasher: hash.then(blake3::Hasher::new) };
        encoder.vit.embeddings.visit(&mut f);
        for block in &encoder.vit.blocks[..prefix] {
            block.visit(&mut f);
        }
        f
    }

    /// Recomputes the weight fingerprint when the encoder's prefix parameters (by id) or
    /// the prefix length changed. Parameter ids change whenever weights are (re)loaded.
    pub fn bind(&mut self, encoder: &ImageEncoder, prefix: usize) {
        let ids = Self::prefix_params(encoder, prefix, false).ids;
        if ids == self.bound_ids && !self.context.is_empty() {
            return;
        }
        let f = Self::prefix_params(encoder, prefix, true);
        let mut h = f.hasher.unwrap_or_default();
        h.update(format!("{:?}|{}", encoder.out_blocks, self.preprocess_hash).as_bytes());
        // The position-grid rule changes every token; the default's keys stay as they were.
        let interpolation = encoder.vit.embeddings.interpolation;
        if interpolation != PosInterpolation::Size {
            h.update(format!("|{interpolation:?}").as_bytes());
        }
        // So does the frozen blocks' arithmetic; f32's keys stay as they were.
        let precision = encoder.vit.frozen_precision;
        if !precision.is_default() {
            h.update(format!("|frozen_precision={}", precision.name()).as_bytes());
        }
        self.context = h.finalize().to_hex().to_string();
        self.bound_ids = ids;
        self.stats.rebinds += 1;
    }

    /// The key of one image `[1, 3, H, W]` under the current context.
    pub fn key(&self, image: TensorData) -> Result<String> {
        let data = image.convert::<f32>();
        Ok(self.key_of(&data.shape().to_vec(), &data.bytes()[..]))
    }

    /// The key of each image of a batch `[B, 3, H, W]` under the current context, in
    /// batch order (equal to [`key`](Self::key) of each image alone), hashed in parallel.
    pub fn keys(&self, images: TensorData) -> Result<Vec<String>> {
        let data = images.convert::<f32>();
        let shape = data.shape().to_vec();
        let Some((&b, rest)) = shape.split_first() else {
            return Err(ModelError::Shape { expected: "a batch [B, 3, H, W]".into(), found: format!("{shape:?}") });
        };
        let one = [&[1][..], rest].concat();
        let bytes = &data.bytes()[..];
        let per = bytes.len() / b.max(1);
        Ok(bytes.par_chunks(per.max(1)).take(b).map(|image| self.key_of(&one, image)).collect())
    }

    /// BLAKE3 of (context, shape, values): a cryptographic content key, ~10x faster
    /// than sha256 on CPUs without SHA extensions (the key of every image is hashed on
    /// every training step).
    fn key_of(&self, shape: &[usize], values: &[u8]) -> String {
        let mut h = blake3::Hasher::new();
        h.update(self.context.as_bytes());
        h.update(format!("{shape:?}").as_bytes());
        h.update(values);
        h.finalize().to_hex().to_string()
    }

    fn path(&self, key: &str) -> Option<PathBuf> {
        self.disk.as_ref().map(|d| d.join(format!("{key}.safetensors")))
    }

    /// Looks an entry up in memory, then on disk.
    pub fn get(&mut self, key: &str) -> Result<Option<CachedPrefix>> {
        let found = self.fetch(key);
        match found {
            Some(_) => self.stats.hits += 1,
            None => self.stats.misses += 1,
        }
        Ok(found)
    }

    /// The entry of `key` from memory or disk, uncounted.
    fn fetch(&self, key: &str) -> Option<CachedPrefix> {
        if let Some(e) = self.memory.get(key) {
            return Some(e);
        }
        let path = self.path(key).filter(|p| p.is_file())?;
        // A torn or foreign file is a miss: the entry is recomputed and rewritten.
        let dict = read_safetensors(&path)
            .map_err(|e| tracing::warn!("image cache entry {} unreadable ({e}); recomputing it", path.display()))
            .ok()?;
        let entry = decode_entry(&dict)?;
        self.memory.insert(key.to_string(), entry.clone());
        Some(entry)
    }

    /// The entry that the image of `source` gave before under the bound context (see
    /// [`bind`](Self::bind)), in memory or on disk, or None: never seen, the entry is
    /// gone or unreadable, or nothing is bound. A hit lets the caller skip reading and
    /// preprocessing the image (a 320 px tile's PNG decode and resize cost about as much
    /// as the rest of its share of a cached training step).
    pub fn lookup_source(&mut self, source: &str) -> Option<CachedPrefix> {
        if self.context.is_empty() {
            return None;
        }
        let entry = self.fetch(&self.sources.get(&self.context, source)?)?;
        self.stats.hits += 1;
        Some(entry)
    }

    /// Remembers that the image of `source` has the entry `key` under the bound context.
    pub fn remember_source(&self, source: &str, key: &str) -> Result<()> {
        if self.context.is_empty() {
            return Ok(());
        }
        self.sources.remember(&self.context, source, key)
    }

    /// Stores an entry (and writes it to disk for a disk cache).
    pub fn insert(&mut self, key: &str, entry: CachedPrefix) -> Result<()> {
        if let Some(path) = self.path(key) {
            write_safetensors(&path, &encode_entry(&entry)?)?;
        }
        self.memory.insert(key.to_string(), entry);
        Ok(())
    }

    /// Drops every memory entry (disk files stay; their keys include the context).
    pub fn clear(&mut self) {
        self.memory.clear();
    }
}

fn encode_entry(e: &CachedPrefix) -> Result<StateDict> {
    let t = e.grid.tokens();
    let c = e.hidden.len() / t.max(1);
    let mut dict = StateDict::new();
    dict.insert(HIDDEN_KEY.into(), RawTensor::new(vec![t, c], e.hidden.clone())?);
    for (k, v) in &e.kept {
        dict.insert(format!("{KEPT_PREFIX}{k}"), RawTensor::new(vec![t, c], v.clone())?);
    }
    dict.insert("grid".into(), RawTensor::new(vec![3], vec![e.grid.prefix as f32, e.grid.h as f32, e.grid.w as f32])?);
    Ok(dict)
}

fn decode_entry(dict: &StateDict) -> Option<CachedPrefix> {
    let g = &dict.get("grid")?.data;
    let (&prefix, &h, &w) = (g.first()?, g.get(1)?, g.get(2)?);
    let grid = TokenGrid { prefix: prefix as usize, h: h as usize, w: w as usize };
    let hidden = dict.get(HIDDEN_KEY)?;
    if hidden.data.len() != grid.tokens() * hidden.shape.get(1).copied().unwrap_or(0) {
        return None;
    }
    let hidden = hidden.data.clone();
    let kept: Vec<(usize, Vec<f32>)> =
        dict.iter().filter_map(|(k, v)| Some((k.strip_prefix(KEPT_PREFIX)?.parse().ok()?, v.data.clone()))).collect();
    // A kept block of another size than the hidden state is a foreign or damaged entry.
    if kept.iter().any(|(_, v)| v.len() != hidden.len()) {
        return None;
    }
    Some(CachedPrefix { grid, hidden, kept })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2 x 2 patch grid with one prefix token, 3 channels, one kept block.
    fn entry() -> CachedPrefix {
        let grid = TokenGrid { prefix: 1, h: 2, w: 2 };
        let hidden: Vec<f32> = (0..5 * 3).map(|i| i as f32 * 0.5).collect();
        CachedPrefix { grid, hidden: hidden.clone(), kept: vec![(3, hidden.iter().map(|v| v + 1.0).collect())] }
    }

    #[test]
    fn a_torn_or_foreign_disk_entry_is_a_miss_not_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let mut cache = PrefixCache::on_disk("pre", dir.path()).unwrap();
        cache.insert("k", entry()).unwrap();
        // A new process reads it back from disk.
        let mut fresh = PrefixCache::on_disk("pre", dir.path()).unwrap();
        let back = fresh.get("k").unwrap().expect("hit");
        assert_eq!((back.hidden.len(), back.kept.len()), (15, 1));
        let file = dir.path().join("k.safetensors");
        let bytes = std::fs::read(&file).unwrap();
        // Torn by a crash: half the file.
        std::fs::write(&file, &bytes[..bytes.len() / 2]).unwrap();
        let mut torn = PrefixCache::on_disk("pre", dir.path()).unwrap();
        assert!(torn.get("k").unwrap().is_none());
        assert_eq!(torn.stats.misses, 1);
        // Recomputed and rewritten: the next process hits again.
        torn.insert("k", entry()).unwrap();
        assert!(PrefixCache::on_disk("pre", dir.path()).unwrap().get("k").unwrap().is_some());
        // A kept block of another size than the hidden state (a foreign entry) is a miss.
        let mut dict = encode_entry(&entry()).unwrap();
        assert!(decode_entry(&dict).is_some());
        dict.insert(format!("{KEPT_PREFIX}3"), RawTensor::new(vec![4], vec![0.0; 4]).unwrap());
        assert!(decode_entry(&dict).is_none());
    }
}
