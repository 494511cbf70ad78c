//! One module per subcommand.

pub mod demo;
pub mod embed;
pub mod eval;
pub mod inspect;
pub mod synth;
pub mod train;
pub mod weights;
