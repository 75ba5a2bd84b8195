//! Evaluation: per-scene model-free 6D localisation. Built so far: [`pnp`] (the RANSAC PnP
//! solver of the coarse stage).

pub mod pnp;
