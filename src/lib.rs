//! DRAMA planning service: NAVSIM's end-to-end planners (DRAMA, TransFuser and baselines) served over gRPC and
//! REST, with NAVSIM's PDM Score.
//!
//! Folders follow the request path: [`api`] turns untrusted wire messages into validated [`scene`] types,
//! [`planner`] holds the planners behind one trait, [`serve`] runs the queue, the batcher, the worker pools
//! and both servers, and [`config`] is the one typed configuration passed down from the command line.

pub mod api;
pub mod cli;
pub mod config;
pub mod features;
pub mod kernels;
pub mod malloc;
pub mod model;
pub mod pdm;
pub mod planner;
pub mod prng;
pub mod render;
pub mod scene;
pub mod serve;
pub mod synth;
pub mod telemetry;
pub mod train;
