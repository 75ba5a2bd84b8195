//! Small primitives every x0 crate shares: rigid poses and rotation helpers ([`geom`]), the
//! deterministic PRNG ([`rng`]), atomic writes with SHA-256 ([`fsutil`]) and sealed checkpoint
//! files ([`checkpoint`]).

#![forbid(unsafe_code)]

pub mod checkpoint;
pub mod fsutil;
pub mod geom;
pub mod rng;
