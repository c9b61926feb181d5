//! The boundary between the engine and the model, so sessions, queueing and eviction are
//! testable without a model and the model without a server.

use std::any::Any;

use crate::model::config::camera_answers_to;
use crate::model::{
    BatchItem, InferOptions, InferOutput, ModelError, ModelMetadata, Observation, Policy,
    ReuseState,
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

/// One request of a batch handed to [`Backend::infer_batch`].
pub struct BackendItem<'a, 'o> {
    pub state: &'a mut dyn SessionState,
    pub obs: &'a Observation<'o>,
    pub opts: &'a InferOptions,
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
    /// One Act for each of several sessions (each item's state its own session's), as
    /// one pass where the backend can: each result is the one `infer` gives that item.
    /// The default runs them one after another.
    fn infer_batch(
        &self,
        items: &mut [BackendItem<'_, '_>],
    ) -> Vec<crate::model::Result<InferOutput>> {
        items
            .iter_mut()
            .map(|it| self.infer(&mut *it.state, it.obs, it.opts))
            .collect()
    }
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
    fn infer_batch(
        &self,
        items: &mut [BackendItem<'_, '_>],
    ) -> Vec<crate::model::Result<InferOutput>> {
        let n = items.len();
        let mut batch: Vec<BatchItem> = Vec::with_capacity(n);
        for BackendItem { state, obs, opts } in items.iter_mut() {
            let Some(session) = (&mut **state as &mut dyn Any).downcast_mut::<ReuseState>() else {
                let wrong =
                    || ModelError::Config("a session state this policy did not make".into());
                return (0..n).map(|_| Err(wrong())).collect();
            };
            batch.push(BatchItem { session, obs, opts });
        }
        Policy::infer_batch(self, &mut batch)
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
