//! The whole MAG-VLAQ model: ground DINOv2 + Utonia + the head on one side, aerial DINOv2
//! + the head's shared queries on the other.
//!
//! Ground: images [B, 3, H, W] (None: camera failed) and B LiDAR clouds (None: LiDAR
//! failed) -> descriptor [B, out]. Aerial: one tile batch per map type -> [B, out].

use std::path::PathBuf;

use burn::module::Module;
use burn::tensor::{Device, Tensor};
use magvlaq_data::lidar::UtoniaInput;

use crate::config::{ImageBranchConfig, ModelConfig};
use crate::encoders::dinov2::{Dinov2, Dinov2Config};
use crate::encoders::utonia::{load_utonia, StageOutput, Utonia, UtoniaConfig, UtoniaEncoder};
use crate::encoders::ImageEncoder;
use crate::error::{ModelError, Result};
use crate::head::{GroundOutput, MagVlaqHead, PointTokens};
use crate::weights::{load_dinov2, read_state_dict};

/// Where named weights live: a resolver maps a config's `weights` entry to a file.
pub type WeightsResolver<'a> = &'a dyn Fn(&str) -> Result<PathBuf>;

/// The model.
#[derive(Module, Debug)]
pub struct MagVlaq {
    pub image: ImageEncoder,
    pub aerial: ImageEncoder,
    pub lidar: UtoniaEncoder,
    pub head: MagVlaqHead,
}

fn image_branch(
    cfg: &ImageBranchConfig,
    resolve: Option<WeightsResolver<'_>>,
    device: &Device,
) -> Result<ImageEncoder> {
    let mut vit = Dinov2::new(&Dinov2Config::preset(cfg.preset, cfg.registers), device)?;
    if let (Some(name), Some(resolve)) = (&cfg.weights, resolve) {
        vit = load_dinov2(vit, read_state_dict(&resolve(name)?)?)?;
    }
    ImageEncoder::new(vit, cfg.adapt.clone(), Some(cfg.out_blocks.clone()), device)
}

/// Utonia stage outputs as head tokens (offsets gain the leading 0).
fn point_tokens(stages: Vec<StageOutput>) -> Result<Vec<PointTokens>> {
    stages
        .into_iter()
        .map(|s| {
            let mut offsets = Vec::with_capacity(s.offsets.len() + 1);
            offsets.push(0);
            offsets.extend(s.offsets.iter().copied());
            PointTokens::new(s.feat, offsets)
        })
        .collect()
}

impl MagVlaq {
    /// Builds the model. With a resolver, every branch whose config names weights loads
    /// them; without one, all weights are random (tests, from-scratch training).
    pub fn new(cfg: &ModelConfig, resolve: Option<WeightsResolver<'_>>, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let image = image_branch(&cfg.image, resolve, device)?;
        let aerial = image_branch(&cfg.aerial, resolve, device)?;
        let mut utonia = Utonia::new(&UtoniaConfig::preset(cfg.lidar.preset), device)?;
        if let (Some(name), Some(resolve)) = (&cfg.lidar.weights, resolve) {
            utonia = load_utonia(utonia, read_state_dict(&resolve(name)?)?)?;
        }
        let lidar = UtoniaEncoder::new(utonia, cfg.lidar.adapt, Some(cfg.lidar.out_stages.clone()))?;
        let head = MagVlaqHead::new(&cfg.head, device)?;
        Ok(Self { image, aerial, lidar, head })
    }

    fn lidar_tokens(&self, clouds: &[UtoniaInput], device: &Device) -> Result<Vec<PointTokens>> {
        if clouds.iter().any(|c| c.is_empty()) {
            return Err(ModelError::Config("a LiDAR cloud is empty after grid sampling".into()));
        }
        point_tokens(self.lidar.tokens(clouds, device)?)
    }

    /// The ground descriptor. images: [B, 3, H, W]; clouds: B Utonia inputs -> [B, out]
    pub fn ground(
        &self,
        images: Option<Tensor<4>>,
        clouds: Option<&[UtoniaInput]>,
        device: &Device,
    ) -> Result<GroundOutput> {
        let img = images.map(|x| self.image.tokens(x)).transpose()?;
        let pts = clouds.map(|c| self.lidar_tokens(c, device)).transpose()?;
        if let (Some(i), Some(c)) = (&img, clouds) {
            if i[0].dims()[0] != c.len() {
                return Err(ModelError::shape(
                    format!("{} clouds for {} images", i[0].dims()[0], i[0].dims()[0]),
                    c.len(),
                ));
            }
        }
        self.head.ground(img.as_deref(), pts.as_deref())
    }

    /// The aerial descriptor. tiles: one [B, 3, H, W] per map type -> [B, out]
    pub fn aerial(&self, tiles: &[Tensor<4>]) -> Result<Tensor<2>> {
        let tokens: Vec<Tensor<3>> = tiles
            .iter()
            .map(|t| self.aerial.tokens(t.clone()).map(|mut v| v.remove(v.len() - 1)))
            .collect::<Result<_>>()?;
        self.head.aerial(&tokens)
    }

    /// Image-only and LiDAR-only ground descriptors (for the distance-consistency loss).
    /// images: [B, 3, H, W] -> [B, out]
    pub fn image_only(&self, images: Tensor<4>) -> Result<Tensor<2>> {
        let mut t = self.image.tokens(images)?;
        let last = t.remove(t.len() - 1);
        Ok(self.head.image_only(last))
    }

    /// clouds: B Utonia inputs -> [B, out]
    pub fn lidar_only(&self, clouds: &[UtoniaInput], device: &Device) -> Result<Tensor<2>> {
        let mut t = self.lidar_tokens(clouds, device)?;
        let last = t.remove(t.len() - 1);
        Ok(self.head.lidar_only(&last))
    }
}
