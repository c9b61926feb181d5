//! The accept loop of both listeners: a cap on open connections, a header-read timeout
//! and a keep-alive idle timeout, over hyper's HTTP/1 + HTTP/2 connection builder
//! (websocket upgrades included) with hyper-util's graceful drain.
//!
//! The timeouts live in [`Guarded`], the connection's socket, rather than in hyper:
//! hyper's own HTTP/1 header-read timer starts as soon as a connection waits for a
//! request, so it would also close every idle keep-alive connection at the header-read
//! timeout, and HTTP/2 and upgraded websockets have no such timer at all. The socket
//! sees every byte either way (upgraded websockets too), and the service wrapper
//! [`Tracked`] tells it when a request is in flight.
//!
//! - Idle: a connection with no request in flight and no byte either way for the idle
//!   timeout is closed. A request is in flight from its head until its response body is
//!   done, so a long inference, a streaming gRPC call or a websocket's upgrade is never
//!   cut by it. An upgraded websocket is idle by its bytes alone (frames, pings); the timer
//!   runs only while the socket is polled and the server does not read it while it
//!   computes a reply, which then counts as activity, so a slow exchange is not cut.
//! - Header read: once the first byte of a request head arrives, the head must be
//!   complete within the header-read timeout. HTTP/1 starts this timer for every request;
//!   HTTP/2 only for the connection's first (its preface and first HEADERS), because an
//!   HTTP/2 client sends control frames (window updates, pings) between requests. So an
//!   HTTP/2 client that connects eagerly and makes its first call later than that is
//!   disconnected and reconnects on the call.
//! - Body read: a request body must arrive whole within the body-read timeout of its
//!   head; a gRPC stream's messages each within it of their first byte (between messages
//!   a stream may wait as long as the client likes: a robot pauses). A body late is
//!   answered 408 (HTTP/1: and the connection closed) or DEADLINE_EXCEEDED, which frees
//!   what it had buffered. [`ReceivedBody`] enforces it, and a per-connection budget:
//!   bodies being received on one connection together hold at most `max_body_bytes`
//!   (one HTTP/2 connection buffers no more than an HTTP/1 one), the body that would go
//!   over is refused (413 / RESOURCE_EXHAUSTED) at once rather than waiting, which could
//!   deadlock streams each holding part of the budget.
//! - Cap: at most `max_connections` sockets are open per listener. At the cap, the
//!   connection that has gone longest without the server working on a request is closed
//!   to make room for the new one, so idle or stalled sockets can't lock real clients
//!   out. A request whose body is still being received, or a gRPC stream waiting for its
//!   next message, waits on the client, not the server, so its connection may be closed
//!   too (after those with no request at all). When every connection is busy (or an
//!   upgraded websocket) the new one is accepted and closed at once, which a client sees
//!   as a prompt reset rather than a hang in the listen backlog.

use std::collections::HashMap;
use std::convert::Infallible;
use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::Body;
use axum::Router;
use hyper::body::{Frame, Incoming, SizeHint};
use hyper::{header, Method, Request, Response, StatusCode, Version};
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::server::graceful::GracefulShutdown;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::futures::OwnedNotified;
use tokio::sync::{Notify, OwnedSemaphorePermit, Semaphore};
use tokio::time::{Instant, Sleep};
use tower::ServiceExt;

mod body;
pub(crate) use body::linger;
use body::ReceivedBody;

/// The knobs of one listener.
#[derive(Debug, Clone, Copy)]
pub struct ConnLimits {
    pub header_read_timeout: Duration,
    pub idle_timeout: Duration,
    /// A request body (a gRPC message) must be received whole within this.
    pub body_read_timeout: Duration,
    /// Bytes of the request bodies being received on one connection, together, at most.
    pub max_body_bytes: usize,
    pub max_connections: usize,
}

/// Concurrent streams per HTTP/2 connection (hyper's default is 200). A client needs a
/// stream per call in progress; a robot, a handful. With the body budget this bounds
/// what one connection makes the server track.
const MAX_HTTP2_STREAMS: u32 = 128;

/// How long the accept loop waits for a connection it closed to make room to let go.
/// Normally well under a millisecond (the victim's next poll fails); the bound keeps a
/// stuck victim from stalling the accept loop.
const EVICTION_WAIT: Duration = Duration::from_secs(1);
/// How often, at most, refusals at the cap are logged.
const CAP_WARNING_EVERY: Duration = Duration::from_secs(60);
/// After an accept error that is not about one connection (out of file descriptors), a
/// pause so the loop doesn't spin while the condition lasts.
const ACCEPT_ERROR_PAUSE: Duration = Duration::from_millis(100);

/// Serves `router` on `listener` until `stop` resolves; then stops accepting, drains the
/// open connections gracefully (HTTP/2 GOAWAY, idle HTTP/1 closed) and returns when
/// they are done. Upgraded websockets are not waited for: their handlers close them.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnLimits,
    stop: impl Future<Output = ()>,
) {
    let registry = Arc::new(Registry::new(limits.max_connections));
    let mut builder = auto::Builder::new(TokioExecutor::new());
    // The header-read timeout is [`Guarded`]'s; hyper's would also cut idle keep-alives
    // (and it defaults to 30 s once a timer is set, hence the explicit `None`).
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(None);
    // The CONNECT protocol carries websockets over HTTP/2 (as axum::serve enables it).
    builder
        .http2()
        .timer(TokioTimer::new())
        .max_concurrent_streams(MAX_HTTP2_STREAMS)
        .enable_connect_protocol();
    let graceful = GracefulShutdown::new();
    let mut stop = std::pin::pin!(stop);
    let mut warned: Option<Instant> = None;
    loop {
        let accepted = tokio::select! {
            accepted = listener.accept() => accepted,
            _ = &mut stop => break,
        };
        let stream = match accepted {
            Ok((stream, _)) => low_latency(stream),
            Err(e) if per_connection(&e) => continue,
            Err(e) => {
                tracing::warn!(error = %e, "accept failed");
                tokio::time::sleep(ACCEPT_ERROR_PAUSE).await;
                continue;
            }
        };
        let Some(slot) = registry.admit().await else {
            // Once a minute at most: under a flood this happens for every connection.
            if warned.is_none_or(|t| t.elapsed() > CAP_WARNING_EVERY) {
                warned = Some(Instant::now());
                let cap = limits.max_connections;
                tracing::warn!(
                    cap,
                    "connection cap reached, every connection busy: new ones are closed"
                );
            }
            continue;
        };
        let conn = registry.register();
        let io = Guarded::new(stream, conn.clone(), registry.clone(), slot, limits);
        let service = Tracked {
            router: router.clone(),
            conn,
            limits,
        };
        let connection = builder
            .serve_connection_with_upgrades(TokioIo::new(io), service)
            .into_owned();
        let connection = graceful.watch(connection);
        tokio::spawn(async move {
            if let Err(e) = connection.await {
                tracing::debug!(error = %e, "connection closed");
            }
        });
    }
    drop(listener);
    graceful.shutdown().await;
}

/// An accepted connection with Nagle's algorithm off. A reply can leave as more than one
/// small write (HTTP/2 HEADERS, DATA and trailers; an HTTP/1 head and body); with Nagle
/// on, a later one may wait for the client's ACK of an earlier one, which Linux clients
/// delay by up to 40 ms: a stall a control loop must never see, whatever the framing.
fn low_latency(stream: TcpStream) -> TcpStream {
    if let Err(e) = stream.set_nodelay(true) {
        tracing::debug!(error = %e, "could not set TCP_NODELAY");
    }
    stream
}

/// Accept errors that concern only the connection being accepted.
fn per_connection(e: &io::Error) -> bool {
    use io::ErrorKind::*;
    matches!(
        e.kind(),
        ConnectionAborted | ConnectionRefused | ConnectionReset | Interrupted | WouldBlock
    )
}

/// The open connections of one listener.
struct Registry {
    slots: Arc<Semaphore>,
    conns: Mutex<HashMap<u64, Arc<Conn>>>,
    next_id: AtomicU64,
    epoch: Instant,
}

impl Registry {
    fn new(max_connections: usize) -> Registry {
        Registry {
            slots: Arc::new(Semaphore::new(max_connections.max(1))),
            conns: Mutex::new(HashMap::new()),
            next_id: AtomicU64::new(0),
            epoch: Instant::now(),
        }
    }

    /// A slot for a new connection: a free one, else the one of the connection closed to
    /// make room; `None` when every open connection is busy.
    async fn admit(&self) -> Option<OwnedSemaphorePermit> {
        if let Ok(slot) = self.slots.clone().try_acquire_owned() {
            return Some(slot);
        }
        if !self.evict_one() {
            return None;
        }
        let slot = tokio::time::timeout(EVICTION_WAIT, self.slots.clone().acquire_owned());
        slot.await.ok()?.ok()
    }

    /// Closes the connection that has gone longest without the server working on a
    /// request: one with no request in flight first, then one whose requests all wait on
    /// the client (ties: the earliest accepted). Busy and upgraded connections are never
    /// chosen.
    fn evict_one(&self) -> bool {
        let mut idle: Vec<Arc<Conn>> = {
            let conns = self.conns.lock().unwrap();
            conns.values().filter(|c| c.evictable()).cloned().collect()
        };
        idle.sort_by_key(|c| {
            let since = c.idle_since.load(Ordering::Relaxed);
            (c.in_flight() > 0, since, c.id)
        });
        // A request may begin between the scan and the claim: `evict` then fails and the
        // next candidate is tried.
        idle.iter().any(|c| c.evict())
    }

    fn register(&self) -> Arc<Conn> {
        let now = Instant::now().duration_since(self.epoch).as_millis() as u64;
        let conn = Arc::new(Conn {
            id: self.next_id.fetch_add(1, Ordering::Relaxed),
            epoch: self.epoch,
            state: AtomicU64::new(0),
            body_bytes: AtomicUsize::new(0),
            requests: AtomicU64::new(0),
            http2: AtomicBool::new(false),
            last_activity: AtomicU64::new(now),
            idle_since: AtomicU64::new(now),
            evicted: Arc::new(Notify::new()),
            on_close: Mutex::new(Vec::new()),
        });
        self.conns.lock().unwrap().insert(conn.id, conn.clone());
        conn
    }
}

/// `Conn::state`: the requests in flight (low bits), how many of them wait on the client
/// (a body or a gRPC message still to come), and the EVICTED and UPGRADED bits.
const COUNT_MASK: u64 = (1 << 24) - 1;
const WAITING_SHIFT: u32 = 24;
const WAITING_ONE: u64 = 1 << WAITING_SHIFT;
const EVICTED: u64 = 1 << 63;
const UPGRADED: u64 = 1 << 62;

/// A connection in state `s` may be closed to make room: not upgraded, and every
/// request in flight waits on the client.
fn evictable(s: u64) -> bool {
    s & (EVICTED | UPGRADED) == 0 && (s >> WAITING_SHIFT) & COUNT_MASK >= s & COUNT_MASK
}

/// What a connection's socket and its service share.
struct Conn {
    id: u64,
    epoch: Instant,
    /// See [`COUNT_MASK`].
    state: AtomicU64,
    /// Bytes buffered by the request bodies being received (see [`ReceivedBody`]).
    body_bytes: AtomicUsize,
    /// Requests begun on this connection.
    requests: AtomicU64,
    /// Set by the first request: an HTTP/2 connection.
    http2: AtomicBool,
    /// Milliseconds since `epoch` of the last byte either way or the end of a request.
    last_activity: AtomicU64,
    /// Milliseconds since `epoch` since when the server works on no request (eviction
    /// order): no request in flight, or all of them waiting on the client.
    idle_since: AtomicU64,
    /// Notified once, when the registry closes this connection to make room.
    evicted: Arc<Notify>,
    /// Run when the connection is gone (its socket closed and its last request done).
    on_close: Mutex<Vec<Box<dyn FnOnce() + Send>>>,
}

impl Drop for Conn {
    fn drop(&mut self) {
        let hooks = std::mem::take(self.on_close.get_mut().unwrap_or_else(|e| e.into_inner()));
        for hook in hooks {
            hook();
        }
    }
}

impl Conn {
    fn now_ms(&self) -> u64 {
        Instant::now().duration_since(self.epoch).as_millis() as u64
    }

    fn at(&self, ms: u64) -> Instant {
        self.epoch + Duration::from_millis(ms)
    }

    fn touch(&self) {
        self.last_activity.store(self.now_ms(), Ordering::Relaxed);
    }

    fn in_flight(&self) -> u64 {
        self.state.load(Ordering::Acquire) & COUNT_MASK
    }

    fn upgraded(&self) -> bool {
        self.state.load(Ordering::Acquire) & UPGRADED != 0
    }

    fn evictable(&self) -> bool {
        evictable(self.state.load(Ordering::Acquire))
    }

    /// Claims the connection for eviction if it is still evictable; its socket then fails.
    fn evict(&self) -> bool {
        let claimed = self
            .state
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |s| {
                evictable(s).then_some(s | EVICTED)
            })
            .is_ok();
        if claimed {
            self.evicted.notify_one();
        }
        claimed
    }

    /// One request in flight starts (`true`) or stops waiting on the client.
    fn waiting(&self, waiting: bool) {
        if waiting {
            let before = self.state.fetch_add(WAITING_ONE, Ordering::AcqRel);
            if evictable(before + WAITING_ONE) {
                self.idle_since.store(self.now_ms(), Ordering::Relaxed);
            }
        } else {
            self.state.fetch_sub(WAITING_ONE, Ordering::AcqRel);
        }
    }

    fn begin(self: &Arc<Self>, version: Version) -> InFlight {
        self.state.fetch_add(1, Ordering::AcqRel);
        self.requests.fetch_add(1, Ordering::AcqRel);
        if version == Version::HTTP_2 {
            self.http2.store(true, Ordering::Relaxed);
        }
        InFlight(self.clone())
    }
}

/// The connection a request came in on (a request extension), so that an upgraded
/// websocket can count the time it serves an observation as a request in flight: the
/// idle timeout never cuts it while the model works, though the socket is quiet.
#[derive(Clone)]
pub struct ConnActivity(Arc<Conn>);

impl ConnActivity {
    /// The connection's number, unique among the listener's connections.
    pub fn id(&self) -> u64 {
        self.0.id
    }

    /// Runs `hook` once the connection is gone: what a service keeps per connection (the
    /// LeRobot robot's session) lives exactly as long as the connection.
    pub fn on_close(&self, hook: impl FnOnce() + Send + 'static) {
        let mut hooks = self.0.on_close.lock().unwrap_or_else(|e| e.into_inner());
        hooks.push(Box::new(hook));
    }

    /// In flight until the returned guard is dropped.
    pub fn busy(&self) -> Busy {
        Busy {
            _in_flight: self.0.begin(Version::HTTP_11),
        }
    }
}

/// See [`ConnActivity::busy`].
pub struct Busy {
    _in_flight: InFlight,
}

/// One request in flight, until its response body is done or dropped.
struct InFlight(Arc<Conn>);

impl Drop for InFlight {
    fn drop(&mut self) {
        let conn = &self.0;
        let now = conn.now_ms();
        conn.last_activity.store(now, Ordering::Relaxed);
        conn.idle_since.store(now, Ordering::Relaxed);
        conn.state.fetch_sub(1, Ordering::AcqRel);
    }
}

/// The router, counting the connection's requests in flight and bounding how their
/// bodies are received.
#[derive(Clone)]
struct Tracked {
    router: Router,
    conn: Arc<Conn>,
    limits: ConnLimits,
}

impl hyper::service::Service<Request<Incoming>> for Tracked {
    type Response = Response<Body>;
    type Error = Infallible;
    type Future = Pin<Box<dyn Future<Output = Result<Response<Body>, Infallible>> + Send>>;

    fn call(&self, mut req: Request<Incoming>) -> Self::Future {
        let in_flight = self.conn.begin(req.version());
        req.extensions_mut().insert(ConnActivity(self.conn.clone()));
        // An HTTP/2 websocket is an extended CONNECT stream.
        let connect = req.method() == Method::CONNECT;
        let version = req.version();
        let grpc = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.starts_with("application/grpc"));
        let limit = self.limits.max_body_bytes;
        if let Some(len) = body::announced_over(&req, limit).filter(|_| !grpc) {
            let res = body::refuse_announced(req, len, limit);
            return Box::pin(async move { Ok(in_flight.until_sent(res)) });
        }
        let failed = Arc::new(OnceLock::new());
        let (conn, limits) = (self.conn.clone(), self.limits);
        let req =
            req.map(|body| Body::new(ReceivedBody::new(body, conn, limits, grpc, failed.clone())));
        let router = self.router.clone();
        Box::pin(async move {
            let Ok(mut res) = router.oneshot(req).await;
            // A gRPC call's status comes from the body's error itself; an HTTP answer to
            // a body that failed here says why, not what the handler made of the error.
            if let Some(failure) = failed.get().filter(|_| !grpc) {
                res = failure.http_response(version);
            }
            if res.status() == StatusCode::SWITCHING_PROTOCOLS
                || (connect && res.status().is_success())
            {
                // From here the socket carries websocket frames: idle by its bytes alone,
                // never evicted, no header-read timer.
                in_flight.0.state.fetch_or(UPGRADED, Ordering::AcqRel);
            }
            Ok(in_flight.until_sent(res))
        })
    }
}

impl InFlight {
    /// `res`, holding this request in flight until its body is sent.
    fn until_sent(self, res: Response<Body>) -> Response<Body> {
        res.map(|inner| {
            Body::new(TrackedBody {
                inner,
                _in_flight: self,
            })
        })
    }
}

/// A response body that holds its request's [`InFlight`] until it is done.
struct TrackedBody {
    inner: Body,
    _in_flight: InFlight,
}

impl hyper::body::Body for TrackedBody {
    type Data = axum::body::Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        Pin::new(&mut self.inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// An admitted connection's socket: enforces the timeouts and eviction (by failing its
/// reads and writes) and gives its slot back when dropped.
struct Guarded {
    stream: TcpStream,
    conn: Arc<Conn>,
    registry: Arc<Registry>,
    _slot: OwnedSemaphorePermit,
    limits: ConnLimits,
    timer: Pin<Box<Sleep>>,
    evicted: Pin<Box<OwnedNotified>>,
    /// When the current request head's first byte arrived, with the connection's request
    /// count then (the head is complete once a request has begun since).
    head_started: Option<(Instant, u64)>,
    /// Why the connection was closed; every later read and write fails with it.
    closed: Option<(io::ErrorKind, &'static str)>,
}

impl Guarded {
    fn new(
        stream: TcpStream,
        conn: Arc<Conn>,
        registry: Arc<Registry>,
        slot: OwnedSemaphorePermit,
        limits: ConnLimits,
    ) -> Guarded {
        let evicted = Box::pin(conn.evicted.clone().notified_owned());
        Guarded {
            stream,
            timer: Box::pin(tokio::time::sleep(limits.idle_timeout)),
            conn,
            registry,
            _slot: slot,
            limits,
            evicted,
            head_started: None,
            closed: None,
        }
    }

    fn head_timer_running(&self) -> bool {
        self.head_started
            .is_some_and(|(_, n)| n == self.conn.requests.load(Ordering::Acquire))
    }

    fn on_read(&mut self) {
        self.conn.touch();
        let conn = &self.conn;
        let may_be_a_head =
            conn.requests.load(Ordering::Acquire) == 0 || !conn.http2.load(Ordering::Relaxed);
        if conn.in_flight() == 0 && !conn.upgraded() && may_be_a_head && !self.head_timer_running()
        {
            let requests = conn.requests.load(Ordering::Acquire);
            self.head_started = Some((Instant::now(), requests));
        }
    }

    fn close(&mut self, kind: io::ErrorKind, why: &'static str) -> io::Error {
        tracing::debug!(reason = why, "closing connection");
        self.closed = Some((kind, why));
        io::Error::new(kind, why)
    }

    /// Called while the socket would block: the error to fail with once a limit is hit,
    /// else `Pending` with the timer armed for the next deadline.
    fn poll_limits(&mut self, cx: &mut Context<'_>) -> Poll<io::Error> {
        if self.evicted.as_mut().poll(cx).is_ready() {
            let why = "closed to make room: the connection cap was reached";
            return Poll::Ready(self.close(io::ErrorKind::ConnectionAborted, why));
        }
        loop {
            // In-flight first: a request that just ended has stored its end as activity
            // before it stopped counting, so the activity read next is at least as new.
            let busy = self.conn.in_flight() > 0;
            let now = Instant::now();
            let last = self.conn.last_activity.load(Ordering::Relaxed);
            let idle_at = self.conn.at(last) + self.limits.idle_timeout;
            let head_at = (self.head_started)
                .filter(|_| self.head_timer_running())
                .map(|(t, _)| t + self.limits.header_read_timeout);
            let (mut deadline, why) = match head_at {
                Some(at) if at < idle_at => (at, "request head not complete in time"),
                _ => (idle_at, "idle timeout"),
            };
            if deadline <= now {
                if !busy {
                    return Poll::Ready(self.close(io::ErrorKind::TimedOut, why));
                }
                // A request in flight is never cut; its end counts as activity, so look
                // again an idle period from now.
                deadline = now + self.limits.idle_timeout;
            }
            if self.timer.deadline() != deadline {
                self.timer.as_mut().reset(deadline);
            }
            if self.timer.as_mut().poll(cx).is_pending() {
                return Poll::Pending;
            }
        }
    }

    fn closed_error(&self) -> Option<io::Error> {
        self.closed.map(|(kind, why)| io::Error::new(kind, why))
    }
}

impl Drop for Guarded {
    fn drop(&mut self) {
        self.registry.conns.lock().unwrap().remove(&self.conn.id);
    }
}

impl AsyncRead for Guarded {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if let Some(e) = this.closed_error() {
            return Poll::Ready(Err(e));
        }
        let before = buf.filled().len();
        match Pin::new(&mut this.stream).poll_read(cx, buf) {
            Poll::Ready(Ok(())) => {
                if buf.filled().len() > before {
                    this.on_read();
                }
                Poll::Ready(Ok(()))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            Poll::Pending => this.poll_limits(cx).map(Err),
        }
    }
}

impl Guarded {
    fn poll_written(
        &mut self,
        cx: &mut Context<'_>,
        written: Poll<io::Result<usize>>,
    ) -> Poll<io::Result<usize>> {
        match written {
            Poll::Ready(Ok(n)) => {
                if n > 0 {
                    self.conn.touch();
                }
                Poll::Ready(Ok(n))
            }
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            // A peer that stops reading is idle too (unless a request is in flight).
            Poll::Pending => self.poll_limits(cx).map(Err),
        }
    }
}

impl AsyncWrite for Guarded {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        if let Some(e) = this.closed_error() {
            return Poll::Ready(Err(e));
        }
        let written = Pin::new(&mut this.stream).poll_write(cx, buf);
        this.poll_written(cx, written)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        if let Some(e) = this.closed_error() {
            return Poll::Ready(Err(e));
        }
        let written = Pin::new(&mut this.stream).poll_write_vectored(cx, bufs);
        this.poll_written(cx, written)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use super::low_latency;

    #[tokio::test]
    async fn accepted_connections_send_without_nagle() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let _client = tokio::net::TcpStream::connect(addr).await.unwrap();
        let (stream, _) = listener.accept().await.unwrap();
        assert!(!stream.nodelay().unwrap(), "Nagle is on by default");
        assert!(low_latency(stream).nodelay().unwrap());
    }
}
