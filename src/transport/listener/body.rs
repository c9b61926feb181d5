//! How a connection receives a request body: the body-read timeout, the connection's
//! body budget, and whether the request waits on the client (see the listener's docs).

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes};
use hyper::body::{Body as _, Frame, Incoming, SizeHint};
use hyper::{header, Response, StatusCode, Version};
use tokio::time::{Instant, Sleep};

use super::conn::{Conn, ConnLimits};
use crate::transport::grpc_codec::FrameScanner;

/// Why a request body was cut short here.
#[derive(Debug, Clone, Copy)]
pub(super) enum BodyFailure {
    /// Not received whole within the body-read timeout.
    Late(Duration),
    /// Would take the connection's bodies being received over this many bytes; whether
    /// it was the only one.
    OverBudget { limit: usize, alone: bool },
    /// Announced (`content-length`) over the limit: refused before any of it is read.
    Announced { len: u64, limit: usize },
}

impl BodyFailure {
    fn message(&self) -> String {
        match *self {
            BodyFailure::Late(t) => format!(
                "request body not received in full within {}s (--body-read-timeout-secs)",
                t.as_secs_f64()
            ),
            BodyFailure::OverBudget { limit, alone: true } => {
                format!("request body over the {limit}-byte limit (--max-request-bytes)")
            }
            BodyFailure::OverBudget { limit, .. } => format!(
                "request bodies being received on this connection together exceed \
                 {limit} bytes (--max-request-bytes): send large requests one at a time"
            ),
            BodyFailure::Announced { len, limit } => format!(
                "request body of {len} bytes is over the {limit}-byte limit \
                 (--max-request-bytes)"
            ),
        }
    }

    fn status(&self) -> tonic::Status {
        match self {
            BodyFailure::Late(_) => tonic::Status::deadline_exceeded(self.message()),
            BodyFailure::OverBudget { .. } | BodyFailure::Announced { .. } => {
                tonic::Status::resource_exhausted(self.message())
            }
        }
    }

    /// The JSON error answer; HTTP/1 closes the connection after it, since the rest of
    /// the body is not read.
    pub(super) fn http_response(&self, version: Version) -> Response<Body> {
        let status = match self {
            BodyFailure::Late(_) => StatusCode::REQUEST_TIMEOUT,
            BodyFailure::OverBudget { .. } | BodyFailure::Announced { .. } => {
                StatusCode::PAYLOAD_TOO_LARGE
            }
        };
        let body = serde_json::json!({ "error": self.message() }).to_string();
        let mut res = Response::builder()
            .status(status)
            .header(header::CONTENT_TYPE, "application/json");
        if version < Version::HTTP_2 {
            res = res.header(header::CONNECTION, "close");
        }
        res.body(Body::from(body)).expect("a valid response")
    }
}

/// How long an HTTP/1 connection whose request body is refused unread goes on reading it,
/// unbuffered, once the refusal is sent, before it closes. Closing with the client's
/// bytes unread would reset the connection, and a client still sending (one that did not
/// ask `expect: 100-continue`) would see a broken pipe instead of the answer.
const LINGER: Duration = Duration::from_secs(2);

/// Reads `body` and drops what arrives, in the background, for up to [`LINGER`]: for a
/// request answered without its body (see [`LINGER`]).
pub(crate) fn linger<B>(mut body: B)
where
    B: hyper::body::Body + Unpin + Send + 'static,
    B::Data: Send,
{
    tokio::spawn(async move {
        let _ = tokio::time::timeout(LINGER, async {
            while let Some(Ok(_)) =
                std::future::poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await
            {}
        })
        .await;
    });
}

/// The `content-length` of `req` when it is over `limit`.
pub(super) fn announced_over(req: &hyper::Request<Incoming>, limit: usize) -> Option<u64> {
    req.headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok())
        .filter(|&n| n > limit as u64)
}

/// The refusal of a request that announced `len` body bytes, over `limit`: answered at
/// once, before any of the body is read. An HTTP/1 client that did not wait for
/// `100 continue` may be sending it already, so its bytes are read and dropped for up to
/// [`LINGER`] (none are kept) while the answer goes out; the connection closes after.
/// HTTP/2 resets the stream alone.
pub(super) fn refuse_announced(
    req: hyper::Request<Incoming>,
    len: u64,
    limit: usize,
) -> Response<Body> {
    let version = req.version();
    let continues = req
        .headers()
        .get(header::EXPECT)
        .is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"100-continue"));
    if version < Version::HTTP_2 && !continues {
        linger(req.into_body());
    }
    BodyFailure::Announced { len, limit }.http_response(version)
}

/// A request body as the connection receives it: counted as waiting on the client while
/// it (or a gRPC stream's next message) is still to come, held to the body-read timeout
/// while a body or message is partly received, and its buffered bytes counted in the
/// connection's budget until it (the message) is complete.
pub(super) struct ReceivedBody {
    inner: Incoming,
    conn: Arc<Conn>,
    limits: ConnLimits,
    /// gRPC: the framing, to tell a stream waiting between messages (no deadline, no
    /// bytes held) from one partway through a message.
    frames: Option<FrameScanner>,
    /// Counted in the connection's waiting requests.
    waiting: bool,
    /// Since when the current body or message has been received (its deadline's start).
    started: Option<Instant>,
    timer: Option<Pin<Box<Sleep>>>,
    /// Bytes of this body (message) counted in the connection's budget.
    held: usize,
    failed: Arc<OnceLock<BodyFailure>>,
    done: bool,
}

impl ReceivedBody {
    pub(super) fn new(
        inner: Incoming,
        conn: Arc<Conn>,
        limits: ConnLimits,
        grpc: bool,
        failed: Arc<OnceLock<BodyFailure>>,
    ) -> ReceivedBody {
        let done = inner.is_end_stream();
        let mut body = ReceivedBody {
            inner,
            conn,
            limits,
            frames: grpc.then(Default::default),
            waiting: false,
            started: None,
            timer: None,
            held: 0,
            failed,
            done,
        };
        // A plain body is owed from the head on; a gRPC stream owes nothing until its
        // handler asks for a message.
        if !done && !grpc {
            body.started = Some(Instant::now());
            body.set_waiting(true);
        }
        body
    }

    fn set_waiting(&mut self, waiting: bool) {
        if self.waiting != waiting {
            self.waiting = waiting;
            self.conn.waiting(waiting);
        }
    }

    /// Counts `held` bytes in the connection's budget instead of the last count; false
    /// if that takes the connection over it.
    fn hold(&mut self, held: usize) -> bool {
        let total = &self.conn.body_bytes;
        if held >= self.held {
            let now = total.fetch_add(held - self.held, Ordering::AcqRel) + held - self.held;
            self.held = held;
            now <= self.limits.max_body_bytes
        } else {
            total.fetch_sub(self.held - held, Ordering::AcqRel);
            self.held = held;
            true
        }
    }

    fn finish(&mut self) {
        self.done = true;
        self.hold(0);
        self.set_waiting(false);
        self.timer = None;
    }

    fn fail(&mut self, failure: BodyFailure) -> axum::BoxError {
        let _ = self.failed.set(failure);
        self.finish();
        match self.frames {
            Some(_) => Box::new(failure.status()),
            None => failure.message().into(),
        }
    }

    /// While the body waits on the client: the error once its deadline has passed, else
    /// `Pending` with the timer armed.
    fn poll_deadline(&mut self, cx: &mut Context<'_>) -> Poll<axum::BoxError> {
        let Some(started) = self.started else {
            return Poll::Pending;
        };
        let deadline = started + self.limits.body_read_timeout;
        let timer = self
            .timer
            .get_or_insert_with(|| Box::pin(tokio::time::sleep_until(deadline)));
        if timer.deadline() != deadline {
            timer.as_mut().reset(deadline);
        }
        match timer.as_mut().poll(cx) {
            Poll::Ready(()) => {
                Poll::Ready(self.fail(BodyFailure::Late(self.limits.body_read_timeout)))
            }
            Poll::Pending => Poll::Pending,
        }
    }

    /// Takes in one chunk of data.
    fn received(&mut self, data: &Bytes) -> Result<(), axum::BoxError> {
        let held = match &mut self.frames {
            None => self.held + data.len(),
            Some(frames) => {
                let mid_before = frames.mid_message();
                // Bad framing is the gRPC router's to report; here it only ends tracking.
                let Ok(scanned) = frames.feed(data) else {
                    self.finish();
                    return Ok(());
                };
                if !frames.mid_message() {
                    self.started = None;
                } else if scanned.completed > 0 || !mid_before {
                    self.started = Some(Instant::now());
                }
                // A whole message is the handler's now; only a partial one is held here.
                let mid = frames.mid_message();
                let partial = frames.partial_bytes();
                self.set_waiting(mid);
                partial
            }
        };
        if !self.hold(held) {
            let limit = self.limits.max_body_bytes;
            let alone = self.conn.body_bytes.load(Ordering::Acquire) == self.held;
            return Err(self.fail(BodyFailure::OverBudget { limit, alone }));
        }
        Ok(())
    }
}

impl Drop for ReceivedBody {
    fn drop(&mut self) {
        self.finish();
    }
}

impl hyper::body::Body for ReceivedBody {
    type Data = Bytes;
    type Error = axum::BoxError;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = &mut *self;
        if this.done && this.failed.get().is_some() {
            return Poll::Ready(None);
        }
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Pending => {
                if !this.done {
                    this.set_waiting(true);
                    if let Poll::Ready(e) = this.poll_deadline(cx) {
                        return Poll::Ready(Some(Err(e)));
                    }
                }
                Poll::Pending
            }
            Poll::Ready(None) => {
                this.finish();
                Poll::Ready(None)
            }
            Poll::Ready(Some(Err(e))) => {
                this.finish();
                Poll::Ready(Some(Err(e.into())))
            }
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref() {
                    if let Err(e) = this.received(data) {
                        return Poll::Ready(Some(Err(e)));
                    }
                }
                if this.inner.is_end_stream() {
                    this.finish();
                }
                Poll::Ready(Some(Ok(frame)))
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}
