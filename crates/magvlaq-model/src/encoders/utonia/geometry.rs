//! A batch of clouds ready for Utonia: the input features and, for every stage, the
//! geometry the blocks share (voxels, coordinates, serialisations, patch layouts, neighbour
//! lists, the pooling clusters). Geometry depends only on the voxels, so it is computed
//! once, before the forward pass, and holds no gradient.

use burn::tensor::{Device, Int, Tensor, TensorData};
use magvlaq_data::lidar::UtoniaInput;

use super::clusters::Clusters;
use super::config::{CurveOrder, UtoniaConfig};
use super::neighbours::{NeighbourMap, CENTRE};
use super::patches::{PatchGroup, PatchLayout};
use super::serialize::{depth_for, encode, Curve, Serialized};
use crate::error::{ModelError, Result};

/// An index vector as an Int tensor.
pub fn index_tensor(v: &[usize], device: &Device) -> Tensor<1, Int> {
    let data: Vec<i64> = v.iter().map(|&i| i as i64).collect();
    Tensor::from_data(TensorData::new(data, [v.len()]), device)
}

/// A patch layout on the device.
#[derive(Debug, Clone)]
pub struct LayoutTensors {
    /// `[P]` point of each padded slot.
    pub gather: Tensor<1, Int>,
    /// `[N]` slot of each point.
    pub scatter: Tensor<1, Int>,
    /// Equal-size patch groups covering the slots in order.
    pub groups: Vec<PatchGroup>,
}

/// One non-centre kernel offset on the device.
#[derive(Debug, Clone)]
pub struct OffsetTensors {
    /// Flat kernel offset.
    pub k: usize,
    /// Input rows.
    pub input: Tensor<1, Int>,
    /// Output rows.
    pub output: Tensor<1, Int>,
}

/// The geometry of one stage.
#[derive(Debug, Clone)]
pub struct StageGeometry {
    /// `[N]` voxel coordinates (cloud-contiguous).
    pub grid: Vec<[u32; 3]>,
    /// `[N]` continuous scaled coordinates (pooled stages: mean child coordinate).
    pub coord: Vec<[f32; 3]>,
    /// Cumulative ends of the clouds (Pointcept's `offset`).
    pub offsets: Vec<usize>,
    /// Serialisation depth.
    pub depth: u32,
    /// Curve of each order slot (block i uses slot `i % len`), after any shuffle.
    pub curves: Vec<Curve>,
    /// Serialisation of each order slot.
    pub serialized: Vec<Serialized>,
    /// Patch layout of each order slot.
    pub layouts: Vec<PatchLayout>,
    /// Submanifold neighbour lists (shared by the stage's blocks).
    pub neighbours: NeighbourMap,
    /// How this stage was pooled from the previous one (None for stage 0).
    pub pooled_from: Option<Clusters>,
    /// `[N, 3]` coordinates on the device.
    pub coord_tensor: Tensor<2>,
    /// Layouts on the device, one per order slot.
    pub layout_tensors: Vec<LayoutTensors>,
    /// Non-empty non-centre offsets on the device.
    pub offset_tensors: Vec<OffsetTensors>,
}

fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The curve of each order slot of stage `stage`.
pub fn stage_curves(config: &UtoniaConfig, stage: usize) -> Vec<Curve> {
    let mut curves = config.orders.clone();
    if let CurveOrder::Shuffled { seed } = config.curve_order {
        let mut state = seed ^ (stage as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93);
        for i in (1..curves.len()).rev() {
            let j = (splitmix(&mut state) % (i as u64 + 1)) as usize;
            curves.swap(i, j);
        }
    }
    curves
}

impl StageGeometry {
    /// The geometry of voxels `grid` with coordinates `coord`.
    pub fn new(
        grid: Vec<[u32; 3]>,
        coord: Vec<[f32; 3]>,
        offsets: Vec<usize>,
        stage: usize,
        pooled_from: Option<Clusters>,
        config: &UtoniaConfig,
        device: &Device,
    ) -> Result<Self> {
        let max = grid.iter().flat_map(|g| g.iter().copied()).max().unwrap_or(0);
        let depth = depth_for(max);
        let curves = stage_curves(config, stage);
        let mut serialized = Vec::with_capacity(curves.len());
        let mut layouts = Vec::with_capacity(curves.len());
        for &curve in &curves {
            let s = Serialized::from_codes(&encode(curve, &grid, &offsets, depth)?);
            layouts.push(PatchLayout::new(&s.order, &offsets, config.patch_size[stage], config.patch_rule));
            serialized.push(s);
        }
        let neighbours = NeighbourMap::build(&grid, &offsets)?;
        let flat: Vec<f32> = coord.iter().flatten().copied().collect();
        let coord_tensor = Tensor::from_data(TensorData::new(flat, [coord.len(), 3]), device);
        let layout_tensors = layouts
            .iter()
            .map(|l| LayoutTensors {
                gather: index_tensor(&l.gather, device),
                scatter: index_tensor(&l.scatter, device),
                groups: l.groups.clone(),
            })
            .collect();
        let offset_tensors = neighbours
            .offsets
            .iter()
            .enumerate()
            .filter(|(k, o)| *k != CENTRE && !o.input.is_empty())
            .map(|(k, o)| OffsetTensors {
                k,
                input: index_tensor(&o.input, device),
                output: index_tensor(&o.output, device),
            })
            .collect();
        Ok(Self {
            grid,
            coord,
            offsets,
            depth,
            curves,
            serialized,
            layouts,
            neighbours,
            pooled_from,
            coord_tensor,
            layout_tensors,
            offset_tensors,
        })
    }

    /// Active voxels N.
    pub fn len(&self) -> usize {
        self.grid.len()
    }

    /// Whether the stage has no voxels.
    pub fn is_empty(&self) -> bool {
        self.grid.is_empty()
    }

    /// The next stage: voxels merged by `grid // stride`, coordinates averaged.
    pub fn pool(&self, stage: usize, config: &UtoniaConfig, device: &Device) -> Result<Self> {
        let stride = config.pool_stride as u32;
        let clusters = Clusters::build(&self.grid, &self.offsets, stride);
        let coord = clusters.mean(&self.coord);
        let grid = clusters.grid.clone();
        let offsets = clusters.offsets.clone();
        Self::new(grid, coord, offsets, stage, Some(clusters), config, device)
    }
}

/// Clouds batched for the encoder.
#[derive(Debug, Clone)]
pub struct UtoniaBatch {
    /// `[N, 9]` input features of all clouds, cloud after cloud.
    pub feat: Tensor<2>,
    /// Geometry of stages `0..stages`.
    pub stages: Vec<StageGeometry>,
}

impl UtoniaBatch {
    /// Batches `inputs` (each non-empty, voxels unique, grid coordinates in `0..65536`) and
    /// computes the geometry of the first `stages` stages of `config`.
    pub fn new(inputs: &[UtoniaInput], config: &UtoniaConfig, stages: usize, device: &Device) -> Result<Self> {
        config.validate()?;
        if inputs.is_empty() {
            return Err(ModelError::Input("an empty batch of clouds".into()));
        }
        if stages == 0 || stages > config.stages() {
            return Err(ModelError::Input(format!("{stages} stages requested of {}", config.stages())));
        }
        let total: usize = inputs.iter().map(UtoniaInput::len).sum();
        let (mut grid, mut coord, mut feat) = (Vec::with_capacity(total), Vec::with_capacity(total), Vec::new());
        let mut offsets = Vec::with_capacity(inputs.len());
        feat.reserve(total * config.in_channels);
        for (b, x) in inputs.iter().enumerate() {
            if x.is_empty() || x.grid.len() != x.len() || x.feat.len() != x.len() {
                return Err(ModelError::Input(format!(
                    "cloud {b}: {} coords, {} voxels, {} feature rows (need equal and non-zero)",
                    x.coord.len(),
                    x.grid.len(),
                    x.feat.len()
                )));
            }
            for g in &x.grid {
                if g.iter().any(|&v| v < 0) {
                    return Err(ModelError::Input(format!("cloud {b}: negative voxel {g:?}")));
                }
                grid.push(g.map(|v| v as u32));
            }
            coord.extend_from_slice(&x.coord);
            for f in &x.feat {
                feat.extend_from_slice(&f[..]);
            }
            offsets.push(grid.len());
        }
        if config.in_channels != inputs[0].feat[0].len() {
            return Err(ModelError::shape(config.in_channels, inputs[0].feat[0].len()));
        }
        let feat = Tensor::from_data(TensorData::new(feat, [total, config.in_channels]), device);
        let mut geo = vec![StageGeometry::new(grid, coord, offsets, 0, None, config, device)?];
        for s in 1..stages {
            let next = geo[s - 1].pool(s, config, device)?;
            geo.push(next);
        }
        Ok(Self { feat, stages: geo })
    }

    /// Number of clouds.
    pub fn clouds(&self) -> usize {
        self.stages[0].offsets.len()
    }
}
