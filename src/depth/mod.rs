//! Monocular depth: the model contract (card), the tract runner and the conversion to the
//! relative depth d^C that DAR refines.

mod card;
mod runner;
mod source;

pub use crate::nn::clear_upper_vector_state;
pub use card::{ColourOrder, InputContract, Layout, ModelCard, ModelCardError, OutputContract, OutputKind, Resize};
pub use runner::{fill_input, normalise_relative, upsample_bilinear, DepthModel, DepthModelError, RelativeDepth};
pub use source::{DepthSource, DepthSourceError};
