//! One module per subcommand.

pub mod demo;
pub mod embed;
pub mod inspect;
pub mod synth;
pub mod weights;
