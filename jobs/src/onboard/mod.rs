//! Onboarding: 3DGS object models from onboarding images.
//!
//! Built so far: [`gsply`], the standard 3DGS PLY layout.

pub mod gsply;
pub mod hull;
pub mod loss;
