//! The backward pass: [`rasterize`] → [`project`] → [`reduce`].

pub mod project;
pub mod rasterize;
pub mod reduce;
