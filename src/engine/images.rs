//! The image budget (`EngineConfig::max_queued_image_bytes`): the decoded image bytes of
//! every request admitted, and what a transport holds for the engine before a request
//! exists (LeRobot's observations being received, and the one each robot has parked
//! until it asks for actions), so that no way of sending images escapes the one bound.

use tokio::sync::OwnedSemaphorePermit;

use super::error::EngineError;
use super::request::ActRequest;
use super::runner::{image_units, Engine};

/// Image bytes held from the budget until dropped ([`Engine::hold_image_bytes`]).
#[derive(Debug, Default)]
pub struct ImageHold(Option<OwnedSemaphorePermit>);

impl ImageHold {
    /// The budget units (KiB) held.
    pub fn units(&self) -> usize {
        self.0.as_ref().map_or(0, |p| p.num_permits())
    }
}

impl Engine {
    fn images_busy(&self) -> EngineError {
        EngineError::Overloaded(format!(
            "the images of the requests already waiting or running take the {} decoded \
             bytes they may hold together (--max-queued-image-bytes)",
            self.config.max_queued_image_bytes
        ))
    }

    fn images_too_large(&self, bytes: usize, what: &str) -> EngineError {
        EngineError::Overloaded(format!(
            "{what} {bytes} bytes, more than the {} all waiting requests may hold together \
             (--max-queued-image-bytes)",
            self.config.max_queued_image_bytes
        ))
    }

    /// Grows `hold` to cover `bytes` (it never shrinks), or fails at once when the budget
    /// has no room: for observation bytes a transport keeps before they are a request.
    pub fn hold_image_bytes(&self, hold: &mut ImageHold, bytes: usize) -> Result<(), EngineError> {
        if bytes > self.config.max_queued_image_bytes {
            return Err(self.images_too_large(bytes, "an observation holds"));
        }
        let want = image_units(bytes) as usize;
        let have = hold.units();
        if want <= have {
            return Ok(());
        }
        let more = self
            .image_budget
            .clone()
            .try_acquire_many_owned((want - have) as u32)
            .map_err(|_| self.images_busy())?;
        match &mut hold.0 {
            Some(p) => p.merge(more),
            None => hold.0 = Some(more),
        }
        Ok(())
    }

    /// Takes the request's decoded image bytes from the budget, for as long as the
    /// request is admitted. Waits until `room_until` when given, else fails at once.
    pub(super) async fn hold_images(
        &self,
        req: &ActRequest,
        room_until: Option<std::time::Instant>,
    ) -> Result<OwnedSemaphorePermit, EngineError> {
        let bytes: usize = req.observation.images.iter().map(|i| i.3.len()).sum();
        if bytes > self.config.max_queued_image_bytes {
            return Err(self.images_too_large(bytes, "the request's images decode to"));
        }
        // A request of more units than a semaphore takes at once is past the max already.
        let units = image_units(bytes).min(u32::MAX as u64) as u32;
        let budget = self.image_budget.clone();
        match room_until {
            None => budget
                .try_acquire_many_owned(units)
                .map_err(|_| self.images_busy()),
            Some(until) => tokio::time::timeout_at(until.into(), budget.acquire_many_owned(units))
                .await
                .map_err(|_| self.images_busy())?
                .map_err(|_| EngineError::ShuttingDown),
        }
    }
}
