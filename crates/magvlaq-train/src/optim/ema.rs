//! An exponential moving average of the trained weights (Polyak & Juditsky 1992; the
//! "EMA model" of many detection and self-supervised recipes): after every optimiser step
//! `avg <- d * avg + (1 - d) * p` for each parameter the optimiser updates, starting from
//! the parameter's value after its first update. Validation, the best checkpoint and the
//! test use the averaged weights; training goes on with the live ones. Not in the
//! reference (`train.ema_decay = 0` turns it off).
//!
//! Saved beside the optimiser state as a safetensors file, one f32 tensor per path and
//! the decay and update count in the metadata, so a resumed run continues the same
//! average.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};
use magvlaq_io::FileError;
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};

use super::adam::AutodiffContext;
use super::state::{current_paths, read_f32_file, StateTensor};
use crate::error::{Result, TrainError};
use magvlaq_model::params::PathStack;

/// Safetensors metadata key of the description.
const META_KEY: &str = "magvlaq.ema";
/// Version of the saved layout.
pub const EMA_FORMAT: u32 = 1;

/// The running average of the trained parameters, keyed by module path.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightEma {
    decay: f64,
    updates: u64,
    avg: BTreeMap<String, StateTensor>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MetaRepr {
    format: u32,
    #[serde(with = "super::exact_f64")]
    decay: f64,
    updates: u64,
}

/// Folds a module's current values into the average (paths the filter accepts).
struct Folder<'a, F: Fn(&str) -> bool> {
    stack: PathStack,
    ema: &'a mut WeightEma,
    trained: F,
    error: Option<TrainError>,
}

impl<F: Fn(&str) -> bool> ModuleVisitor for Folder<'_, F> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.stack.enter(name);
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.stack.exit();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let path = self.stack.path();
        if self.error.is_some() || !(self.trained)(&path) {
            return;
        }
        let t = param.val();
        let shape = t.dims().to_vec();
        let data = match t.inner().try_into_vec_as::<f32>() {
            Ok(v) => v,
            Err(e) => {
                self.error = Some(TrainError::Invalid(format!("cannot read {path} for the weight average: {e:?}")));
                return;
            }
        };
        let d = self.ema.decay as f32;
        match self.ema.avg.get_mut(&path) {
            Some(a) if a.shape == shape => {
                a.data.iter_mut().zip(&data).for_each(|(m, p)| *m = d * *m + (1.0 - d) * p);
            }
            Some(a) => {
                self.error = Some(TrainError::Invalid(format!(
                    "weight average of {path}: shape {:?}, the parameter is {shape:?}",
                    a.shape
                )));
            }
            None => {
                self.ema.avg.insert(path, StateTensor { shape, data });
            }
        }
    }
}

/// Replaces the averaged parameters' values.
struct Applier<'a> {
    stack: PathStack,
    avg: &'a BTreeMap<String, StateTensor>,
    error: Option<TrainError>,
}

impl ModuleMapper for Applier<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.stack.enter(name);
    }
    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.stack.exit();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let path = self.stack.path();
        let (id, tensor, mapper) = param.consume();
        let Some(a) = self.avg.get(&path) else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        if a.shape != tensor.dims().to_vec() {
            self.error = Some(TrainError::Invalid(format!(
                "weight average of {path}: shape {:?}, the parameter is {:?}",
                a.shape,
                tensor.dims()
            )));
            return Param::from_mapped_value(id, tensor, mapper);
        }
        let context = AutodiffContext::capture(&tensor);
        let dtype = tensor.dtype();
        let device = tensor.clone().inner().device();
        match TensorData::new(a.data.clone(), a.shape.clone()).try_cast(dtype) {
            Ok(data) => {
                let t = context.restore(Tensor::<D>::from_data(data, &device), id);
                Param::from_mapped_value(id, t, mapper)
            }
            Err(e) => {
                self.error = Some(TrainError::Invalid(format!("cannot store the average of {path}: {e:?}")));
                Param::from_mapped_value(id, tensor, mapper)
            }
        }
    }
}

impl WeightEma {
    /// An empty average with decay `d` in (0, 1).
    pub fn new(decay: f64) -> Result<Self> {
        if !(decay > 0.0 && decay < 1.0) {
            return Err(TrainError::Config(format!("the weight average's decay {decay} must be in (0, 1)")));
        }
        Ok(Self { decay, updates: 0, avg: BTreeMap::new() })
    }

    pub fn decay(&self) -> f64 {
        self.decay
    }

    /// Folds done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Paths averaged so far.
    pub fn paths(&self) -> impl Iterator<Item = &str> {
        self.avg.keys().map(String::as_str)
    }

    /// Folds the current values of `module`'s parameters whose path `trained` accepts
    /// (the ones the optimiser updates; a path seen for the first time starts the average
    /// at its current value).
    pub fn update<M: Module>(&mut self, module: &M, trained: impl Fn(&str) -> bool) -> Result<()> {
        let mut folder = Folder { stack: PathStack::default(), ema: self, trained, error: None };
        module.visit(&mut folder);
        if let Some(e) = folder.error {
            return Err(e);
        }
        self.updates += 1;
        Ok(())
    }

    /// `module` with the averaged values in place of its own (the other parameters and
    /// each parameter's autodiff state are kept).
    pub fn apply<M: Module>(&self, module: M) -> Result<M> {
        let mut applier = Applier { stack: PathStack::default(), avg: &self.avg, error: None };
        let module = module.map(&mut applier);
        match applier.error {
            Some(e) => Err(e),
            None => Ok(module),
        }
    }

    /// The average as safetensors bytes (one f32 tensor per path, the decay and the
    /// update count in the metadata).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let meta = MetaRepr { format: EMA_FORMAT, decay: self.decay, updates: self.updates };
        let json = serde_json::to_string(&meta).map_err(|e| TrainError::Invalid(e.to_string()))?;
        let bytes: Vec<(String, Vec<u8>, &[usize])> = self
            .avg
            .iter()
            .map(|(k, a)| (k.clone(), a.data.iter().flat_map(|x| x.to_le_bytes()).collect(), a.shape.as_slice()))
            .collect();
        let mut views = Vec::with_capacity(bytes.len());
        for (k, b, shape) in &bytes {
            let v = TensorView::new(Dtype::F32, shape.to_vec(), b)
                .map_err(|e| TrainError::Invalid(format!("weight average of {k}: {e}")))?;
            views.push((k.clone(), v));
        }
        let metadata: HashMap<String, String> = [(META_KEY.to_string(), json)].into_iter().collect();
        safetensors::serialize(views, Some(metadata)).map_err(|e| TrainError::Invalid(e.to_string()))
    }

    /// Reads [`to_bytes`](Self::to_bytes) output.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let bad = |e: String| TrainError::Invalid(format!("weight average: {e}"));
        let (json, avg) = read_f32_file(bytes, META_KEY, "a weight average").map_err(bad)?;
        let meta: MetaRepr = serde_json::from_str(&json).map_err(|e| bad(e.to_string()))?;
        if meta.format != EMA_FORMAT {
            return Err(bad(format!("format {} (this build reads {EMA_FORMAT})", meta.format)));
        }
        let mut ema = Self::new(meta.decay).map_err(|e| bad(e.to_string()))?;
        ema.updates = meta.updates;
        ema.avg = current_paths(avg, false).map_err(bad)?;
        Ok(ema)
    }

    /// Writes the average atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        magvlaq_data::atomic::write_atomic(path, &self.to_bytes()?)?;
        Ok(())
    }

    /// Reads an average written by [`save`](Self::save); its decay must be `decay`.
    pub fn load(path: &Path, decay: f64) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| FileError::io(path, e))?;
        let ema = Self::from_bytes(&bytes).map_err(|e| FileError::format(path, e.to_string()))?;
        if ema.decay != decay {
            return Err(FileError::format(
                path,
                format!("weight average with decay {}, the run's config says {decay}", ema.decay),
            )
            .into());
        }
        Ok(ema)
    }
}
