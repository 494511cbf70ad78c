//! VLAQ: query-residual aggregation (REFERENCE 2.2).
//!
//! z_n = Linear(C -> D)(x_n); S queries q_s (orthogonal init);
//! alpha[n, s] = softmax_n(z_n . q_s / sqrt(D)); v_s = sum_n alpha[n, s] (z_n - q_s);
//! v_s <- v_s / ||v_s||; out = L2(Linear(S*D -> out)(dropout(flatten(v)))).
//! The ground side may shift the queries per sample (`q_bias`), the aerial side never.

use burn::module::{Module, Param};
use burn::nn::{Dropout, DropoutConfig, Linear};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::query_init::QueryInit;
use crate::error::{ModelError, Result};
use crate::init::{linear, orthogonal_values, tensor, SeededRng};
use crate::ops::{l2_normalize, masked_softmax_tokens};

/// VLAQ hyper-parameters (paper: S = 64, D = 64, tokens 256, out 512).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VlaqConfig {
    pub n_queries: usize,
    pub query_dim: usize,
    pub token_dim: usize,
    pub out_dim: usize,
    pub dropout: f64,
    /// Intra-normalise each query's residual.
    pub intra_norm: bool,
    /// How the queries start (the reference: orthogonal).
    pub query_init: QueryInit,
}

impl Default for VlaqConfig {
    fn default() -> Self {
        Self {
            n_queries: 64,
            query_dim: 64,
            token_dim: 256,
            out_dim: 512,
            dropout: 0.0,
            intra_norm: true,
            query_init: QueryInit::Orthogonal,
        }
    }
}

/// The VLAQ aggregator.
#[derive(Module, Debug)]
pub struct Vlaq {
    /// Token projection C -> D (None when C == D, as the reference's Identity).
    pub token_proj: Option<Linear>,
    /// Query prototypes `[S, D]`.
    pub q_k: Param<Tensor<2>>,
    pub dropout: Dropout,
    /// `[S*D, out]`.
    pub out_proj: Linear,
    pub n_queries: usize,
    pub query_dim: usize,
    pub token_dim: usize,
    pub intra_norm: bool,
}

impl Vlaq {
    /// A seeded VLAQ.
    pub fn new(cfg: &VlaqConfig, seed: u64, device: &Device) -> Result<Self> {
        if cfg.n_queries == 0 || cfg.query_dim == 0 || cfg.token_dim == 0 || cfg.out_dim == 0 {
            return Err(ModelError::Config(format!("VLAQ dimensions must be positive: {cfg:?}")));
        }
        let mut rng = SeededRng::new(seed);
        let token_proj =
            (cfg.token_dim != cfg.query_dim).then(|| linear(cfg.token_dim, cfg.query_dim, &mut rng, device));
        let q =
            tensor(orthogonal_values(cfg.n_queries, cfg.query_dim, &mut rng), [cfg.n_queries, cfg.query_dim], device);
        Ok(Self {
            token_proj,
            q_k: Param::from_tensor(q),
            dropout: DropoutConfig::new(cfg.dropout).init(),
            out_proj: linear(cfg.n_queries * cfg.query_dim, cfg.out_dim, &mut rng, device),
            n_queries: cfg.n_queries,
            query_dim: cfg.query_dim,
            token_dim: cfg.token_dim,
            intra_norm: cfg.intra_norm,
        })
    }

    /// The shared query prototypes `[S, D]`.
    pub fn queries(&self) -> Tensor<2> {
        self.q_k.val()
    }

    /// The query-space projection of token rows. tokens: [M, C] -> z [M, D]
    pub fn project_rows(&self, tokens: Tensor<2>) -> Result<Tensor<2>> {
        let [m, c] = tokens.dims();
        if c != self.token_dim {
            return Err(ModelError::shape([m, self.token_dim], [m, c]));
        }
        Ok(match &self.token_proj {
            Some(p) => p.forward(tokens),
            None => tokens,
        })
    }

    /// The same aggregator with these queries, `[S, D]` row-major (still trainable).
    pub fn with_queries(mut self, q: &[f32]) -> Result<Self> {
        let shape = [self.n_queries, self.query_dim];
        if q.len() != shape[0] * shape[1] {
            return Err(ModelError::shape(shape, q.len()));
        }
        let data = burn::tensor::TensorData::new(q.to_vec(), shape);
        // map keeps the parameter's id (the optimiser's state is keyed by it), but a
        // parameter is trained only while its tensor requires a gradient, and a tensor made
        // from data does not: the new values inherit the old tensor's state (without this
        // the k-means queries stayed frozen).
        self.q_k = self.q_k.map(|old| {
            let new = Tensor::<2>::from_data(data, &old.device());
            if old.is_require_grad() {
                new.require_grad()
            } else {
                new
            }
        });
        Ok(self)
    }

    /// The projected tokens, the (shifted) queries and the assignment weights the
    /// aggregation uses: z [B, N, D], q [B, S, D], alpha [B, N, S] (softmax over the
    /// tokens n, so each query's weights sum to 1 over the real tokens).
    /// tokens: [B, N, C], mask: [B, N] (1 real, 0 padding), q_bias: [B, S, D]
    fn assign(
        &self,
        tokens: Tensor<3>,
        mask: Option<Tensor<2>>,
        q_bias: Option<Tensor<3>>,
        log_prior: Option<Tensor<2>>,
    ) -> Result<(Tensor<3>, Tensor<3>, Tensor<3>)> {
        let [b, n, c] = tokens.dims();
        if c != self.token_dim {
            return Err(ModelError::shape([b, n, self.token_dim], [b, n, c]));
        }
        for t in [&mask, &log_prior].into_iter().flatten() {
            if t.dims() != [b, n] {
                return Err(ModelError::shape([b, n], t.dims()));
            }
        }
        let z = match &self.token_proj {
            Some(p) => p.forward(tokens),
            None => tokens,
        };
        let d = self.query_dim;
        let q = self.q_k.val().unsqueeze_dim::<3>(0).expand([b, self.n_queries, d]);
        let q = match q_bias {
            Some(bias) => {
                if bias.dims() != [b, self.n_queries, d] {
                    return Err(ModelError::shape([b, self.n_queries, d], bias.dims()));
                }
                q + bias
            }
            None => q,
        };
        // scores [B, N, S] = z q^T / sqrt(D); softmax over tokens.
        let scores = z.clone().matmul(q.clone().swap_dims(1, 2)).div_scalar((d as f64).sqrt());
        // A token's prior mass w_n enters as + ln w_n: alpha = w exp(s) / sum w exp(s).
        let scores = match log_prior {
            Some(p) => scores + p.unsqueeze_dim::<3>(2).expand([b, n, self.n_queries]),
            None => scores,
        };
        let alpha = masked_softmax_tokens(scores, mask);
        Ok((z, q, alpha))
    }

    /// The assignment weights alpha[n, s] = softmax_n(z_n . q_s / sqrt(D)) that
    /// [`residuals`](Self::residuals) and [`forward`](Self::forward) use (padding tokens
    /// get weight 0).
    /// tokens: [B, N, C], mask: [B, N] (1 real, 0 padding), q_bias: [B, S, D] -> [B, N, S]
    pub fn attention(
        &self,
        tokens: Tensor<3>,
        mask: Option<Tensor<2>>,
        q_bias: Option<Tensor<3>>,
    ) -> Result<Tensor<3>> {
        Ok(self.assign(tokens, mask, q_bias, None)?.2)
    }

    /// [`attention`](Self::attention) with a log prior mass per token added to the scores
    /// (alpha[n, s] = w_n exp(score) / sum_m w_m exp(score), `log_prior` = ln w; the
    /// ground side's per-sensor balance, `head.modality_balance`).
    /// tokens: [B, N, C], mask: [B, N], q_bias: [B, S, D], log_prior: [B, N] -> [B, N, S]
    pub fn attention_with_prior(
        &self,
        tokens: Tensor<3>,
        mask: Option<Tensor<2>>,
        q_bias: Option<Tensor<3>>,
        log_prior: Option<Tensor<2>>,
    ) -> Result<Tensor<3>> {
        Ok(self.assign(tokens, mask, q_bias, log_prior)?.2)
    }

    /// The per-query residuals before the output projection.
    /// tokens: [B, N, C], mask: [B, N] (1 real, 0 padding), q_bias: [B, S, D] -> [B, S, D]
    pub fn residuals(
        &self,
        tokens: Tensor<3>,
        mask: Option<Tensor<2>>,
        q_bias: Option<Tensor<3>>,
    ) -> Result<Tensor<3>> {
        self.residuals_with_prior(tokens, mask, q_bias, None)
    }

    /// [`residuals`](Self::residuals) with a log prior mass per token (see
    /// [`attention_with_prior`](Self::attention_with_prior)).
    /// tokens: [B, N, C], mask: [B, N], q_bias: [B, S, D], log_prior: [B, N] -> [B, S, D]
    pub fn residuals_with_prior(
        &self,
        tokens: Tensor<3>,
        mask: Option<Tensor<2>>,
        q_bias: Option<Tensor<3>>,
        log_prior: Option<Tensor<2>>,
    ) -> Result<Tensor<3>> {
        let (z, q, alpha) = self.assign(tokens, mask, q_bias, log_prior)?;
        // sum_n alpha[n, s] (z_n - q_s) = alpha^T z - (sum_n alpha[n, s]) q_s
        let weight = alpha.clone().sum_dim(1).swap_dims(1, 2); // [B, S, 1]
        let residual = alpha.swap_dims(1, 2).matmul(z) - q * weight;
        Ok(residual)
    }

    /// tokens: [B, N, C], mask: [B, N], q_bias: [B, S, D] -> descriptor [B, out], L2-normalised
    pub fn forward(&self, tokens: Tensor<3>, mask: Option<Tensor<2>>, q_bias: Option<Tensor<3>>) -> Result<Tensor<2>> {
        self.forward_with_prior(tokens, mask, q_bias, None)
    }

    /// [`forward`](Self::forward) with a log prior mass per token (see
    /// [`attention_with_prior`](Self::attention_with_prior)).
    /// tokens: [B, N, C], mask: [B, N], q_bias: [B, S, D], log_prior: [B, N]
    /// -> descriptor [B, out], L2-normalised
    pub fn forward_with_prior(
        &self,
        tokens: Tensor<3>,
        mask: Option<Tensor<2>>,
        q_bias: Option<Tensor<3>>,
        log_prior: Option<Tensor<2>>,
    ) -> Result<Tensor<2>> {
        let v = self.residuals_with_prior(tokens, mask, q_bias, log_prior)?;
        let v = if self.intra_norm { l2_normalize(v) } else { v };
        let [b, s, d] = v.dims();
        let flat = self.dropout.forward(v).reshape([b, s * d]);
        Ok(l2_normalize(self.out_proj.forward(flat)))
    }
}
