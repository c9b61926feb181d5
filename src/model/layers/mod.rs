//! The network's forward code: the SigLIP vision tower, the Gemma stacks (prefix LLM and
//! action expert) and the expert's action / time / state projections. Each is built from
//! the tensors [`tensors`] declares (every checkpoint name written there once), computed
//! with [`crate::model::kernels`].

pub mod expert;
pub mod gemma;
pub mod tensors;
pub mod vit;
pub mod vit_cache;
