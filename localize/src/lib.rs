//! Localisation, the `eval` job: per-scene model-free 6D pose estimation. [`scene`] is the `eval` job (detections
//! → [`coarse`] pose (Agent A) → route → [`refine`] (Agent B) → the scene's BOP CSV);
//! its RANSAC PnP solver is the `x0-pnp` crate.

#![forbid(unsafe_code)]

pub mod coarse;
pub mod compare;
pub mod icp;
pub mod recentre;
pub mod refine;
pub mod relight;
pub mod scene;
pub mod shape;
pub mod symmetry;
pub mod temporal;

#[cfg(test)]
pub(crate) mod testutil;
