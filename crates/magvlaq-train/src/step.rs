//! One optimisation step: a batch of mined triplets through both branches, the losses,
//! backward, clipping, the grouped Adam update.

use std::collections::BTreeMap;

use burn::optim::GradientsParams;
use burn::tensor::{Device, Int, Tensor, TensorData};
use magvlaq_data::lidar::augment::LidarAugment;
use magvlaq_data::lidar::UtoniaInputConfig;
use magvlaq_data::SplitView;
use magvlaq_model::embed::{aerial_rows, cloud_of, load_ground_raw, SensorDrop};
use magvlaq_model::encoders::utonia::DropPathDraw;
use magvlaq_model::lidar_cache::Scan;
use magvlaq_model::magvlaq::{BranchCaches, GroundForward, MagVlaq};
use magvlaq_model::preprocess::Preprocess;
use magvlaq_model::scan_source::load_ground_scans;
use rayon::prelude::*;

use crate::config::RunConfig;
use crate::error::{Result, TrainError};
use crate::losses::{contrastive_loss, multi_domain_consistency, query_shift_penalty, triplet_loss, AuxInputs};
use crate::mining::Triplet;
use crate::optim::{add_grads, clip_grad_norm, scale_grads, GroupedAdam};
use crate::rng::Rng;

/// Stream tags of [`Rng::derive`].
pub const STREAM_AUGMENT: u64 = 1;
pub const STREAM_MODALITY: u64 = 2;
pub const STREAM_DEVICE: u64 = 3;
/// Utonia's stochastic depth masks of a micro-batch.
pub const STREAM_DROP_PATH: u64 = 4;

/// The scalar terms of one step (for the log).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepTerms {
    pub loss: f64,
    /// triplet, aux_aerial, aux_ground, aux_image, aux_lidar, query_shift (present ones).
    pub terms: BTreeMap<String, f64>,
    pub grad_norm: Option<f64>,
    pub dropped: Option<SensorDrop>,
}

fn scalar(t: &Tensor<1>) -> Result<f64> {
    let v = t
        .clone()
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .map_err(|e| TrainError::Invalid(format!("{e:?}")))?;
    v.first().map(|&x| x as f64).ok_or_else(|| TrainError::Invalid("empty loss".into()))
}

/// Whole-modality dropout of a step: the batch loses its camera or its LiDAR.
pub fn modality_drop(p: f32, seed: u64, epoch: usize, step: u64) -> Option<SensorDrop> {
    if p <= 0.0 {
        return None;
    }
    let mut r = Rng::derive(seed, &[STREAM_MODALITY, epoch as u64, step]);
    let u = r.uniform();
    if u < p as f64 / 2.0 {
        Some(SensorDrop::Camera)
    } else if u < p as f64 {
        Some(SensorDrop::Lidar)
    } else {
        None
    }
}

/// Everything a step reads that stays fixed over a run.
pub struct StepContext<'a> {
    pub cfg: &'a RunConfig,
    pub view: &'a SplitView,
    pub device: &'a Device,
    pub ground_pre: Preprocess,
    pub aerial_pre: Preprocess,
    pub lidar: UtoniaInputConfig,
}

/// Runs one optimiser step on `batch` and returns the updated model. The batch is cut
/// into micro-batches of `train.batch` queries (more than one with `train.accumulate`),
/// each with its own losses (as each GPU of a data-parallel run has); their gradients are
/// averaged before clipping and the update, and the logged terms are their means.
#[allow(clippy::too_many_arguments)]
pub fn train_step(
    ctx: &StepContext<'_>,
    model: MagVlaq,
    adam: &mut GroupedAdam,
    caches: &mut BranchCaches,
    batch: &[Triplet],
    epoch: usize,
    step: u64,
) -> Result<(MagVlaq, StepTerms)> {
    let t = &ctx.cfg.train;
    let seed = t.seed;
    let drop = t.sensors.dropped().or_else(|| modality_drop(t.modality_dropout, seed, epoch, step));
    // Dropout layers draw from the device RNG: seed it per step, so a resumed run draws the same.
    ctx.device.seed(Rng::derive(seed, &[STREAM_DEVICE, epoch as u64, step]).next_u64());
    let micro = t.batch.max(1);
    let parts = batch.len().div_ceil(micro);
    let mut out = StepTerms { dropped: drop, ..StepTerms::default() };
    let mut grads: Option<GradientsParams> = None;
    for (m, part) in batch.chunks(micro).enumerate() {
        let (g, terms) = micro_grads(ctx, &model, caches, part, drop, (epoch, step), m * micro)?;
        grads = Some(match grads {
            None => g,
            Some(mut acc) => {
                add_grads(&model, &mut acc, g);
                acc
            }
        });
        out.loss += terms.loss / parts as f64;
        for (k, v) in terms.terms {
            *out.terms.entry(k).or_default() += v / parts as f64;
        }
    }
    let mut grads = grads.ok_or_else(|| TrainError::Invalid(format!("epoch {epoch} step {step}: an empty batch")))?;
    if parts > 1 {
        scale_grads(&model, &mut grads, 1.0 / parts as f32);
    }
    if t.grad_clip > 0.0 {
        out.grad_norm = Some(clip_grad_norm(&model, &mut grads, t.grad_clip)?);
    }
    let model = adam.step(model, grads)?;
    Ok((model, out))
}

/// The gradients and loss terms of one micro-batch; `first` is its first query's index
/// in the step (the augmentation streams follow it).
fn micro_grads(
    ctx: &StepContext<'_>,
    model: &MagVlaq,
    caches: &mut BranchCaches,
    batch: &[Triplet],
    drop: Option<SensorDrop>,
    (epoch, step): (usize, u64),
    first: usize,
) -> Result<(GradientsParams, StepTerms)> {
    let t = &ctx.cfg.train;
    let want_aux = t.weights.aux > 0.0;
    let augmented = t.augment != LidarAugment::none();
    // A training forward: Utonia's stochastic depth draws from the micro-batch's stream.
    let draw = Some(DropPathDraw {
        seed: Rng::derive(t.seed, &[STREAM_DROP_PATH, epoch as u64, step, first as u64]).next_u64(),
    });
    let ground = if !augmented {
        // Unaugmented scans are what their files give: those whose tokens the cache holds
        // are not read.
        let lookup = caches.lidar.prepare(&model.lidar).then_some((&caches.lidar, &model.lidar));
        let queries: Vec<usize> = batch.iter().map(|tr| tr.query).collect();
        let colour = Some(ctx.cfg.model.lidar.colours);
        let (images, scans) = load_ground_scans(ctx.view, &queries, drop, colour, &ctx.lidar, lookup)?;
        let images = if images.is_empty() { None } else { Some(ctx.ground_pre.batch(&images, ctx.device)?) };
        let refs: Vec<_> = scans.iter().map(Scan::as_ref).collect();
        let scans = if refs.is_empty() { None } else { Some(refs.as_slice()) };
        model.ground_forward_scans(images, scans, caches, want_aux, ctx.device, draw)?
    } else {
        augmented_ground(ctx, model, caches, batch, drop, (epoch, step), first, (want_aux, draw))?
    };

    // Aerial side: each distinct tile once, then gathered per query as the reference lays
    // them out (positive, then the negatives).
    let k = t.negs_per_query;
    let mut rows: Vec<usize> =
        batch.iter().flat_map(|tr| std::iter::once(tr.positive).chain(tr.negatives.iter().copied())).collect();
    let layout = rows.clone();
    rows.sort_unstable();
    rows.dedup();
    let aerial_unique = aerial_rows(model, ctx.view, &rows, &ctx.aerial_pre, Some(&mut *caches), ctx.device)?;
    let gather: Vec<i64> = layout.iter().map(|r| rows.binary_search(r).unwrap_or(0) as i64).collect();
    let idx = Tensor::<1, Int>::from_data(TensorData::new(gather, [layout.len()]), ctx.device);
    let aerial = aerial_unique.clone().select(0, idx); // [B * (1 + K), D]
    let b = batch.len();
    let d = aerial.dims()[1];
    let per_query = aerial.clone().reshape([b, 1 + k, d]);
    let pos = per_query.clone().narrow(1, 0, 1).reshape([b, d]);
    let neg = per_query.narrow(1, 1, k);

    let q = ground.output.descriptor.clone();
    let l_tri = triplet_loss(q.clone(), pos, neg, t.margin)?;
    let mut out = StepTerms { dropped: drop, ..StepTerms::default() };
    out.terms.insert("triplet".into(), scalar(&l_tri)?);
    let mut total = l_tri.mul_scalar(t.weights.triplet);

    let radii = magvlaq_geo::MiningRadii::new(t.positive_radius, t.negative_radius)
        .map_err(|e| TrainError::Config(e.to_string()))?;
    let ground_pos: Vec<[f64; 2]> = batch.iter().map(|tr| ctx.view.queries[tr.query].utm).collect();
    if t.weights.contrastive > 0.0 {
        // Every distinct tile of the step once (a tile mined for two queries would
        // otherwise count twice in the denominators).
        let unique_pos: Vec<[f64; 2]> = rows.iter().map(|&r| ctx.view.tiles[r].utm).collect();
        let term = contrastive_loss(q.clone(), &ground_pos, aerial_unique.clone(), &unique_pos, radii, t.temperature)?;
        if let Some(l) = term {
            out.terms.insert("contrastive".into(), scalar(&l)?);
            total = total + l.mul_scalar(t.weights.contrastive);
        }
    }
    if want_aux {
        let aerial_pos: Vec<[f64; 2]> = layout.iter().map(|&r| ctx.view.tiles[r].utm).collect();
        let aux = multi_domain_consistency(
            AuxInputs {
                ground: ground.output.descriptor.clone(),
                image_only: ground.image_only.clone(),
                lidar_only: ground.lidar_only.clone(),
                aerial,
                ground_pos: &ground_pos,
                aerial_pos: &aerial_pos,
            },
            radii,
        )?;
        for (name, term) in [
            ("aux_aerial", &aux.aerial_aerial),
            ("aux_ground", &aux.ground),
            ("aux_image", &aux.image),
            ("aux_lidar", &aux.lidar),
        ] {
            if let Some(v) = term {
                out.terms.insert(name.into(), scalar(v)?);
            }
        }
        if let Some(a) = aux.total(t.weights.aux) {
            total = total + a;
        }
    }
    if let (Some(dq), true) = (&ground.output.query_shift, t.weights.query_shift > 0.0) {
        let l_q = query_shift_penalty(dq.clone());
        out.terms.insert("query_shift".into(), scalar(&l_q)?);
        total = total + l_q.mul_scalar(t.weights.query_shift);
    }
    out.loss = scalar(&total)?;
    if !out.loss.is_finite() {
        return Err(TrainError::Invalid(format!("epoch {epoch} step {step}: the loss is {} (diverged)", out.loss)));
    }
    let grads = total.backward();
    Ok((GradientsParams::from_grads(grads, model), out))
}

/// The ground side of a micro-batch with LiDAR augmentation: every scan read and
/// augmented, kept out of the LiDAR token cache.
#[allow(clippy::too_many_arguments)]
fn augmented_ground(
    ctx: &StepContext<'_>,
    model: &MagVlaq,
    caches: &mut BranchCaches,
    batch: &[Triplet],
    drop: Option<SensorDrop>,
    (epoch, step): (usize, u64),
    first: usize,
    (want_aux, drop_path): (bool, Option<DropPathDraw>),
) -> Result<GroundForward> {
    let t = &ctx.cfg.train;
    let seed = t.seed;
    // Read and preprocessed in parallel; each sample's augmentation is drawn from its own
    // stream, so the order of the work does not change the numbers.
    let samples = batch
        .par_iter()
        .enumerate()
        .map(|(i, tr)| {
            let mut raw = load_ground_raw(ctx.view, tr.query, drop, Some(ctx.cfg.model.lidar.colours))?;
            let stream = [STREAM_AUGMENT, epoch as u64, step, (first + i) as u64];
            let draw = t.augment.draw(Rng::derive(seed, &stream).next_u64());
            let lidar_cfg = LidarAugment::input_config(&draw, &ctx.lidar);
            if let Some(xyz) = raw.xyz.as_mut() {
                *xyz = LidarAugment::apply(&draw, xyz);
            }
            Ok((cloud_of(&raw, &lidar_cfg)?, raw.image))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut images = Vec::with_capacity(batch.len());
    let mut clouds = Vec::with_capacity(batch.len());
    for (cloud, image) in samples {
        clouds.extend(cloud);
        images.extend(image);
    }
    let images = if images.is_empty() { None } else { Some(ctx.ground_pre.batch(&images, ctx.device)?) };
    let clouds = if clouds.is_empty() { None } else { Some(clouds) };
    // Augmented scans are new at every step: keep them out of the LiDAR token cache.
    let kept_lidar = std::mem::take(&mut caches.lidar);
    let ground = model.ground_forward(images, clouds.as_deref(), Some(&mut *caches), want_aux, ctx.device, drop_path);
    caches.lidar = kept_lidar;
    Ok(ground?)
}
