//! The work x0 does: BOP formats ([`bop`]), synthetic BOP datasets ([`synth`]), the CPU
//! rasterizer they and the metrics use ([`render`]), and the small geometry and randomness
//! helpers ([`geom`], [`rng`]). Onboarding, evaluation and metrics land here in later issues.

pub mod bop;
pub mod eval;
pub mod exec;
pub mod fsutil;
pub mod geom;
pub mod metrics;
pub mod onboard;
pub mod render;
pub mod rng;
pub mod synth;
