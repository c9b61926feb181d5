//! The network's forward code: the SigLIP vision tower, the Gemma stacks (prefix LLM and
//! action expert) and the expert's action / time / state projections. Built from
//! [`crate::model::weights`], computed with [`crate::model::kernels`].

pub mod expert;
pub mod gemma;
pub mod vit;
pub mod vit_cache;
