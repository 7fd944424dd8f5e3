//! Monocular depth: the model contract (card), the tract runner and the conversion to the
//! relative depth d^C that DAR refines.

mod card;
mod runner;
mod source;

pub use card::{ColourOrder, InputContract, Layout, ModelCard, ModelCardError, OutputContract, OutputKind, Resize};
pub use runner::{
    clear_upper_vector_state, normalise_relative, upsample_bilinear, DepthModel, DepthModelError, RelativeDepth,
};
pub use source::{DepthSource, DepthSourceError};
