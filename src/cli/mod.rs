//! The glue above the core that only the `drama` command needs: synthetic requests, the load generator, the
//! model tools (`drama model info|init|run`) and the benchmarks. Nothing in the core (`scene`, `features`,
//! `model`, `pdm`, `planner`) reaches up into this module or the wire layer.

pub mod bench;
pub mod eval;
pub mod fuzz;
pub mod loadgen;
pub mod model;
pub mod render;
pub mod synth;
pub mod train;
