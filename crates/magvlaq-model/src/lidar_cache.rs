//! Cached LiDAR tokens of a frozen Utonia: when no stage up to the last output stage
//! trains, a cloud's output-stage features depend only on the cloud and the weights, so
//! they are computed once per cloud (keyed by the cloud's bytes and a digest of the
//! weights) and reused by every later step, mining refresh and evaluation. Clouds change
//! with LiDAR augmentation, so a cache only pays off without it.

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use magvlaq_data::lidar::features::UTONIA_IN_CHANNELS;
use magvlaq_data::lidar::UtoniaInput;

use crate::cache::{CacheStats, Fingerprint, SharedMap};
use crate::encoders::utonia::{StageOutput, UtoniaEncoder};
use crate::error::{ModelError, Result};

/// One cloud's output stages: `[n_s, c_s]` rows per stage.
#[derive(Debug, Clone)]
struct Entry {
    stages: Vec<(usize, Vec<f32>)>,
}

/// The cache (in memory; clones share the entries).
#[derive(Debug, Default, Clone)]
pub struct LidarCache {
    /// Shared by clones.
    memory: SharedMap<Entry>,
    bound_ids: Vec<u64>,
    context: String,
    pub stats: CacheStats,
}

fn floats(t: Tensor<2>) -> Result<Vec<f32>> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| ModelError::Config(format!("tensor readback: {e:?}")))
}

impl LidarCache {
    pub fn new() -> Self {
        Self::default()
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
        let mut f = Fingerprint { ids: Vec::new(), hasher: None };
        encoder.model.visit(&mut f);
        if f.ids == self.bound_ids && !self.context.is_empty() {
            return;
        }
        let mut full = Fingerprint { ids: Vec::new(), hasher: Some(blake3::Hasher::new()) };
        encoder.model.visit(&mut full);
        let mut h = full.hasher.unwrap_or_default();
        h.update(format!("{:?}", encoder.out_stages).as_bytes());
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
    /// the plain forward when the encoder trains a stage it outputs.
    /// clouds: B inputs -> one `[N_s, C_s]` per output stage, with B cumulative offsets
    pub fn tokens(
        &mut self,
        encoder: &UtoniaEncoder,
        clouds: &[UtoniaInput],
        device: &Device,
    ) -> Result<Vec<StageOutput>> {
        if !Self::applies(encoder) {
            return encoder.tokens(clouds, device);
        }
        self.bind(encoder);
        let mut entries = Vec::with_capacity(clouds.len());
        for cloud in clouds {
            let key = self.key(cloud);
            if let Some(e) = self.memory.get(&key) {
                self.stats.hits += 1;
                entries.push(e);
                continue;
            }
            self.stats.misses += 1;
            let out = encoder.tokens(std::slice::from_ref(cloud), device)?;
            let stages = out.into_iter().map(|s| Ok((s.stage, floats(s.feat)?))).collect::<Result<Vec<_>>>()?;
            let entry = Entry { stages };
            self.memory.insert(key, entry.clone());
            entries.push(entry);
        }
        let mut out = Vec::with_capacity(encoder.out_stages.len());
        for (k, &stage) in encoder.out_stages.iter().enumerate() {
            let mut data = Vec::new();
            let mut offsets = Vec::with_capacity(entries.len());
            let mut channels = 0;
            let mut rows = 0;
            for e in &entries {
                let (s, v) =
                    e.stages.get(k).ok_or_else(|| ModelError::Config("LiDAR cache entry lacks a stage".into()))?;
                if *s != stage {
                    return Err(ModelError::Config(format!("LiDAR cache entry holds stage {s}, not {stage}")));
                }
                let c = encoder.model.config.channels[stage];
                channels = c;
                rows += v.len() / c.max(1);
                offsets.push(rows);
                data.extend_from_slice(v);
            }
            let feat = Tensor::<2>::from_data(TensorData::new(data, [rows, channels]), device);
            out.push(StageOutput { stage, feat, coord: Vec::new(), grid: Vec::new(), offsets });
        }
        Ok(out)
    }
}
