//! vla-serve: an inference server for Vision-Language-Action robot policies.

pub mod model;
pub mod synthetic;
