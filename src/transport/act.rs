//! The one Act path every transport takes: decode the wire request (timed, a refusal
//! counted), run it on the engine within the call's deadline, record the outcome. The
//! transports differ only in how they parse their request and write their reply.

use std::time::{Duration, Instant};

use super::AppState;
use crate::engine::{ActRequest, ActResponse, EngineError};
use crate::metrics::Transport;

/// A served Act with what a transport needs to write its reply.
pub(crate) struct Served<T> {
    pub response: ActResponse,
    /// The transport's parsing time (a stage of its own in the timings).
    pub decode: Duration,
    /// When the request arrived, for replies that report the whole time in the server.
    pub received: Instant,
    /// What the parser returned beside the request (e.g. openpi's action dimension).
    pub extra: T,
}

/// Runs one Act: `parse` turns the transport's message into a request (its time is the
/// `decode` stage; an error is counted as a refusal), the engine serves it for `session`
/// (a new one when None), bounded by `deadline`, and the metrics record the result.
pub(crate) async fn serve_act<T>(
    app: &AppState,
    transport: Transport,
    session: Option<&str>,
    deadline: Option<Instant>,
    parse: impl FnOnce() -> Result<(ActRequest, T), EngineError>,
) -> Result<Served<T>, EngineError> {
    let received = Instant::now();
    let (request, extra) = parse().inspect_err(|e| app.metrics.record_rejected(transport, e))?;
    let decode = received.elapsed();
    let act = app.engine.act(session, request, deadline);
    let result = match deadline {
        // The engine drops a request whose deadline passes in the queue; this bounds the
        // model time too, so the caller hears back by its deadline.
        Some(d) => tokio::time::timeout_at(d.into(), act)
            .await
            .unwrap_or(Err(EngineError::DeadlineExceeded)),
        None => act.await,
    };
    app.metrics.record_act(transport, decode, &result);
    Ok(Served {
        response: result?,
        decode,
        received,
        extra,
    })
}

impl<T> Served<T> {
    /// Milliseconds since the request arrived (openpi's `infer_ms`).
    pub fn elapsed_ms(&self) -> f64 {
        super::ms(self.received.elapsed())
    }
}
