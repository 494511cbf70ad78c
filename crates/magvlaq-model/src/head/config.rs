//! Configuration of the MAG-VLAQ head: projectors, fusion, aggregation.

use serde::{Deserialize, Serialize};

use crate::aggregate::{BoqConfig, DeltaQConfig, GemConfig, VlaqConfig};
use crate::error::{ModelError, Result};
use crate::fusion::OdeFusionConfig;

/// Most octaves of LiDAR position features (the shortest wavelength is then 1/2^15 of
/// the longest: finer than any voxel).
const MAX_POSITION_OCTAVES: usize = 16;

/// Which aggregator turns tokens into descriptors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum AggregatorKind {
    /// GeM pooling + Linear (the pooling baseline).
    Gem,
    /// Bag-of-Queries (the BoQ baseline).
    Boq,
    /// VLAQ with the shared, static queries on both sides.
    Vlaq,
    /// VLAQ whose ground-side queries are shifted by DeltaQ of the ODE-fused state.
    #[default]
    OdecVlaq,
}

/// The head's hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HeadConfig {
    /// Token width after projection (256).
    pub token_dim: usize,
    /// Width of the ground image tokens (DINOv2 dim: 1024 for L, 384 for S).
    pub image_dim: usize,
    /// Width of the aerial image tokens.
    pub aerial_dim: usize,
    /// Width of the LiDAR features of each selected stage (utonia-base stages 0, 2, 4:
    /// 54, 216, 576).
    pub lidar_dims: Vec<usize>,
    /// Width of each stage's LiDAR projection before its chart (the official code's
    /// `UtoniaFE.projs`, `mm_voxfe_planes` = 64, 128, 256: a Linear from the Utonia width
    /// to the plane, then the chart Linear to `token_dim`; the LiDAR-only head pools the
    /// last stage's projected features). Empty (the default, ours): one Linear per stage
    /// from the Utonia width straight to `token_dim`, and the LiDAR-only head pools the
    /// raw last stage. The two linears compose to one linear map of rank at most the
    /// plane, so the difference is the parameterisation (initialisation, learning rate,
    /// the LiDAR-only head's input), not what the tokens can express.
    pub lidar_planes: Vec<usize>,
    /// Number of aerial map types fused by the aerial branch (1 or 2).
    pub map_types: usize,
    /// One image projector shared by all scales (the reference code) instead of one per
    /// scale (REFERENCE 2: "one per modality, per scale").
    pub share_image_projection: bool,
    /// LayerNorm on the projected tokens before aggregation (the paper; the code has none).
    pub token_norm: bool,
    /// Per-sensor balance of the ground side's VLAQ softmax (ours, not the reference):
    /// each token's score is offset by -ln N_m, N_m the real token count of its sensor in
    /// the sample, so that at equal scores the camera and the LiDAR get half the mass
    /// each. The reference puts all ground tokens into one softmax, where the sensor with
    /// more tokens takes the mass by count (demo: 64 image against ~1,100 LiDAR tokens,
    /// 3% on the camera). With one sensor present the offset is a constant and changes
    /// nothing. VLAQ and GeM (whose mean of x^p is weighted the same way) only.
    pub modality_balance: bool,
    /// Standardise every encoder feature per channel before its projector, with the
    /// mean and std of training tokens measured before the first step and then fixed
    /// (ours, not the reference, which projects raw tokens; see [`crate::head::InputNorm`]
    /// for why). Off: the head has no statistics tensors.
    pub standardise_inputs: bool,
    /// Octaves of Fourier features of each LiDAR token's east/north offset from the
    /// sensor appended to its (standardised) features before the projector (ours, not
    /// the reference; 0 = off, the reference). See [`crate::head::positions`].
    pub lidar_position_octaves: usize,
    /// Longest wavelength of those features (m); octave k has `longest / 2^k`.
    pub lidar_position_wavelength_m: f64,
    /// The ground aggregator reads the tokens of every scale (each projected by its own
    /// projector), not only the last (ours; off = the reference). With
    /// `modality_balance` each scale of each sensor is one token set of equal prior mass.
    pub ground_all_scales: bool,
    /// The aerial aggregator reads the tokens of every scale (`aerial.out_blocks`, each
    /// scale and map type projected by its own projector), not only the last (ours; off
    /// = the reference).
    pub aerial_all_scales: bool,
    pub aggregator: AggregatorKind,
    pub descriptor_dim: usize,
    pub vlaq: VlaqConfig,
    pub deltaq: DeltaQConfig,
    pub fusion: OdeFusionConfig,
    pub gem_p: f64,
    /// GeM heads (the pooling aggregator and the image- / LiDAR-only heads of the
    /// consistency loss) project with the official two-layer MLP (Linear-LN-ReLU-Linear)
    /// instead of one Linear (off: ours).
    pub gem_mlp: bool,
    pub boq: BoqConfig,
    /// Seed of every initialiser of the head.
    pub seed: u64,
}

impl Default for HeadConfig {
    fn default() -> Self {
        Self {
            token_dim: 256,
            image_dim: 1024,
            aerial_dim: 1024,
            lidar_dims: vec![54, 216, 576],
            lidar_planes: Vec::new(),
            map_types: 1,
            share_image_projection: false,
            token_norm: true,
            modality_balance: false,
            standardise_inputs: false,
            lidar_position_octaves: 0,
            lidar_position_wavelength_m: crate::head::positions::DEFAULT_LONGEST_WAVELENGTH_M,
            ground_all_scales: false,
            aerial_all_scales: false,
            aggregator: AggregatorKind::OdecVlaq,
            descriptor_dim: 512,
            vlaq: VlaqConfig::default(),
            deltaq: DeltaQConfig::default(),
            fusion: OdeFusionConfig::default(),
            gem_p: 3.0,
            gem_mlp: false,
            boq: BoqConfig::default(),
            seed: 0,
        }
    }
}

impl HeadConfig {
    /// Width of stage `i`'s LiDAR projector input: its features plus the position
    /// channels.
    pub fn lidar_input_dim(&self, i: usize) -> usize {
        self.lidar_dims[i] + crate::head::positions::CHANNELS_PER_OCTAVE * self.lidar_position_octaves
    }

    /// Width of stage `i`'s chart input: its plane with `lidar_planes`, else
    /// [`lidar_input_dim`](Self::lidar_input_dim).
    pub fn lidar_chart_dim(&self, i: usize) -> usize {
        match self.lidar_planes.get(i) {
            Some(&p) => p,
            None => self.lidar_input_dim(i),
        }
    }

    /// Width of the LiDAR-only head's input: the last plane with `lidar_planes`, else the
    /// last stage's raw width.
    pub fn lidar_only_dim(&self) -> usize {
        match self.lidar_planes.last() {
            Some(&p) => p,
            None => *self.lidar_dims.last().unwrap_or(&self.token_dim),
        }
    }

    /// Number of scales (LiDAR stages = image blocks).
    pub fn scales(&self) -> usize {
        self.lidar_dims.len()
    }

    /// Scales the aerial side reads per map type: all of them with
    /// `aerial_all_scales`, else the last one.
    pub fn aerial_scales(&self) -> usize {
        if self.aerial_all_scales {
            self.scales()
        } else {
            1
        }
    }

    /// Checks the pieces agree with each other.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(ModelError::Config(m));
        if self.token_dim == 0 || self.image_dim == 0 || self.aerial_dim == 0 || self.descriptor_dim == 0 {
            return bad(format!("head widths must be positive: {self:?}"));
        }
        if self.modality_balance && self.aggregator == AggregatorKind::Boq {
            return bad("modality_balance weighs the VLAQ softmax or the GeM mean; BoQ's attention has no \
                 per-token prior (set it false)"
                .into());
        }
        if self.lidar_dims.is_empty() || self.lidar_dims.contains(&0) {
            return bad(format!("lidar_dims must list positive stage widths, got {:?}", self.lidar_dims));
        }
        if !self.lidar_planes.is_empty()
            && (self.lidar_planes.len() != self.lidar_dims.len() || self.lidar_planes.contains(&0))
        {
            return bad(format!(
                "lidar_planes must be empty or list one positive width per LiDAR stage (head.lidar_dims lists {}), \
                 got {:?}",
                self.lidar_dims.len(),
                self.lidar_planes
            ));
        }
        if self.lidar_position_octaves > MAX_POSITION_OCTAVES {
            return bad(format!(
                "lidar_position_octaves must be at most {MAX_POSITION_OCTAVES}, got {}",
                self.lidar_position_octaves
            ));
        }
        if !(self.lidar_position_wavelength_m.is_finite() && self.lidar_position_wavelength_m > 0.0) {
            return bad(format!(
                "lidar_position_wavelength_m must be a positive length, got {}",
                self.lidar_position_wavelength_m
            ));
        }
        if self.map_types == 0 {
            return bad("map_types must be >= 1".into());
        }
        if self.vlaq.token_dim != self.token_dim || self.vlaq.out_dim != self.descriptor_dim {
            return bad(format!(
                "vlaq.token_dim {} / out_dim {} must equal token_dim {} / descriptor_dim {}",
                self.vlaq.token_dim, self.vlaq.out_dim, self.token_dim, self.descriptor_dim
            ));
        }
        if self.aggregator == AggregatorKind::Boq
            && (self.boq.token_dim != self.token_dim || self.boq.dim * self.boq.row_dim != self.descriptor_dim)
        {
            return bad(format!(
                "boq.token_dim must equal token_dim and boq.dim * boq.row_dim the descriptor_dim {}",
                self.descriptor_dim
            ));
        }
        if self.deltaq.state_dim != self.token_dim || self.fusion.dim != self.token_dim {
            return bad("deltaq.state_dim and fusion.dim must equal token_dim".into());
        }
        Ok(())
    }

    /// The fusion config this head uses: per-scale summaries are already projected to
    /// token_dim, so h_l is the identity (REFERENCE 2.1: "identity where already 256").
    pub fn fusion_config(&self) -> OdeFusionConfig {
        OdeFusionConfig {
            dim: self.token_dim,
            image_dims: vec![self.token_dim; self.scales()],
            lidar_dims: vec![self.token_dim; self.scales()],
            ..self.fusion.clone()
        }
    }

    /// The GeM config of the pooling baseline.
    pub fn gem_config(&self) -> GemConfig {
        GemConfig { token_dim: self.token_dim, out_dim: self.descriptor_dim, p: self.gem_p, mlp: self.gem_mlp }
    }
}
