//! openpi's msgpack-numpy frames, built with plain `rmpv` in openpi's form (bin keys),
//! independently of the server's own encoder, and a websocket client for them.

use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio_tungstenite::tungstenite::{client::IntoClientRequest, Message};

use super::TestServer;

/// numpy's msgpack form of a C-order array.
pub fn nd(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    )
}

pub fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).unwrap();
    out
}

pub fn unpack(bytes: &[u8]) -> Value {
    rmpv::decode::read_value(&mut &bytes[..]).unwrap()
}

pub fn get<'a>(v: &'a Value, key: &str) -> &'a Value {
    let Value::Map(m) = v else {
        panic!("not a map: {v}")
    };
    m.iter()
        .find(|(k, _)| k.as_str() == Some(key) || k.as_slice() == Some(key.as_bytes()))
        .map(|(_, v)| v)
        .unwrap_or_else(|| panic!("no `{key}` in {v}"))
}

/// A LIBERO observation as openpi's LIBERO example sends it (224 x 224 HWC uint8).
pub fn libero(seed: u8) -> Value {
    let img: Vec<u8> = (0..224 * 224 * 3)
        .map(|i| ((i / 7) as u8).wrapping_mul(seed))
        .collect();
    let state: Vec<u8> = (0..8)
        .flat_map(|i| (i as f64 * 0.1).to_le_bytes())
        .collect();
    map(vec![
        ("observation/image", nd("|u1", &[224, 224, 3], img.clone())),
        ("observation/wrist_image", nd("|u1", &[224, 224, 3], img)),
        ("observation/state", nd("<f8", &[8], state)),
        ("prompt", Value::from("put the bowl on the plate")),
    ])
}

pub type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

pub async fn connect(
    s: &TestServer,
    auth: Option<&str>,
) -> Result<Ws, tokio_tungstenite::tungstenite::Error> {
    let mut req = format!("ws://{}/", s.http).into_client_request().unwrap();
    if let Some(a) = auth {
        req.headers_mut()
            .insert("authorization", a.parse().unwrap());
    }
    tokio_tungstenite::connect_async(req)
        .await
        .map(|(ws, _)| ws)
}

pub async fn binary(ws: &mut Ws) -> Value {
    match ws.next().await.unwrap().unwrap() {
        Message::Binary(b) => unpack(&b),
        other => panic!("expected a binary frame, got {other:?}"),
    }
}

pub async fn infer(ws: &mut Ws, obs: &Value) -> Value {
    ws.send(Message::Binary(pack(obs).into())).await.unwrap();
    binary(ws).await
}
