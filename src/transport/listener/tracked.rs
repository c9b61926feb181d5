//! The router as hyper calls it: every request counted in flight on its connection
//! until its response body is sent, its body received within the limits.

use std::convert::Infallible;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};

use axum::body::Body;
use axum::Router;
use hyper::body::{Frame, Incoming, SizeHint};
use hyper::{header, Method, Request, Response, StatusCode};
use tower::ServiceExt;

use crate::transport::listener::body::{self, ReceivedBody};
use crate::transport::listener::conn::{Conn, ConnActivity, ConnLimits, InFlight, UPGRADED};

/// The router, counting the connection's requests in flight and bounding how their
/// bodies are received.
#[derive(Clone)]
pub(super) struct Tracked {
    pub(super) router: Router,
    pub(super) conn: Arc<Conn>,
    pub(super) limits: ConnLimits,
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
                // evicted only once it has gone a while without an observation, no
                // header-read timer.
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
