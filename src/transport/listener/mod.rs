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
//!   too (after those with no request at all), and, failing those, an upgraded websocket
//!   that has gone the idle timeout without an observation (its pings keep its socket
//!   open, not its slot against new clients). When every connection is busy the new one
//!   is accepted and closed at once, which a client sees as a prompt reset rather than a
//!   hang in the listen backlog.
//! - TLS (when given): the handshake runs over the guarded socket in the connection's
//!   task, within the header-read timeout (see [`tls`]).

use std::future::Future;
use std::io;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::server::graceful::GracefulShutdown;
use hyper_util::server::graceful::Watcher;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::{TcpListener, TcpStream};
use tokio::time::Instant;

use crate::transport::listener::guarded::Guarded;
use crate::transport::listener::registry::Registry;
use crate::transport::listener::tracked::Tracked;
mod body;
mod conn;
mod fds;
mod guarded;
mod registry;
mod tls;
mod tracked;
pub(crate) use body::linger;
pub use conn::{BodyBytes, Busy, ConnActivity, ConnLimits};
pub use fds::{fit_open_files, raise_open_file_limit};
pub use tls::{open_to_network, warn_if_open, Tls, TlsArgs};

/// Concurrent streams per HTTP/2 connection (hyper's default is 200). A client needs a
/// stream per call in progress; a robot, a handful. With the body budget this bounds
/// what one connection makes the server track.
const MAX_HTTP2_STREAMS: u32 = 128;

/// How often, at most, refusals at the cap are logged.
const CAP_WARNING_EVERY: Duration = Duration::from_secs(60);
/// After an accept error that is not about one connection (out of file descriptors), a
/// pause so the loop doesn't spin while the condition lasts.
const ACCEPT_ERROR_PAUSE: Duration = Duration::from_millis(100);

/// Serves `router` on `listener` (over `tls` when given) until `stop` resolves; then
/// stops accepting, drains the open connections gracefully (HTTP/2 GOAWAY, idle HTTP/1
/// closed) and returns when they are done. Upgraded websockets are not waited for: their
/// handlers close them.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnLimits,
    tls: Option<Tls>,
    stop: impl Future<Output = ()>,
) {
    let registry = Arc::new(Registry::new(limits.max_connections, limits.idle_timeout));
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
    // Shared by the connections' tasks, which build their connection after the handshake.
    let builder = Arc::new(builder);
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
        // Watched from here: a drain that begins during the handshake waits for it
        // (bounded by the timeout) and then closes the connection gracefully.
        let watcher = graceful.watcher();
        let (builder, tls) = (builder.clone(), tls.clone());
        tokio::spawn(async move {
            let Some(Tls(acceptor)) = tls else {
                return run(&builder, watcher, io, service).await;
            };
            let handshake = acceptor.accept(io);
            match tokio::time::timeout(limits.header_read_timeout, handshake).await {
                Ok(Ok(io)) => run(&builder, watcher, io, service).await,
                Ok(Err(e)) => tracing::debug!(error = %e, "TLS handshake failed"),
                Err(_) => tracing::debug!("TLS handshake not complete in time"),
            }
        });
    }
    drop(listener);
    graceful.shutdown().await;
}

/// Serves one connection's requests on `io` until it closes or the drain closes it.
async fn run<I>(builder: &auto::Builder<TokioExecutor>, watcher: Watcher, io: I, service: Tracked)
where
    I: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let connection = builder.serve_connection_with_upgrades(TokioIo::new(io), service);
    if let Err(e) = watcher.watch(connection.into_owned()).await {
        tracing::debug!(error = %e, "connection closed");
    }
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
