//! The head module and its forwards.

use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear};
use burn::tensor::{Device, Tensor, TensorData};

use crate::aggregate::{DeltaQ, Gem};
use crate::error::{ModelError, Result};
use crate::fusion::OdeFusion;
use crate::head::aggregator::Aggregator;
use crate::head::config::{AggregatorKind, HeadConfig};
use crate::head::input_norm::InputNorm;
use crate::head::positions::fourier_positions;
use crate::head::tokens::PointTokens;
use crate::init::{linear, SeededRng};
use crate::kernels::gather::select_rows;
use crate::ops::l2_normalize;

/// LayerNorm epsilon of the token norms (PyTorch default).
const TOKEN_LN_EPS: f64 = 1e-5;
/// Seed offsets of the head's parts, so each gets its own stream (the aggregator's are
/// in [`crate::head::aggregator`]: 1, 4 and 7).
const SEED_DELTAQ: u64 = 2;
const SEED_FUSION: u64 = 3;
const SEED_IMAGE_ONLY: u64 = 5;
const SEED_LIDAR_ONLY: u64 = 6;

/// Where each ground token slot reads its row, sample-major, built on the host: token
/// sets (an image scale, a LiDAR stage) one after another along the token axis, each
/// padded to its largest sample; rows counted in the order the sets' rows are stacked
/// (image scales, then LiDAR stages), and the padding slots pointing past them (at the
/// zero row the caller appends).
struct TokenLayout {
    batch: usize,
    /// Per set: each sample's first row and real token count, and the set's width.
    sets: Vec<(Vec<(usize, usize)>, usize)>,
    rows: usize,
    index: Vec<usize>,
    mask: Vec<f32>,
    log_prior: Vec<f32>,
}

impl TokenLayout {
    fn new(batch: usize) -> Self {
        Self { batch, sets: Vec::new(), rows: 0, index: Vec::new(), mask: Vec::new(), log_prior: Vec::new() }
    }

    /// A set of `n` tokens per sample, stacked sample-major ([B, n] as rows).
    fn push_dense(&mut self, n: usize) {
        let samples = (0..self.batch).map(|b| (self.rows + b * n, n)).collect();
        self.rows += self.batch * n;
        self.sets.push((samples, n));
    }

    /// A set of clouds stacked with `offsets` (B + 1 entries).
    fn push_clouds(&mut self, offsets: &[usize]) {
        let samples: Vec<(usize, usize)> = offsets.windows(2).map(|w| (self.rows + w[0], w[1] - w[0])).collect();
        let width = samples.iter().map(|s| s.1).max().unwrap_or(0).max(1);
        self.rows += offsets.last().copied().unwrap_or(0);
        self.sets.push((samples, width));
    }

    /// Token slots per sample so far.
    fn slots(&self) -> usize {
        self.sets.iter().map(|s| s.1).sum()
    }

    /// Fills `index`, `mask` and `log_prior` (`-ln N` on the N real tokens of each set,
    /// so each set's prior mass totals 1; 0 on padding) for the sets pushed.
    fn finish(&mut self) {
        let zero_row = self.rows;
        for b in 0..self.batch {
            for (samples, width) in &self.sets {
                let (first, n) = samples[b];
                let prior = -(n.max(1) as f32).ln();
                for i in 0..*width {
                    let real = i < n;
                    self.index.push(if real { first + i } else { zero_row });
                    self.mask.push(if real { 1.0 } else { 0.0 });
                    self.log_prior.push(if real { prior } else { 0.0 });
                }
            }
        }
    }
}

/// The ground branch's results.
#[derive(Debug, Clone)]
pub struct GroundOutput {
    /// The fused descriptor `[B, out]`, L2-normalised.
    pub descriptor: Tensor<2>,
    /// The query shift used, `[B, S, D]` (ODE-C VLAQ only), for the L_q penalty.
    pub query_shift: Option<Tensor<3>>,
}

/// The ground tokens exactly as the aggregator sees them (for explanations).
#[derive(Debug, Clone)]
pub struct GroundTokens {
    /// LN(image tokens of the last scale) ++ LN(LiDAR tokens of the last stage), the
    /// LiDAR part padded to the batch's largest cloud: `[B, N_img + N_pts, C]`. With
    /// [`HeadConfig::ground_all_scales`] every scale's image tokens (scale-major), then
    /// every stage's padded LiDAR tokens.
    pub tokens: Tensor<3>,
    /// `[B, N_img + N_pts]`, 1 for real tokens, 0 for padding.
    pub mask: Tensor<2>,
    /// The query shift `[B, S, D]` (ODE-C VLAQ only).
    pub query_shift: Option<Tensor<3>>,
    /// `[B, N_img + N_pts]`, ln of each token's prior mass in the VLAQ softmax, `-ln N_m`
    /// for a token of token set m: a sensor, or one scale of a sensor with
    /// `head.ground_all_scales` (`head.modality_balance` only; 0 on padding).
    pub log_prior: Option<Tensor<2>>,
    /// Image tokens at the front of the token axis (0 without a camera).
    pub n_image: usize,
    /// Padded LiDAR token slots after the image tokens (0 without a LiDAR).
    pub n_lidar: usize,
}

/// Projectors, fusion and aggregation of MAG-VLAQ.
#[derive(Module, Debug)]
pub struct MagVlaqHead {
    /// Fixed standardisation of the ground image tokens per scale, the LiDAR features
    /// per stage and the aerial tokens per map type (`head.standardise_inputs`; empty
    /// when off).
    pub image_input: Vec<InputNorm>,
    pub lidar_input: Vec<InputNorm>,
    pub aerial_input: Vec<InputNorm>,
    /// Ground image projector per scale (one entry when shared).
    pub image_proj: Vec<Linear>,
    /// LiDAR projection per stage before its chart (`head.lidar_planes`, the official
    /// `UtoniaFE.projs`; empty when off).
    pub lidar_plane_proj: Vec<Linear>,
    /// LiDAR projector (chart) per stage.
    pub lidar_proj: Vec<Linear>,
    /// Aerial projector per map type (and per scale with `head.aerial_all_scales`,
    /// type-major).
    pub aerial_proj: Vec<Linear>,
    pub image_norm: Option<LayerNorm>,
    pub lidar_norm: Option<LayerNorm>,
    pub aerial_norm: Option<LayerNorm>,
    /// VLAQ, GeM or BoQ (`head.aggregator`).
    pub aggregator: Aggregator,
    pub deltaq: Option<DeltaQ>,
    pub fusion: Option<OdeFusion>,
    /// Image-only and LiDAR-only pooling heads (raw last-scale tokens -> out; the LiDAR
    /// one reads the last stage's plane projection with `head.lidar_planes`).
    pub image_only: Gem,
    pub lidar_only: Gem,
    pub shared_image_projection: bool,
    pub modality_balance: bool,
    /// The ground aggregator reads every scale's tokens ([`HeadConfig::ground_all_scales`]).
    pub ground_all_scales: bool,
    /// Aerial scales read per map type ([`HeadConfig::aerial_scales`]).
    pub aerial_scales: usize,
    /// `head.lidar_position_octaves` and the longest wavelength (m).
    pub lidar_position_octaves: usize,
    pub lidar_position_wavelength_m: f64,
}

impl MagVlaqHead {
    /// A seeded head.
    pub fn new(cfg: &HeadConfig, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let mut rng = SeededRng::new(cfg.seed);
        let n_img = if cfg.share_image_projection { 1 } else { cfg.scales() };
        let image_proj = (0..n_img).map(|_| linear(cfg.image_dim, cfg.token_dim, &mut rng, device)).collect();
        let lidar_plane_proj = (0..cfg.lidar_planes.len())
            .map(|i| linear(cfg.lidar_input_dim(i), cfg.lidar_planes[i], &mut rng, device))
            .collect();
        let lidar_proj =
            (0..cfg.scales()).map(|i| linear(cfg.lidar_chart_dim(i), cfg.token_dim, &mut rng, device)).collect();
        // One per map type and aerial scale, type-major (one per type by default).
        let aerial_sets = cfg.map_types * cfg.aerial_scales();
        let aerial_proj = (0..aerial_sets).map(|_| linear(cfg.aerial_dim, cfg.token_dim, &mut rng, device)).collect();
        let norm =
            || cfg.token_norm.then(|| LayerNormConfig::new(cfg.token_dim).with_epsilon(TOKEN_LN_EPS).init(device));
        let odec = cfg.aggregator == AggregatorKind::OdecVlaq;
        let aggregator = Aggregator::new(cfg, device)?;
        let deltaq = if odec {
            Some(DeltaQ::new(
                &cfg.deltaq,
                cfg.vlaq.n_queries,
                cfg.vlaq.query_dim,
                cfg.seed.wrapping_add(SEED_DELTAQ),
                device,
            )?)
        } else {
            None
        };
        let fusion = if odec {
            Some(OdeFusion::new(&cfg.fusion_config(), cfg.seed.wrapping_add(SEED_FUSION), device)?)
        } else {
            None
        };
        let only = |dim: usize, seed: u64| {
            Gem::new(&crate::aggregate::GemConfig { token_dim: dim, ..cfg.gem_config() }, seed, device)
        };
        let inputs = |dims: Vec<usize>| {
            if cfg.standardise_inputs {
                dims.into_iter().map(|d| InputNorm::identity(d, device)).collect()
            } else {
                Vec::new()
            }
        };
        Ok(Self {
            image_input: inputs(vec![cfg.image_dim; cfg.scales()]),
            lidar_input: inputs(cfg.lidar_dims.clone()),
            aerial_input: inputs(vec![cfg.aerial_dim; aerial_sets]),
            image_proj,
            lidar_plane_proj,
            lidar_proj,
            aerial_proj,
            image_norm: norm(),
            lidar_norm: norm(),
            aerial_norm: norm(),
            aggregator,
            deltaq,
            fusion,
            image_only: only(cfg.image_dim, cfg.seed.wrapping_add(SEED_IMAGE_ONLY))?,
            lidar_only: only(cfg.lidar_only_dim(), cfg.seed.wrapping_add(SEED_LIDAR_ONLY))?,
            shared_image_projection: cfg.share_image_projection,
            modality_balance: cfg.modality_balance,
            ground_all_scales: cfg.ground_all_scales,
            aerial_scales: cfg.aerial_scales(),
            lidar_position_octaves: cfg.lidar_position_octaves,
            lidar_position_wavelength_m: cfg.lidar_position_wavelength_m,
        })
    }

    fn scales(&self) -> usize {
        self.lidar_proj.len()
    }

    fn image_projector(&self, scale: usize) -> &Linear {
        if self.shared_image_projection {
            &self.image_proj[0]
        } else {
            &self.image_proj[scale]
        }
    }

    /// `x` standardised by entry `i` of `inputs` (unchanged when the head has none).
    fn standardise<const D: usize>(inputs: &[InputNorm], i: usize, x: Tensor<D>) -> Tensor<D> {
        match inputs.get(i) {
            Some(n) => n.forward(x),
            None => x,
        }
    }

    /// Stage `i`'s projector input: its standardised features, then the position
    /// features when the head encodes positions (the tokens must carry them).
    /// feat: [N, C_i], pos: [N, 3] metres -> [N, C_i + 4 * octaves]
    fn lidar_input_row(&self, i: usize, feat: Tensor<2>, pos: Option<&Tensor<2>>) -> Result<Tensor<2>> {
        let feat = Self::standardise(&self.lidar_input, i, feat);
        if self.lidar_position_octaves == 0 {
            return Ok(feat);
        }
        let pos = pos
            .ok_or_else(|| ModelError::Input("head.lidar_position_octaves needs LiDAR tokens with positions".into()))?;
        let enc = fourier_positions(pos.clone(), self.lidar_position_octaves, self.lidar_position_wavelength_m);
        Ok(Tensor::cat(vec![feat, enc], 1))
    }

    /// Stage `i`'s chart input: its projector input, through the stage's plane
    /// projection when the head has them (`head.lidar_planes`).
    /// feat: [N, C_i], pos: [N, 3] metres -> [N, P_i] (or [N, C_i + 4 * octaves])
    fn lidar_chart_row(&self, i: usize, feat: Tensor<2>, pos: Option<&Tensor<2>>) -> Result<Tensor<2>> {
        let input = self.lidar_input_row(i, feat, pos)?;
        Ok(match self.lidar_plane_proj.get(i) {
            Some(plane) => plane.forward(input),
            None => input,
        })
    }

    /// The token LayerNorm: one fused differentiable operation on the flex backend with
    /// autodiff (burn's LayerNorm is a chain of ~10 elementwise nodes over every token,
    /// forward and backward), burn's elsewhere. x: [B, N, C] -> [B, N, C]
    fn norm3(norm: &Option<LayerNorm>, x: Tensor<3>) -> Tensor<3> {
        match norm {
            Some(n) => match crate::kernels::autodiff::layer_norm_tracked(x.clone(), n, TOKEN_LN_EPS) {
                Some(y) => y,
                None => n.forward(x),
            },
            None => x,
        }
    }

    /// [`norm3`](Self::norm3) on rows. x: [N, C] -> [N, C]
    fn norm2(norm: &Option<LayerNorm>, x: Tensor<2>) -> Tensor<2> {
        let [n, c] = x.dims();
        Self::norm3(norm, x.reshape([1, n, c])).reshape([n, c])
    }

    /// The ground descriptor from the available modalities.
    /// image: L x [B, N_l, C_img] (shallow first), lidar: L stages of [N_s, C_s] with
    /// offsets -> [B, out]
    pub fn ground(&self, image: Option<&[Tensor<3>]>, lidar: Option<&[PointTokens]>) -> Result<GroundOutput> {
        let t = self.ground_tokens(image, lidar)?;
        let descriptor = self.aggregator.forward(t.tokens, Some(t.mask), t.query_shift.clone(), t.log_prior)?;
        Ok(GroundOutput { descriptor, query_shift: t.query_shift })
    }

    /// The scales (of `n_scales`) the ground aggregator reads: the last one, or every one
    /// with [`HeadConfig::ground_all_scales`].
    pub fn ground_scales(&self, n_scales: usize) -> std::ops::Range<usize> {
        if self.ground_all_scales {
            0..n_scales
        } else {
            n_scales.saturating_sub(1)..n_scales
        }
    }

    /// The aggregator's input on the ground side: projected, normalised last-scale tokens
    /// of the available modalities (image first, then LiDAR), their mask and the query
    /// shift; [`ground`](Self::ground) aggregates exactly these.
    /// image: L x [B, N_l, C_img] (shallow first), lidar: L stages of [N_s, C_s] with
    /// offsets -> tokens [B, N, C], mask [B, N], shift [B, S, D]
    pub fn ground_tokens(&self, image: Option<&[Tensor<3>]>, lidar: Option<&[PointTokens]>) -> Result<GroundTokens> {
        let l = self.scales();
        if image.is_none() && lidar.is_none() {
            return Err(ModelError::Input("a ground observation needs a camera or a LiDAR".into()));
        }
        if let Some(img) = image {
            if img.len() != l {
                return Err(ModelError::shape(format!("{l} image scales"), img.len()));
            }
        }
        if let Some(pts) = lidar {
            if pts.len() != l {
                return Err(ModelError::shape(format!("{l} LiDAR stages"), pts.len()));
            }
        }
        let b = match (image, lidar) {
            (Some(img), _) => img[0].dims()[0],
            (None, Some(pts)) => pts[0].batch(),
            (None, None) => 0,
        };
        if let (Some(img), Some(pts)) = (image, lidar) {
            if pts.iter().any(|p| p.batch() != b) || img.iter().any(|t| t.dims()[0] != b) {
                return Err(ModelError::shape(format!("batch {b} in every scale"), "different batch sizes"));
            }
        }
        // Projected tokens per scale.
        let z_img: Option<Vec<Tensor<3>>> = image.map(|img| {
            img.iter()
                .enumerate()
                .map(|(i, t)| self.image_projector(i).forward(Self::standardise(&self.image_input, i, t.clone())))
                .collect()
        });
        let z_pts: Option<Vec<PointTokens>> = lidar
            .map(|pts| {
                pts.iter()
                    .zip(&self.lidar_proj)
                    .enumerate()
                    .map(|(i, (p, proj))| {
                        let input = self.lidar_chart_row(i, p.feat.clone(), p.pos.as_ref())?;
                        Ok(p.map(|_| proj.forward(input)))
                    })
                    .collect::<Result<Vec<_>>>()
            })
            .transpose()?;
        // Fusion -> query shift.
        let query_shift = match (&self.fusion, &self.deltaq, self.aggregator.vlaq()) {
            (Some(fusion), Some(dq), Some(vlaq)) => {
                let img_sum: Option<Vec<Tensor<2>>> =
                    z_img.as_ref().map(|z| z.iter().map(|t| t.clone().mean_dim(1).squeeze_dim(1)).collect());
                let pts_sum: Option<Vec<Tensor<2>>> = z_pts.as_ref().map(|z| z.iter().map(PointTokens::mean).collect());
                let e = fusion.forward(img_sum.as_deref(), pts_sum.as_deref())?;
                Some(dq.forward(e, vlaq.queries()))
            }
            _ => None,
        };
        // Ground tokens of the last scale (or of every scale): LN(image) ++ LN(LiDAR),
        // padded with a mask. The norms run on the real rows of each sensor at once and one
        // row gather lays them out (padding slots read a zero row): one copy each way
        // instead of a pad, a join per cloud and a join per token set.
        let scales = self.ground_scales(l);
        let mut sources: Vec<Tensor<2>> = Vec::new();
        let mut layout = TokenLayout::new(b);
        if let Some(z) = &z_img {
            let rows: Vec<Tensor<2>> = scales
                .clone()
                .map(|s| {
                    let [tb, tn, tc] = z[s].dims();
                    layout.push_dense(tn);
                    z[s].clone().reshape([tb * tn, tc])
                })
                .collect();
            sources.push(Self::norm2(&self.image_norm, Tensor::cat(rows, 0)));
        }
        let n_image = layout.slots();
        if let Some(z) = &z_pts {
            let rows: Vec<Tensor<2>> = scales
                .clone()
                .map(|s| {
                    layout.push_clouds(&z[s].offsets);
                    z[s].feat.clone()
                })
                .collect();
            sources.push(Self::norm2(&self.lidar_norm, Tensor::cat(rows, 0)));
        }
        // At least one sensor's rows (checked at the top).
        let Some(first) = sources.first() else {
            return Err(ModelError::Input("a ground observation needs a camera or a LiDAR".into()));
        };
        let (c, device) = (first.dims()[1], first.device());
        sources.push(Tensor::zeros([1, c], &device));
        layout.finish();
        let n_slots = layout.slots();
        let tokens = select_rows(Tensor::cat(sources, 0), &layout.index)?.reshape([b, n_slots, c]);
        let mask = Tensor::from_data(TensorData::new(layout.mask, [b, n_slots]), &device);
        let log_prior =
            self.modality_balance.then(|| Tensor::from_data(TensorData::new(layout.log_prior, [b, n_slots]), &device));
        Ok(GroundTokens { tokens, mask, query_shift, log_prior, n_image, n_lidar: n_slots - n_image })
    }

    /// The aerial descriptor: one token set per map type, each projected by its own
    /// layer, aggregated with the shared queries, averaged, L2-normalised. With
    /// `head.aerial_all_scales` a map type's set is its scales' projected tokens joined.
    /// tiles: T * S_a x [B, N, C_aer], type-major (S_a = [`aerial_scales`](Self::aerial_scales)
    /// field, 1 by default: the last scale) -> [B, out]
    pub fn aerial(&self, tiles: &[Tensor<3>]) -> Result<Tensor<2>> {
        let mut sum: Option<Tensor<2>> = None;
        for z in self.aerial_tokens(tiles)? {
            let d = self.aggregator.forward(z, None, None, None)?;
            sum = Some(match sum {
                Some(s) => s + d,
                None => d,
            });
        }
        let sum = sum.ok_or_else(|| ModelError::Input("no aerial map type".into()))?;
        Ok(l2_normalize(sum.div_scalar((tiles.len() / self.aerial_scales.max(1)) as f64)))
    }

    /// The aggregator's input on the aerial side, one token set per map type (each
    /// scale's own projection, then the norm; the scales joined along the token axis,
    /// scale-major); [`aerial`](Self::aerial) aggregates exactly these.
    /// tiles: T * S_a x [B, N, C_aer] (type-major) -> T x [B, S_a * N, C]
    pub fn aerial_tokens(&self, tiles: &[Tensor<3>]) -> Result<Vec<Tensor<3>>> {
        let per_type = self.aerial_scales.max(1);
        if tiles.len() != self.aerial_proj.len() {
            return Err(ModelError::shape(
                format!("{} map types x {per_type} scales", self.aerial_proj.len() / per_type),
                tiles.len(),
            ));
        }
        let projected: Vec<Tensor<3>> = tiles
            .iter()
            .zip(&self.aerial_proj)
            .enumerate()
            .map(|(i, (t, proj))| {
                Self::norm3(&self.aerial_norm, proj.forward(Self::standardise(&self.aerial_input, i, t.clone())))
            })
            .collect();
        Ok(projected.chunks(per_type).map(|scales| Tensor::cat(scales.to_vec(), 1)).collect())
    }

    /// Image-only ground descriptor (GeM over the last scale's raw tokens).
    /// image_last: [B, N, C_img] -> [B, out]
    pub fn image_only(&self, image_last: Tensor<3>) -> Tensor<2> {
        self.image_only.forward(image_last, None)
    }

    /// LiDAR-only ground descriptor: GeM over the last stage's raw features, or over
    /// their plane projection with `head.lidar_planes` (the official head: GeM of the
    /// projected voxel features, `mm.py` `vox_proj`; that projection's input is
    /// standardised like the chart's).
    /// lidar_last: [N, C_last] with offsets -> [B, out]
    pub fn lidar_only(&self, lidar_last: &PointTokens) -> Result<Tensor<2>> {
        let (t, m) = if self.lidar_plane_proj.is_empty() {
            lidar_last.padded()
        } else {
            let last = self.scales() - 1;
            let projected = self.lidar_chart_row(last, lidar_last.feat.clone(), lidar_last.pos.as_ref())?;
            lidar_last.map(|_| projected).padded()
        };
        Ok(self.lidar_only.forward(t, Some(m)))
    }
}
