//! Domain types of a planning scene, shared by the API layer, the feature builder, the planners and the scorer.
//!
//! One place for what a scene *is*; the wire format lives in `api`, the checks that need decoding or geometry
//! live with the code that does that work, and all of them report [`FieldViolation`]s.

pub mod context;
pub mod sensors;
pub mod validation;

pub use validation::{FieldViolation, Violations};
