//! The boundary between the engine and the model, so sessions, queueing and eviction are
//! testable without a model and the model without a server.

use crate::model::{InferOptions, InferOutput, ModelMetadata, Observation, Policy, ReuseState};

pub trait Backend: Send + Sync + 'static {
    fn infer(
        &self,
        session: &mut ReuseState,
        obs: &Observation,
        opts: &InferOptions,
    ) -> crate::model::Result<InferOutput>;
    fn metadata(&self) -> ModelMetadata;
}

impl Backend for Policy {
    fn infer(
        &self,
        session: &mut ReuseState,
        obs: &Observation,
        opts: &InferOptions,
    ) -> crate::model::Result<InferOutput> {
        Policy::infer(self, session, obs, opts)
    }
    fn metadata(&self) -> ModelMetadata {
        Policy::metadata(self)
    }
}
