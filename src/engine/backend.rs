//! The boundary between the engine and the model, so sessions, queueing and eviction are
//! testable without a model and the model without a server.

use std::any::Any;

use crate::model::config::camera_answers_to;
use crate::model::{
    InferOptions, InferOutput, ModelError, ModelMetadata, Observation, Policy, ReuseState,
};

/// What a backend keeps for one session between its Acts (a policy: its reuse caches and
/// the chunk it last returned). The engine holds it, measures it against the byte cap and
/// drops it; what is inside is the backend's alone.
pub trait SessionState: Any + Send {
    /// Bytes held, for the session cache cap.
    fn size_bytes(&self) -> usize;
    /// Lets go of what is held (after an error, or over the cap): the next Act starts cold.
    fn clear(&mut self);
}

pub trait Backend: Send + Sync + 'static {
    /// A new session's state, before its first Act.
    fn new_state(&self) -> Box<dyn SessionState>;
    /// One Act of the session whose state (made by this backend's `new_state`) is `state`.
    fn infer(
        &self,
        state: &mut dyn SessionState,
        obs: &Observation,
        opts: &InferOptions,
    ) -> crate::model::Result<InferOutput>;
    fn metadata(&self) -> ModelMetadata;
    /// The shape a request's initial noise must have: [action_horizon, the model's action
    /// dim] (the padded dim the sampler runs in, which a robot's may be under).
    fn noise_shape(&self) -> [usize; 2];
    /// The model camera slot a client's camera name answers to (None: unknown), so a
    /// transport can refuse an unknown camera before decoding its image.
    fn camera_slot(&self, name: &str) -> Option<usize> {
        let cameras = self.metadata().cameras;
        cameras.iter().position(|c| camera_answers_to(c, name))
    }
}

impl SessionState for ReuseState {
    fn size_bytes(&self) -> usize {
        ReuseState::size_bytes(self)
    }
    fn clear(&mut self) {
        ReuseState::clear(self)
    }
}

impl Backend for Policy {
    fn new_state(&self) -> Box<dyn SessionState> {
        Box::new(ReuseState::new())
    }
    fn infer(
        &self,
        state: &mut dyn SessionState,
        obs: &Observation,
        opts: &InferOptions,
    ) -> crate::model::Result<InferOutput> {
        let state = (state as &mut dyn Any)
            .downcast_mut::<ReuseState>()
            .ok_or_else(|| ModelError::Config("a session state this policy did not make".into()))?;
        Policy::infer(self, state, obs, opts)
    }
    fn metadata(&self) -> ModelMetadata {
        Policy::metadata(self)
    }
    fn noise_shape(&self) -> [usize; 2] {
        Policy::noise_shape(self)
    }
    fn camera_slot(&self, name: &str) -> Option<usize> {
        Policy::camera_slot(self, name)
    }
}
