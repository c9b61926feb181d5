//! The openpi websocket protocol on `GET /`: the server sends a msgpack metadata frame,
//! then answers each binary observation frame with one binary result frame. One
//! connection is one control loop and owns one session, closed when the socket closes.
//! Errors are a text frame with the message, then close code 1011, as openpi's server.

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Extension;
use std::time::Instant;

use super::act::{serve_act, Call};
use super::listener::ConnActivity;
use super::{auth, convert::invalid, msgpack, openpi, AppState};
use crate::engine::EngineError;
use crate::transport::metrics::Transport;

/// Close code for "the server is going away" (shutdown).
const GOING_AWAY: u16 = 1001;
/// Close code openpi's server sends after an error frame.
const INTERNAL_ERROR: u16 = 1011;
/// How long a refused connection is read for the client's close before it is dropped.
const DRAIN_LIMIT: std::time::Duration = std::time::Duration::from_secs(2);

pub async fn upgrade(
    State(app): State<AppState>,
    activity: Option<Extension<ConnActivity>>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Response {
    if !auth::authorized(app.api_key.as_deref(), &headers, true) {
        app.metrics
            .record_rejected(Transport::Ws, &EngineError::Unauthenticated);
        return EngineError::Unauthenticated.into_response();
    }
    if !app.engine.is_accepting() {
        return (StatusCode::SERVICE_UNAVAILABLE, "shutting down\n").into_response();
    }
    ws.max_message_size(app.max_request_bytes)
        .max_frame_size(app.max_request_bytes)
        .on_upgrade(move |socket| connection(app, socket, activity.map(|a| a.0)))
}

async fn close(socket: &mut WebSocket, code: u16, reason: &str) {
    let frame = CloseFrame {
        code,
        reason: reason.into(),
    };
    let _ = socket.send(Message::Close(Some(frame))).await;
}

/// Sends `err` as openpi's server does: a text frame, then close 1011.
async fn fail(socket: &mut WebSocket, err: &EngineError) {
    let _ = socket.send(Message::Text(err.to_string().into())).await;
    close(socket, INTERNAL_ERROR, "error in inference server").await;
}

/// Whether a read error means the connection is gone (reset, closed, the client hung up
/// without a close frame) rather than a frame the server refuses.
fn client_gone(err: &axum::Error) -> bool {
    use tungstenite::error::{Error, ProtocolError};
    let Some(err) = std::error::Error::source(err).and_then(|e| e.downcast_ref::<Error>()) else {
        return false;
    };
    matches!(
        err,
        Error::ConnectionClosed
            | Error::AlreadyClosed
            | Error::Io(_)
            | Error::Protocol(ProtocolError::ResetWithoutClosingHandshake)
    )
}

/// After refusing a frame mid-read: reads on until the client answers the close (or
/// hangs up), at most [`DRAIN_LIMIT`]. Dropping the socket with the refused frame's bytes
/// still unread would reset the connection, and a client could lose the error frame.
async fn drain_until_closed(socket: &mut WebSocket) {
    let _ = tokio::time::timeout(DRAIN_LIMIT, async {
        while let Some(msg) = socket.recv().await {
            if let Ok(Message::Close(_)) = msg {
                return;
            }
        }
    })
    .await;
}

async fn connection(app: AppState, mut socket: WebSocket, activity: Option<ConnActivity>) {
    let engine = app.engine.clone();
    let session = match engine.sessions().open() {
        Ok(entry) => entry.id.clone(),
        Err(e) => {
            app.metrics.record_rejected(Transport::Ws, &e);
            return fail(&mut socket, &e).await;
        }
    };
    // While the connection is open the TTL leaves its session alone, however long the
    // robot pauses between observations.
    let hold = engine.sessions().hold(&session);
    engine
        .sessions()
        .note_transport(&session, Transport::Ws.as_str());
    let backend = engine.backend();
    let meta = msgpack::encode(&openpi::metadata(
        &backend.metadata(),
        backend.noise_shape(),
    ));
    if socket.send(Message::Binary(meta.into())).await.is_ok() {
        serve_loop(&app, &mut socket, &session, activity.as_ref()).await;
    }
    drop(hold);
    // The session lives as long as its connection; its cache is freed at once.
    let _ = engine.close_session(&session);
}

/// A frame read from the client, or the error reading it.
type Frame = Result<Message, axum::Error>;

async fn serve_loop(
    app: &AppState,
    socket: &mut WebSocket,
    session: &str,
    activity: Option<&ConnActivity>,
) {
    let engine = &app.engine;
    let mut stopping = std::pin::pin!(engine.stopping());
    let mut prev_total_ms = None;
    // A frame the client sent while its previous observation was being served.
    let mut ahead: Option<Frame> = None;
    loop {
        let msg = match ahead.take() {
            Some(frame) => Some(frame),
            None => tokio::select! {
                msg = socket.recv() => msg,
                _ = &mut stopping => {
                    return close(socket, GOING_AWAY, "server shutting down").await;
                }
            },
        };
        let bytes = match msg {
            None | Some(Ok(Message::Close(_))) => return,
            // The client went away without the closing handshake: nothing to answer.
            Some(Err(e)) if client_gone(&e) => return,
            // A frame over the size cap, or a protocol violation: tell the client why.
            Some(Err(e)) => {
                let err = invalid("frame", e.to_string());
                app.metrics.record_rejected(Transport::Ws, &err);
                fail(socket, &err).await;
                return drain_until_closed(socket).await;
            }
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            Some(Ok(Message::Binary(b))) => b,
            Some(Ok(Message::Text(_))) => {
                let err = invalid("frame", "expected a binary msgpack observation, got text");
                app.metrics.record_rejected(Transport::Ws, &err);
                return fail(socket, &err).await;
            }
        };
        // From the observation to its answer the connection is busy, however quiet.
        let _busy = activity.map(ConnActivity::busy);
        let openpi = app.openpi.clone();
        let call = Call {
            session: Some(session),
            deadline: None,
            room_until: Some(Instant::now() + app.ws_queue_wait),
        };
        let act = serve_act(app, Transport::Ws, call, move |_| {
            openpi.request(&msgpack::decode(&bytes)?)
        });
        let mut act = std::pin::pin!(act);
        // The socket is read while the request waits, so a client that hangs up takes
        // its request with it: dropping `act` drops it before it reaches the model.
        let served = loop {
            tokio::select! {
                served = &mut act => break served,
                frame = socket.recv(), if ahead.is_none() => match frame {
                    None | Some(Ok(Message::Close(_))) => return,
                    Some(Err(e)) if client_gone(&e) => return,
                    Some(Ok(Message::Ping(_) | Message::Pong(_))) => {}
                    Some(frame) => ahead = Some(frame),
                },
            }
        };
        let served = match served {
            Ok(s) => s,
            Err(err) => return fail(socket, &err).await,
        };
        let infer_ms = served.elapsed_ms();
        let reply = openpi::result(
            &served.response,
            served.extra.action_dim,
            infer_ms,
            prev_total_ms,
        );
        if socket
            .send(Message::Binary(msgpack::encode(&reply).into()))
            .await
            .is_err()
        {
            return;
        }
        // openpi reports the previous round trip's whole server time, reply sent.
        prev_total_ms = Some(served.elapsed_ms());
    }
}
