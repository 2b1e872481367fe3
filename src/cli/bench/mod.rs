//! `drama bench`: figures, not tests. Each benchmark prints one JSON object; the README quotes them with the
//! command that made them.

pub mod features;
pub mod model;
pub mod pdm;
pub mod render;
