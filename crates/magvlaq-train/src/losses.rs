//! The MAG-VLAQ training losses (REFERENCE section 3):
//!
//! - [`triplet_loss`]: torch `TripletMarginLoss(margin, p = 2)` averaged over every
//!   (query, negative) pair, with torch's `pairwise_distance` (`||a - b + eps||_2`).
//! - [`distance_consistency`] / [`multi_domain_consistency`]: the reference's
//!   `compute_other_loss` with `otherloss_type = "bce"`: raw L2 descriptor distances used
//!   as logits of BCE-with-logits against geo targets (0 within 10 m, 1 beyond 25 m,
//!   masked in between; self pairs included), four terms weighted 0.01 each.
//! - [`query_shift_penalty`]: L_q = mean over the batch of `||dq||_F^2`.
//! - [`contrastive_loss`] (ours, off by default): multi-positive InfoNCE of the queries
//!   against every aerial tile of the step.
//!
//! Every function works on any device; on an autodiff device the result carries the graph.

use burn::tensor::activation::relu;
use burn::tensor::{Tensor, TensorData};
use magvlaq_geo::{planar_distance_m, MiningRadii};
use magvlaq_model::aggregate::DeltaQ;

use crate::error::{Result, TrainError};

/// torch `pairwise_distance`'s eps, added to the difference before the norm.
pub const PAIRWISE_EPS: f32 = 1e-6;
/// Added under the square root of [`cdist`] so that its gradient stays finite at zero
/// distance (self pairs): the value there is `sqrt(1e-12) = 1e-6` instead of 0, and the
/// gradient is exactly 0, as torch's `cdist` backward gives.
pub const CDIST_TINY: f32 = 1e-12;
/// Elements of the `[rows, M, D]` difference tensor [`cdist`] builds per chunk of rows.
pub const CDIST_CHUNK_ELEMS: usize = 1 << 22;
/// Triplet margin of the KITTI360-AG config (nuScenes-AG uses 0.1 as well).
pub const DEFAULT_TRIPLET_MARGIN: f32 = 0.1;
/// Weight of each of the four distance-consistency terms in the reference.
pub const DEFAULT_AUX_WEIGHT: f32 = 0.01;

fn shape_err(what: &str, detail: String) -> TrainError {
    TrainError::Invalid(format!("{what}: {detail}"))
}

/// torch `pairwise_distance(a, b, p = 2, eps = 1e-6)`: per row `||a - b + eps||_2`.
/// a: [N, D], b: [N, D] -> [N]
pub fn pairwise_distance(a: Tensor<2>, b: Tensor<2>) -> Result<Tensor<1>> {
    let (da, db) = (a.dims(), b.dims());
    if da != db {
        return Err(shape_err("pairwise_distance", format!("shapes differ: {da:?} vs {db:?}")));
    }
    Ok((a - b).add_scalar(PAIRWISE_EPS).powi_scalar(2).sum_dim(1).sqrt().reshape([da[0]]))
}

/// The reference's triplet loss: for every query b and each of its K negatives torch
/// `TripletMarginLoss(margin, p = 2)`, i.e. the mean over all (b, k) of
/// `relu(d(q_b, p_b) - d(q_b, n_bk) + margin)` with [`pairwise_distance`].
/// q: [B, D], p: [B, D], n: [B, K, D] -> [1]
pub fn triplet_loss(q: Tensor<2>, p: Tensor<2>, n: Tensor<3>, margin: f32) -> Result<Tensor<1>> {
    let [b, d] = q.dims();
    let [nb, k, nd] = n.dims();
    if p.dims() != [b, d] || nb != b || nd != d {
        return Err(shape_err(
            "triplet_loss",
            format!(
                "query {:?}, positive {:?}, negatives {:?} do not fit [B, D], [B, D], [B, K, D]",
                [b, d],
                p.dims(),
                [nb, k, nd]
            ),
        ));
    }
    if b == 0 || k == 0 {
        return Err(shape_err("triplet_loss", format!("needs at least one query and one negative (B = {b}, K = {k})")));
    }
    if !margin.is_finite() {
        return Err(TrainError::Config(format!("triplet margin must be finite, got {margin}")));
    }
    let d_pos = pairwise_distance(q.clone(), p)?.reshape([b, 1]);
    let q_rep = q.reshape([b, 1, d]).repeat_dim(1, k).reshape([b * k, d]);
    let d_neg = pairwise_distance(q_rep, n.reshape([b * k, d]))?.reshape([b, k]);
    Ok(relu((d_pos - d_neg).add_scalar(margin)).mean())
}

/// Euclidean distances like torch `cdist` (p = 2), computed from the differences (exact,
/// no `|a|^2 + |b|^2 - 2ab` cancellation) in chunks of rows, as
/// `sqrt(sum (a_i - b_j)^2 + CDIST_TINY)`: the gradient of a zero-distance pair (a self
/// pair) is exactly 0 and finite everywhere.
/// a: [N, D], b: [M, D] -> [N, M]
pub fn cdist(a: Tensor<2>, b: Tensor<2>) -> Result<Tensor<2>> {
    let [n, d] = a.dims();
    let [m, db] = b.dims();
    if d != db {
        return Err(shape_err("cdist", format!("feature widths differ: [{n}, {d}] vs [{m}, {db}]")));
    }
    if n == 0 || m == 0 || d == 0 {
        return Err(shape_err("cdist", format!("empty input: [{n}, {d}] vs [{m}, {db}]")));
    }
    let rows = (CDIST_CHUNK_ELEMS / (m * d)).clamp(1, n);
    let b3 = b.reshape([1, m, d]);
    let chunks: Vec<Tensor<2>> = (0..n)
        .step_by(rows)
        .map(|start| {
            let end = (start + rows).min(n);
            let a3 = a.clone().narrow(0, start, end - start).reshape([end - start, 1, d]);
            (a3 - b3.clone()).powi_scalar(2).sum_dim(2).reshape([end - start, m]).add_scalar(CDIST_TINY).sqrt()
        })
        .collect();
    Ok(Tensor::cat(chunks, 0))
}

/// BCE targets of a distance-consistency term, row-major over `[N, M]` pairs.
#[derive(Debug, Clone, PartialEq)]
pub struct BceTargets {
    pub rows: usize,
    pub cols: usize,
    /// 0 for a geo positive (< positive radius), 1 for a geo negative (> negative
    /// radius), 0 where masked. `[N * M]`.
    pub target: Vec<f32>,
    /// 1 where the pair counts, 0 where it is masked. `[N * M]`.
    pub weight: Vec<f32>,
    /// Pairs that count.
    pub kept: usize,
}

/// The radii, checked: both positive and finite, positive <= negative.
fn check_radii(radii: MiningRadii) -> Result<MiningRadii> {
    MiningRadii::new(radii.positive_m, radii.negative_m)
        .map_err(|e| TrainError::Config(format!("distance-consistency radii: {e}")))
}

/// Targets from UTM positions `[e, n]` in metres (reference radii: `MiningRadii::default()`,
/// 10 m and 25 m): 0 where the planar distance is below `radii.positive_m`, 1 where it is
/// above `radii.negative_m`, masked in between (self pairs, at distance 0, are positives).
pub fn bce_targets(pos_a: &[[f64; 2]], pos_b: &[[f64; 2]], radii: MiningRadii) -> Result<BceTargets> {
    let radii = check_radii(radii)?;
    if let Some(p) = pos_a.iter().chain(pos_b).find(|p| !(p[0].is_finite() && p[1].is_finite())) {
        return Err(TrainError::Invalid(format!("non-finite position {p:?}")));
    }
    let (rows, cols) = (pos_a.len(), pos_b.len());
    let mut target = Vec::with_capacity(rows * cols);
    let mut weight = Vec::with_capacity(rows * cols);
    for &a in pos_a {
        for &b in pos_b {
            let dist = planar_distance_m(a, b);
            let (t, w) = if dist < radii.positive_m {
                (0.0, 1.0)
            } else if dist > radii.negative_m {
                (1.0, 1.0)
            } else {
                (0.0, 0.0)
            };
            target.push(t);
            weight.push(w);
        }
    }
    let kept = weight.iter().filter(|&&w| w > 0.0).count();
    Ok(BceTargets { rows, cols, target, weight, kept })
}

/// torch `BCEWithLogitsLoss` with per-element weights 0/1, averaged over the kept
/// elements, in the stable form `max(x, 0) - x t + log(1 + exp(-|x|))`.
/// logits: [N, M] -> [1]
fn masked_bce_with_logits(logits: Tensor<2>, targets: &BceTargets) -> Tensor<1> {
    let device = logits.device();
    let shape = [targets.rows, targets.cols];
    let t = Tensor::<2>::from_data(TensorData::new(targets.target.clone(), shape), &device);
    let w = Tensor::<2>::from_data(TensorData::new(targets.weight.clone(), shape), &device);
    let loss = relu(logits.clone()) - logits.clone() * t + logits.abs().neg().exp().log1p();
    (loss * w).sum().div_scalar(targets.kept as f32)
}

/// One distance-consistency term: BCE-with-logits of the raw [`cdist`] descriptor
/// distances against [`bce_targets`], mean over the unmasked pairs; `None` when every
/// pair is masked.
/// feat_a: [N, D] (pos_a: N positions), feat_b: [M, D] (pos_b: M positions) -> [1]
pub fn distance_consistency(
    feat_a: Tensor<2>,
    pos_a: &[[f64; 2]],
    feat_b: Tensor<2>,
    pos_b: &[[f64; 2]],
    radii: MiningRadii,
) -> Result<Option<Tensor<1>>> {
    let [n, _] = feat_a.dims();
    let [m, _] = feat_b.dims();
    if pos_a.len() != n || pos_b.len() != m {
        return Err(shape_err(
            "distance_consistency",
            format!("{} and {} positions for {n} and {m} descriptor rows", pos_a.len(), pos_b.len()),
        ));
    }
    let targets = bce_targets(pos_a, pos_b, radii)?;
    if targets.kept == 0 {
        return Ok(None);
    }
    Ok(Some(masked_bce_with_logits(cdist(feat_a, feat_b)?, &targets)))
}

/// The descriptors of one training batch for the multi-domain consistency terms.
#[derive(Debug, Clone)]
pub struct AuxInputs<'a> {
    /// Fused ground descriptors `[B, D]`.
    pub ground: Tensor<2>,
    /// Ground descriptors from the images alone `[B, D]`; `None` when the camera is
    /// dropped or the model has no image branch.
    pub image_only: Option<Tensor<2>>,
    /// Ground descriptors from the LiDAR alone `[B, D]`; `None` when the scan is dropped.
    pub lidar_only: Option<Tensor<2>>,
    /// Aerial tile descriptors `[M, D]`.
    pub aerial: Tensor<2>,
    /// UTM positions of the B ground queries.
    pub ground_pos: &'a [[f64; 2]],
    /// UTM positions of the M aerial tiles.
    pub aerial_pos: &'a [[f64; 2]],
}

/// The reference's four distance-consistency terms, each `[1]` or `None` when absent
/// (a dropped modality) or fully masked.
#[derive(Debug, Clone)]
pub struct AuxTerms {
    /// aerial vs aerial.
    pub aerial_aerial: Option<Tensor<1>>,
    /// ground vs `[aerial; ground]`.
    pub ground: Option<Tensor<1>>,
    /// image-only ground vs `[aerial; image-only]`.
    pub image: Option<Tensor<1>>,
    /// LiDAR-only ground vs `[aerial; LiDAR-only]`.
    pub lidar: Option<Tensor<1>>,
}

impl AuxTerms {
    /// The present terms by name (for logging).
    pub fn named(&self) -> Vec<(&'static str, &Tensor<1>)> {
        [
            ("aerial_aerial", &self.aerial_aerial),
            ("ground", &self.ground),
            ("image", &self.image),
            ("lidar", &self.lidar),
        ]
        .into_iter()
        .filter_map(|(name, t)| t.as_ref().map(|t| (name, t)))
        .collect()
    }

    /// `weight * sum` of the present terms (reference weight 0.01 each); `None` when no
    /// term is present. -> [1]
    pub fn total(&self, weight: f32) -> Option<Tensor<1>> {
        self.named().into_iter().map(|(_, t)| t.clone()).reduce(|a, b| a + b).map(|s| s.mul_scalar(weight))
    }
}

/// One ground-side term: `ground` vs `[aerial; ground]`, positions likewise.
/// ground: [B, D], aerial: [M, D] -> [1]
fn ground_term(
    ground: Tensor<2>,
    ground_pos: &[[f64; 2]],
    aerial: &Tensor<2>,
    aerial_pos: &[[f64; 2]],
    radii: MiningRadii,
) -> Result<Option<Tensor<1>>> {
    let [_, da] = aerial.dims();
    let [_, dg] = ground.dims();
    if da != dg {
        return Err(shape_err("multi_domain_consistency", format!("aerial width {da} vs ground width {dg}")));
    }
    let pos: Vec<[f64; 2]> = aerial_pos.iter().chain(ground_pos).copied().collect();
    let db = Tensor::cat(vec![aerial.clone(), ground.clone()], 0);
    distance_consistency(ground, ground_pos, db, &pos, radii)
}

/// The four terms of the reference: aerial vs aerial; ground vs `[aerial; ground]`;
/// image-only vs `[aerial; image-only]`; LiDAR-only vs `[aerial; LiDAR-only]`. A missing
/// modality gives `None` for its term.
/// ground, image_only, lidar_only: [B, D], aerial: [M, D] -> four [1]
pub fn multi_domain_consistency(inputs: AuxInputs<'_>, radii: MiningRadii) -> Result<AuxTerms> {
    let b = inputs.ground_pos.len();
    for (name, t) in [
        ("ground", Some(&inputs.ground)),
        ("image_only", inputs.image_only.as_ref()),
        ("lidar_only", inputs.lidar_only.as_ref()),
    ] {
        if let Some(t) = t {
            let [rows, _] = t.dims();
            if rows != b {
                return Err(shape_err(
                    "multi_domain_consistency",
                    format!("{name} has {rows} rows for {b} ground positions"),
                ));
            }
        }
    }
    let aerial_aerial = distance_consistency(
        inputs.aerial.clone(),
        inputs.aerial_pos,
        inputs.aerial.clone(),
        inputs.aerial_pos,
        radii,
    )?;
    let ground = ground_term(inputs.ground, inputs.ground_pos, &inputs.aerial, inputs.aerial_pos, radii)?;
    let image = match inputs.image_only {
        Some(t) => ground_term(t, inputs.ground_pos, &inputs.aerial, inputs.aerial_pos, radii)?,
        None => None,
    };
    let lidar = match inputs.lidar_only {
        Some(t) => ground_term(t, inputs.ground_pos, &inputs.aerial, inputs.aerial_pos, radii)?,
        None => None,
    };
    Ok(AuxTerms { aerial_aerial, ground, image, lidar })
}

/// Additive mask value of an excluded logit: `exp(x + EXCLUDED - max)` underflows to 0.
const EXCLUDED: f32 = -1e30;

/// Multi-positive InfoNCE (supervised contrastive) of ground queries against every aerial
/// tile of the step: for query b, with s_bm = q_b . a_m / temperature,
/// `L_b = logsumexp_{m in P_b or N_b} s_bm - logsumexp_{m in P_b} s_bm`, where P_b are the
/// tiles within the positive radius and N_b those beyond the negative radius ([`bce_targets`]:
/// the tiles in between are left out); mean over the queries with at least one positive
/// and one negative, `None` when none has both. Ours, not the reference (which trains with
/// [`triplet_loss`] alone): the triplet term sees 3 of the step's 16 tiles per query, this
/// one all of them, and pushes the query away from every negative at once in proportion
/// to how close it is (README, training findings).
/// q: [B, D], a: [M, D] (both L2-normalised) -> [1]
pub fn contrastive_loss(
    q: Tensor<2>,
    q_pos: &[[f64; 2]],
    a: Tensor<2>,
    a_pos: &[[f64; 2]],
    radii: MiningRadii,
    temperature: f32,
) -> Result<Option<Tensor<1>>> {
    let ([b, d], [m, da]) = (q.dims(), a.dims());
    if d != da || q_pos.len() != b || a_pos.len() != m {
        return Err(shape_err(
            "contrastive_loss",
            format!(
                "queries {:?} ({} positions), tiles {:?} ({} positions)",
                [b, d],
                q_pos.len(),
                [m, da],
                a_pos.len()
            ),
        ));
    }
    if !(temperature > 0.0 && temperature.is_finite()) {
        return Err(TrainError::Config(format!("contrastive temperature {temperature} must be > 0")));
    }
    let targets = bce_targets(q_pos, a_pos, radii)?;
    let mut all_mask = vec![EXCLUDED; b * m];
    let mut pos_mask = vec![EXCLUDED; b * m];
    let mut row_weight = vec![0f32; b];
    for r in 0..b {
        let (mut has_pos, mut has_neg) = (false, false);
        for c in 0..m {
            let i = r * m + c;
            if targets.weight[i] == 0.0 {
                continue;
            }
            all_mask[i] = 0.0;
            if targets.target[i] == 0.0 {
                pos_mask[i] = 0.0;
                has_pos = true;
            } else {
                has_neg = true;
            }
        }
        if has_pos && has_neg {
            row_weight[r] = 1.0;
        } else {
            // A row left out: both sums over every tile, so its term is exactly 0 with a
            // zero gradient (a log of an empty sum would give inf * 0 = NaN).
            all_mask[r * m..(r + 1) * m].fill(0.0);
            pos_mask[r * m..(r + 1) * m].fill(0.0);
        }
    }
    let rows = row_weight.iter().filter(|&&w| w > 0.0).count();
    if rows == 0 {
        return Ok(None);
    }
    let device = q.device();
    let mask = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [b, m]), &device);
    // [B, M]; a constant per row (no gradient) keeps the exponentials in range, it cancels.
    let logits = q.matmul(a.transpose()).div_scalar(temperature);
    let shift = logits.clone().detach().max_dim(1); // [B, 1]
    let lse = |extra: Tensor<2>| (logits.clone() - shift.clone() + extra).exp().sum_dim(1).log(); // [B, 1]
    let per_row = lse(mask(all_mask)) - lse(mask(pos_mask)); // [B, 1]
    let w = Tensor::<2>::from_data(TensorData::new(row_weight, [b, 1]), &device);
    Ok(Some((per_row * w).sum().div_scalar(rows as f32)))
}

/// The query-shift penalty L_q = mean over the batch of `||dq_b||_F^2` (delegates to
/// [`DeltaQ::penalty`]).
/// dq: [B, S, D] -> [1]
pub fn query_shift_penalty(dq: Tensor<3>) -> Tensor<1> {
    DeltaQ::penalty(dq)
}
