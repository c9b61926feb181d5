//! The boundary between the engine and the model, so sessions, queueing and eviction are
//! testable without a model and the model without a server.

use crate::model::config::camera_answers_to;
use crate::model::{InferOptions, InferOutput, ModelMetadata, Observation, Policy, ReuseState};

pub trait Backend: Send + Sync + 'static {
    fn infer(
        &self,
        session: &mut ReuseState,
        obs: &Observation,
        opts: &InferOptions,
    ) -> crate::model::Result<InferOutput>;
    fn metadata(&self) -> ModelMetadata;
    /// The model camera slot a client's camera name answers to (None: unknown), so a
    /// transport can refuse an unknown camera before decoding its image.
    fn camera_slot(&self, name: &str) -> Option<usize> {
        let cameras = self.metadata().cameras;
        cameras.iter().position(|c| camera_answers_to(c, name))
    }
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
    fn camera_slot(&self, name: &str) -> Option<usize> {
        Policy::camera_slot(self, name)
    }
}
