//! MAG-VLAQ training and evaluation (REFERENCE.md section 3): the losses (triplet,
//! multi-domain distance consistency, query-shift penalty), the reference's partial
//! mining, Adam with parameter groups, ReduceLROnPlateau, the training loop with run
//! directories and bit-for-bit resume, and Recall@K evaluation.

pub mod config;
pub mod data;
pub mod diagnostics;
pub mod error;
pub mod eval;
pub mod input_stats;
pub mod losses;
pub mod metrics;
pub mod mining;
pub mod optim;
pub mod presets;
pub mod query_init;
pub mod report;
pub mod rng;
pub mod run;
mod sample;
pub mod step;
pub mod trainer;

pub use config::{RunConfig, TrainConfig};
pub use data::{DataSpec, TrainData};
pub use error::{Result, TrainError};
pub use eval::{evaluate, EvalSetting, Evaluation};
pub use run::RunDir;
pub use trainer::{build_model, param_groups, train, Event, Hooks, TrainOutcome};
