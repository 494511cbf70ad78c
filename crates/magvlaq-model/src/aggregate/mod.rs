//! Aggregators: tokens -> one L2-normalised descriptor per sample. One trait-like enum
//! selected by config: GeM pooling, BoQ, VLAQ (static queries) and ODE-conditioned VLAQ (the
//! ground side's queries shifted by DeltaQ of the fused state).

pub mod boq;
pub mod boq_encoder;
pub mod deltaq;
pub mod gem;
pub mod query_init;
pub mod vlaq;

pub use boq::{Boq, BoqConfig};
pub use deltaq::{DeltaQ, DeltaQConfig};
pub use gem::{Gem, GemConfig};
pub use query_init::QueryInit;
pub use vlaq::{Vlaq, VlaqConfig};
