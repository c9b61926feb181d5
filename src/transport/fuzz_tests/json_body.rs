//! The JSON Act body (HTTP): arbitrary bytes, arbitrary JSON documents, and valid bodies
//! (raw RGB8, PNG and JPEG cameras) mutated or damaged.

use base64::Engine as _;
use proptest::collection::vec;
use proptest::prelude::*;
use proptest::sample::{select, Index};
use serde_json::{json, Map, Value};

use super::{
    compressed, damage, prompt, run, size, state_value, verdict, with_budget, Damage, Outcome,
    ARBITRARY_BYTES, ARBITRARY_DOCUMENTS, DAMAGED, MUTATED,
};
use crate::transport::convert::ImageEncoding;
use crate::transport::http::ActBody;

const B64: base64::engine::GeneralPurpose = base64::engine::general_purpose::STANDARD;

/// A body as the server reads it. serde's errors name the body; the decoder's name
/// `sampler`, `reuse` or a camera of the body.
fn check(bytes: &[u8]) -> Result<Outcome, TestCaseError> {
    let body = match serde_json::from_slice::<ActBody>(bytes) {
        Ok(body) => body,
        Err(_) => return Ok(Outcome::Decoder("body".into())),
    };
    let mut paths = vec![
        "body".to_string(),
        "sampler".into(),
        "reuse".into(),
        "images".into(),
    ];
    paths.extend(body.images.keys().map(|c| format!("images.{c}")));
    // Raw RGB8 passes through as sent (the model checks its length); JPEG and PNG come
    // out of the decoder, which must give height * width * 3 bytes.
    let decoded: Vec<String> = body
        .images
        .iter()
        .filter(|(_, i)| {
            ImageEncoding::parse(&i.0.encoding, "").is_ok_and(|e| e != ImageEncoding::Rgb8)
        })
        .map(|(c, _)| c.clone())
        .collect();
    verdict(with_budget(|b| body.into_request(b)), &paths, |c| {
        decoded.iter().any(|d| d == c)
    })
}

const WORDS: [&str; 14] = [
    "images",
    "height",
    "width",
    "encoding",
    "data",
    "state",
    "prompt",
    "sampler",
    "seed",
    "reuse",
    "llm_reuse",
    "base_0_rgb",
    "left_wrist_0_rgb",
    "png",
];

fn key() -> impl Strategy<Value = String> {
    prop_oneof![
        3 => select(&WORDS[..]).prop_map(String::from),
        1 => any::<String>(),
    ]
}

/// Any JSON document, a few levels deep.
fn document() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        any::<f64>().prop_map(Value::from),
        any::<String>().prop_map(Value::from),
        select(&WORDS[..]).prop_map(Value::from),
    ];
    leaf.prop_recursive(4, 48, 6, |inner| {
        prop_oneof![
            vec(inner.clone(), 0..6).prop_map(Value::Array),
            vec((key(), inner), 0..6).prop_map(|kv| Value::Object(kv.into_iter().collect())),
        ]
    })
}

/// One camera: raw RGB8 with its size, or PNG / JPEG with its size, 0 or none declared.
fn image() -> impl Strategy<Value = Value> {
    (size(), 0..3u8, 0..3u8).prop_flat_map(|((h, w), encoding, declared)| {
        vec(any::<u8>(), h * w * 3).prop_map(move |px| {
            let mut img = Map::new();
            let data = match encoding {
                0 => px,
                e => compressed(e == 1, h, w, px),
            };
            img.insert("data".into(), B64.encode(data).into());
            match (encoding, declared) {
                (0, 0) => {} // rgb8 is the default encoding
                (0, 1) => drop(img.insert("encoding".into(), "RGB8".into())),
                (0, _) => drop(img.insert("encoding".into(), "rgb8".into())),
                (1, _) => drop(img.insert("encoding".into(), "png".into())),
                _ => drop(img.insert("encoding".into(), "jpeg".into())),
            }
            let (h, w) = match (encoding, declared) {
                (0, _) | (_, 0) => (Some(h), Some(w)),
                (_, 1) => (Some(0), Some(0)),
                _ => (None, None),
            };
            img.extend(h.map(|h| ("height".to_string(), h.into())));
            img.extend(w.map(|w| ("width".to_string(), w.into())));
            Value::Object(img)
        })
    })
}

/// A valid body for the tiny model's cameras.
fn body() -> impl Strategy<Value = Value> {
    let sampler = select(vec!["two-step", "euler", "euler-3", "euler-100"]);
    let reuse = prop_oneof![
        Just(json!(true)),
        Just(json!(false)),
        Just(json!(0.5)),
        Just(json!(1))
    ];
    (
        (prop::option::of(image()), image(), any::<bool>()),
        // NaN and the infinities have no JSON form (they would be written as null).
        vec(
            state_value().prop_filter("finite", |x| x.is_finite()),
            0..=12,
        ),
        prop::option::of(prompt()),
        prop::option::of(sampler),
        prop::option::of(any::<u64>()),
        prop::option::of(reuse),
        prop::option::of(any::<bool>()),
    )
        .prop_map(
            |((base, wrist, swap), state, prompt, sampler, seed, reuse, llm)| {
                let mut images = Map::new();
                let (wrist_name, base_name) = match swap {
                    false => ("left_wrist_0_rgb", "base_0_rgb"),
                    true => ("base_0_rgb", "left_wrist_0_rgb"),
                };
                images.insert(wrist_name.into(), wrist);
                images.extend(base.map(|b| (base_name.to_string(), b)));
                let mut body = Map::new();
                body.insert("images".into(), Value::Object(images));
                body.insert("state".into(), json!(state));
                let optional = [
                    ("prompt", prompt.map(Value::from)),
                    ("sampler", sampler.map(Value::from)),
                    ("seed", seed.map(Value::from)),
                    ("reuse", reuse),
                    ("llm_reuse", llm.map(Value::from)),
                ];
                body.extend(
                    optional
                        .into_iter()
                        .filter_map(|(k, v)| Some((k.to_string(), v?))),
                );
                Value::Object(body)
            },
        )
}

/// One change to a body. Indices pick an object of the body (depth first) and a key.
#[derive(Debug, Clone)]
enum Mutation {
    Drop(Index, Index),
    /// The value swapped for any other document (a type swap).
    Replace(Index, Index, Value),
    /// A key added (one the body does not know is refused: `deny_unknown_fields`).
    Add(Index, String, Value),
    Rename(Index, Index, String),
    Nest(Index, Index, usize),
    /// A `data` string edited: cut short (None), or a character put in.
    Text(Index, Index, Option<char>),
    /// A `data` string's decoded bytes damaged (reaching the JPEG / PNG decoders).
    Bytes(Index, Damage),
}

fn number() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(json!(-1)),
        Just(json!(0)),
        Just(json!(1e300)),
        Just(json!(-1e300)),
        Just(json!(u64::MAX)),
        Just(json!(i64::MIN)),
        Just(json!(1.5)),
        Just(json!(4097)),
        Just(json!(1e-45)),
    ]
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let ix = any::<Index>;
    let value = || prop_oneof![document(), number()];
    prop_oneof![
        (ix(), ix()).prop_map(|(o, k)| Mutation::Drop(o, k)),
        (ix(), ix(), value()).prop_map(|(o, k, v)| Mutation::Replace(o, k, v)),
        (ix(), key(), value()).prop_map(|(o, k, v)| Mutation::Add(o, k, v)),
        (ix(), ix(), key()).prop_map(|(o, k, n)| Mutation::Rename(o, k, n)),
        (ix(), ix(), 1usize..200).prop_map(|(o, k, d)| Mutation::Nest(o, k, d)),
        (
            ix(),
            ix(),
            select(vec![
                None,
                Some('!'),
                Some('='),
                Some(' '),
                Some('\n'),
                Some('\u{e9}')
            ])
        )
            .prop_map(|(i, at, c)| Mutation::Text(i, at, c)),
        (ix(), damage()).prop_map(|(i, d)| Mutation::Bytes(i, d)),
    ]
}

type Want = fn(&Map<String, Value>) -> bool;

/// Calls `f` on the `pick`-th object of `v` (depth first) that `want` selects, if any.
fn with_object(v: &mut Value, want: Want, pick: &Index, f: impl FnOnce(&mut Map<String, Value>)) {
    fn count(v: &Value, want: Want) -> usize {
        match v {
            Value::Object(o) => {
                usize::from(want(o)) + o.values().map(|c| count(c, want)).sum::<usize>()
            }
            Value::Array(a) => a.iter().map(|c| count(c, want)).sum(),
            _ => 0,
        }
    }
    fn nth<'a>(v: &'a mut Value, want: Want, n: &mut usize) -> Option<&'a mut Map<String, Value>> {
        match v {
            Value::Object(o) => {
                if want(o) {
                    if *n == 0 {
                        return Some(o);
                    }
                    *n -= 1;
                }
                o.values_mut().find_map(|c| nth(c, want, n))
            }
            Value::Array(a) => a.iter_mut().find_map(|c| nth(c, want, n)),
            _ => None,
        }
    }
    let total = count(v, want);
    if total > 0 {
        if let Some(o) = nth(v, want, &mut pick.index(total)) {
            f(o);
        }
    }
}

impl Mutation {
    fn apply(self, body: &mut Value) {
        let any = |_: &Map<String, Value>| true;
        let image = |o: &Map<String, Value>| o.get("data").is_some_and(Value::is_string);
        let key_of = |o: &Map<String, Value>, k: &Index| {
            (!o.is_empty()).then(|| o.keys().nth(k.index(o.len())).cloned())?
        };
        match self {
            Mutation::Drop(o, k) => with_object(body, any, &o, |o| {
                if let Some(k) = key_of(o, &k) {
                    o.remove(&k);
                }
            }),
            Mutation::Replace(o, k, v) => with_object(body, any, &o, |o| {
                if let Some(k) = key_of(o, &k) {
                    o.insert(k, v);
                }
            }),
            Mutation::Add(o, k, v) => with_object(body, any, &o, |o| drop(o.insert(k, v))),
            Mutation::Rename(o, k, name) => with_object(body, any, &o, |o| {
                if let Some(v) = key_of(o, &k).and_then(|k| o.remove(&k)) {
                    o.insert(name, v);
                }
            }),
            Mutation::Nest(o, k, depth) => with_object(body, any, &o, |o| {
                if let Some(k) = key_of(o, &k) {
                    let mut v = o.remove(&k).expect("a key of the object");
                    for _ in 0..depth {
                        v = Value::Array(vec![v]);
                    }
                    o.insert(k, v);
                }
            }),
            Mutation::Text(i, at, c) => with_object(body, image, &i, |o| {
                if let Some(Value::String(s)) = o.get_mut("data") {
                    let cut = (0..=s.len())
                        .filter(|&i| s.is_char_boundary(i))
                        .nth(at.index(s.len() + 1))
                        .unwrap_or(s.len());
                    match c {
                        None => s.truncate(cut),
                        Some(c) => s.insert(cut, c),
                    }
                }
            }),
            Mutation::Bytes(i, d) => with_object(body, image, &i, |o| {
                if let Some(Value::String(s)) = o.get_mut("data") {
                    // (An earlier text edit may have left it no longer base64.)
                    if let Ok(bytes) = B64.decode(s.as_bytes()) {
                        *s = B64.encode(d.apply(bytes));
                    }
                }
            }),
        }
    }
}

fn mutated() -> impl Strategy<Value = String> {
    (body(), vec(mutation(), 0..4)).prop_map(|(mut body, mutations)| {
        for m in mutations {
            m.apply(&mut body);
        }
        serde_json::to_string(&body).expect("a JSON value serializes")
    })
}

#[test]
fn arbitrary_json_bytes() {
    run(
        "JSON bytes",
        ARBITRARY_BYTES,
        vec(any::<u8>(), 0..256),
        |b| check(&b),
    );
}

#[test]
fn arbitrary_json_documents() {
    run("JSON documents", ARBITRARY_DOCUMENTS, document(), |doc| {
        check(&serde_json::to_vec(&doc).unwrap())
    });
}

#[test]
fn mutated_json_bodies() {
    let t = run("mutated JSON bodies", MUTATED, mutated(), |b| {
        check(b.as_bytes())
    });
    assert!(t.accepted > 0 && t.decoder > 0 && t.model > 0, "{t:?}");
}

#[test]
fn damaged_json_bytes() {
    let strategy = (body(), damage());
    let t = run(
        "damaged JSON bytes",
        DAMAGED,
        strategy,
        |(body, d): (Value, Damage)| check(&d.apply(serde_json::to_vec(&body).unwrap())),
    );
    assert!(t.accepted > 0 && t.decoder > 0, "{t:?}");
}
