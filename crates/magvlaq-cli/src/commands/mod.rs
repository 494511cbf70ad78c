//! One module per subcommand.

pub mod demo;
pub mod demo_baseline;
pub mod embed;
pub mod eval;
pub mod index;
pub mod inspect;
pub mod localize;
pub mod serve;
pub mod synth;
pub mod train;
pub mod weights;
