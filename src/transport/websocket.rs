//! The openpi websocket protocol on `GET /`: the server sends a msgpack metadata frame,
//! then answers each binary observation frame with one binary result frame. One
//! connection is one control loop and owns one session, closed when the socket closes.
//! Errors are a text frame with the message, then close code 1011, as openpi's server.

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use std::time::Instant;

use super::{auth, convert::invalid, msgpack, openpi, AppState};
use crate::engine::EngineError;
use crate::metrics;

/// Close code for "the server is going away" (shutdown).
const GOING_AWAY: u16 = 1001;
/// Close code openpi's server sends after an error frame.
const INTERNAL_ERROR: u16 = 1011;

pub async fn upgrade(
    State(app): State<AppState>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Response {
    if !auth::authorized(app.api_key.as_deref(), &headers, true) {
        metrics::record_rejected("ws", &EngineError::Unauthenticated);
        return EngineError::Unauthenticated.into_response();
    }
    if !app.engine.is_accepting() {
        return (StatusCode::SERVICE_UNAVAILABLE, "shutting down\n").into_response();
    }
    ws.max_message_size(app.max_request_bytes)
        .max_frame_size(app.max_request_bytes)
        .on_upgrade(move |socket| connection(app, socket))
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

async fn connection(app: AppState, mut socket: WebSocket) {
    let engine = app.engine.clone();
    let session = match engine.sessions().open() {
        Ok(entry) => entry.id.clone(),
        Err(e) => {
            metrics::record_rejected("ws", &e);
            return fail(&mut socket, &e).await;
        }
    };
    let meta = msgpack::encode(&openpi::metadata(&engine.backend().metadata()));
    if socket.send(Message::Binary(meta.into())).await.is_ok() {
        serve_loop(&app, &mut socket, &session).await;
    }
    // The session lives as long as its connection; its cache is freed at once.
    let _ = engine.close_session(&session);
}

async fn serve_loop(app: &AppState, socket: &mut WebSocket, session: &str) {
    let engine = &app.engine;
    let mut stopping = std::pin::pin!(engine.stopping());
    let mut prev_total_ms = None;
    loop {
        let msg = tokio::select! {
            msg = socket.recv() => msg,
            _ = &mut stopping => {
                return close(socket, GOING_AWAY, "server shutting down").await;
            }
        };
        let bytes = match msg {
            None | Some(Ok(Message::Close(_))) => return,
            // A frame over the size cap, or a protocol violation. Tell the client why
            // (a broken connection just fails this send too).
            Some(Err(e)) => {
                let err = invalid("frame", e.to_string());
                metrics::record_rejected("ws", &err);
                fail(socket, &err).await;
                // Unread bytes of the refused frame make closing the socket reset the
                // connection; a short pause lets the client read the error first.
                tokio::time::sleep(std::time::Duration::from_millis(200)).await;
                return;
            }
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            Some(Ok(Message::Binary(b))) => b,
            Some(Ok(Message::Text(_))) => {
                let err = invalid("frame", "expected a binary msgpack observation, got text");
                metrics::record_rejected("ws", &err);
                return fail(socket, &err).await;
            }
        };
        let received = Instant::now();
        let parsed = msgpack::decode(&bytes).and_then(|v| app.openpi.request(&v));
        let (req, action_dim) = match parsed {
            Ok(p) => p,
            Err(err) => {
                metrics::record_rejected("ws", &err);
                return fail(socket, &err).await;
            }
        };
        let decode = received.elapsed();
        let result = engine.act(Some(session), req, None).await;
        metrics::record_act("ws", decode, &result);
        let resp = match result {
            Ok(r) => r,
            Err(err) => return fail(socket, &err).await,
        };
        let infer_ms = received.elapsed().as_secs_f64() * 1e3;
        let reply = openpi::result(&resp, action_dim, infer_ms, prev_total_ms);
        if socket
            .send(Message::Binary(msgpack::encode(&reply).into()))
            .await
            .is_err()
        {
            return;
        }
        prev_total_ms = Some(received.elapsed().as_secs_f64() * 1e3);
    }
}
