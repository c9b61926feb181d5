//! An admitted connection's socket: the idle, header-read and eviction rules enforced on
//! its reads and writes.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::futures::OwnedNotified;
use tokio::sync::OwnedSemaphorePermit;
use tokio::time::{Instant, Sleep};

use crate::transport::listener::conn::{Conn, ConnLimits};
use crate::transport::listener::registry::Registry;

/// An admitted connection's socket: enforces the timeouts and eviction (by failing its
/// reads and writes) and gives its slot back when dropped.
pub(super) struct Guarded {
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
    pub(super) fn new(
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
