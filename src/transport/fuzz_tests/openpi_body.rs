//! openpi msgpack-numpy observations (websocket frames, msgpack Act bodies): arbitrary
//! bytes, arbitrary msgpack documents, and LIBERO observations mutated or damaged.

use proptest::collection::vec;
use proptest::prelude::*;
use proptest::sample::{select, Index};
use rmpv::Value;
use std::sync::OnceLock;

use super::{
    damage, engine, prompt, run, size, state_value, verdict, Damage, Outcome, ARBITRARY_BYTES,
    ARBITRARY_DOCUMENTS, DAMAGED, MUTATED,
};
use crate::transport::msgpack::{self, f32_array};
use crate::transport::openpi::{MappingOptions, OpenpiMapping};

fn mapping() -> &'static OpenpiMapping {
    static MAPPING: OnceLock<OpenpiMapping> = OnceLock::new();
    MAPPING.get_or_init(|| {
        OpenpiMapping::new(&MappingOptions::default(), &engine().backend().metadata())
            .expect("the built-in layouts fit the tiny model")
    })
}

/// Every leaf of `v` under its full `a/b` path, in document order: the naive reading
/// of openpi's key namespace, which [`msgpack::lookup`] must agree with (and which costs
/// a long key once per leaf below it, so only tests build it).
fn flatten<'a>(v: &'a Value, prefix: &str, out: &mut Vec<(String, &'a Value)>) {
    match v {
        Value::Map(m) if !is_leaf(v) => {
            for (k, child) in m {
                let k = match k {
                    Value::String(s) => s.as_str(),
                    Value::Binary(b) => std::str::from_utf8(b).ok(),
                    _ => None,
                };
                let Some(k) = k else { continue };
                let path = match prefix {
                    "" => k.to_string(),
                    _ => format!("{prefix}/{k}"),
                };
                flatten(child, &path, out);
            }
        }
        _ => out.push((prefix.to_string(), v)),
    }
}

/// An array or numpy scalar map, or anything not a map: what ends a path.
fn is_leaf(v: &Value) -> bool {
    let scalar = |m: &[(Value, Value)]| {
        m.iter()
            .any(|(k, _)| k.as_slice() == Some(b"__npgeneric__"))
    };
    match v {
        Value::Map(m) => msgpack::is_ndarray(v) || scalar(m),
        _ => true,
    }
}

/// The mapping's verdict on one document. Its errors name a (flattened) key of the
/// document, the document itself (`observation`) or the body.
fn check(obs: &Value) -> Result<Outcome, TestCaseError> {
    let mut flat = Vec::new();
    flatten(obs, "", &mut flat);
    // The lookup the mapping uses finds what the naive flattening finds first, for
    // every path the document has and for the paths the layouts ask for (in a map of
    // keys: a document that is one value has no paths, and the mapping refuses it).
    if !is_leaf(obs) {
        let asked = WORDS.iter().map(|w| w.to_string());
        for path in flat.iter().map(|(k, _)| k.clone()).chain(asked) {
            // The same value, not an equal one (NaN is not equal to itself).
            let first = flat
                .iter()
                .find(|(k, _)| *k == path)
                .map(|(_, v)| *v as *const Value);
            let found = msgpack::lookup(obs, &path).map(|v| v as *const Value);
            prop_assert_eq!(found, first, "path {:?}", path);
        }
    }
    let mut paths: Vec<String> = flat.into_iter().map(|(k, _)| k).collect();
    paths.extend(["observation".into(), "body".into()]);
    let result = mapping().request(obs);
    if let Ok((_, answer)) = &result {
        // The action chunk is trimmed to the embodiment's dimension, never widened.
        let dims = 1..=engine().backend().metadata().action_dim;
        prop_assert!(dims.contains(&answer.action_dim));
    }
    // Every image comes out of an array, so every one must hold h * w * 3 bytes.
    verdict(result.map(|(req, _)| req), &paths, |_| true)
}

/// A document as it arrives: encoded, then decoded again.
fn check_bytes(bytes: &[u8]) -> Result<Outcome, TestCaseError> {
    match msgpack::decode(bytes) {
        Ok(v) => check(&v),
        Err(e) => super::field_of(e, &["body".into()]).map(Outcome::Decoder),
    }
}

/// Words of openpi observations, so random documents hit the mapping's paths.
const WORDS: [&str; 15] = [
    "observation/image",
    "observation/wrist_image",
    "observation/state",
    "observation",
    "image",
    "wrist_image",
    "state",
    "prompt",
    "images",
    "cam_high",
    "__ndarray__",
    "__npgeneric__",
    "data",
    "dtype",
    "shape",
];

const DTYPES: [&str; 10] = [
    "|u1", "<f4", "<f8", "<i4", "<i8", ">f4", "<U3", "float32", "uint8", "",
];

/// A msgpack str whose bytes need not be UTF-8 (rmpv keeps them as they came).
fn raw_str(bytes: &[u8]) -> Value {
    let mut doc = vec![0xa0 | bytes.len().min(31) as u8];
    doc.extend(&bytes[..bytes.len().min(31)]);
    msgpack::decode(&doc).expect("a fixstr")
}

fn key() -> impl Strategy<Value = Value> {
    prop_oneof![
        4 => select(&WORDS[..]).prop_map(Value::from),
        2 => select(&WORDS[..]).prop_map(|w| Value::Binary(w.as_bytes().to_vec())),
        1 => any::<String>().prop_map(Value::from),
        1 => vec(any::<u8>(), 0..6).prop_map(|b| raw_str(&b)),
        1 => any::<i64>().prop_map(Value::from),
        1 => vec(any::<u8>(), 0..6).prop_map(Value::Binary),
    ]
}

fn leaf() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(Value::Nil),
        any::<bool>().prop_map(Value::Boolean),
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        prop::num::f32::ANY.prop_map(Value::F32),
        prop::num::f64::ANY.prop_map(Value::F64),
        select(&DTYPES[..]).prop_map(Value::from),
        select(&WORDS[..]).prop_map(Value::from),
        vec(any::<u8>(), 0..48).prop_map(Value::Binary),
        vec(any::<u8>(), 0..6).prop_map(|b| raw_str(&b)),
        (any::<i8>(), vec(any::<u8>(), 0..4)).prop_map(|(t, b)| Value::Ext(t, b)),
    ]
}

/// Any msgpack document, a few levels deep.
fn document() -> impl Strategy<Value = Value> {
    leaf().prop_recursive(5, 64, 6, |inner| {
        prop_oneof![
            vec(inner.clone(), 0..6).prop_map(Value::Array),
            vec((key(), inner), 0..6).prop_map(Value::Map),
        ]
    })
}

/// A numpy array map, keys as bin (numpy's writer) or str (other writers).
fn ndarray(dtype: &str, shape: &[usize], data: Vec<u8>, bin_keys: bool) -> Value {
    let k = |s: &str| match bin_keys {
        true => Value::Binary(s.as_bytes().to_vec()),
        false => Value::from(s),
    };
    Value::Map(vec![
        (k("__ndarray__"), Value::Boolean(true)),
        (k("data"), Value::Binary(data)),
        (k("dtype"), Value::from(dtype)),
        (
            k("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// A camera frame as openpi clients send it: HWC or CHW, uint8 or float in [0, 1].
fn frame() -> impl Strategy<Value = Value> {
    (size(), any::<bool>(), 0..3u8, any::<bool>()).prop_flat_map(
        |((h, w), chw, dtype, bin_keys)| {
            vec(any::<u8>(), h * w * 3).prop_map(move |px| {
                let shape = if chw { [3, h, w] } else { [h, w, 3] };
                let (dtype, data): (&str, Vec<u8>) = match dtype {
                    0 => ("|u1", px),
                    1 => (
                        "<f4",
                        px.iter()
                            .flat_map(|&v| (v as f32 / 255.0).to_le_bytes())
                            .collect(),
                    ),
                    _ => (
                        "<f8",
                        px.iter()
                            .flat_map(|&v| (v as f64 / 255.0).to_le_bytes())
                            .collect(),
                    ),
                };
                ndarray(dtype, &shape, data, bin_keys)
            })
        },
    )
}

/// The robot state: a float32 array, a list of numbers or a numpy scalar.
fn state() -> impl Strategy<Value = Value> {
    let list = |s: Vec<f32>| Value::Array(s.into_iter().map(|x| Value::F64(x.into())).collect());
    let scalar = |x: f32| {
        let tag = ("__npgeneric__", Value::Boolean(true));
        msgpack::str_map([tag, ("data", Value::F32(x))])
    };
    prop_oneof![
        super::state().prop_map(|s| f32_array(&s, &[s.len()])),
        super::state().prop_map(list),
        state_value().prop_map(scalar),
    ]
}

/// A valid LIBERO observation: flat `observation/...` keys, or nested under
/// `observation` (both flatten to the same paths).
fn libero() -> impl Strategy<Value = Value> {
    (
        frame(),
        prop::option::of(frame()),
        prop::option::of(state()),
        prop::option::of(prompt()),
        any::<bool>(),
    )
        .prop_map(|(image, wrist, state, prompt, nested)| {
            let mut obs = vec![("image", image)];
            obs.extend(wrist.map(|v| ("wrist_image", v)));
            obs.extend(state.map(|v| ("state", v)));
            let mut top: Vec<(Value, Value)> = if nested {
                let inner = obs.into_iter().map(|(k, v)| (Value::from(k), v)).collect();
                vec![(Value::from("observation"), Value::Map(inner))]
            } else {
                obs.into_iter()
                    .map(|(k, v)| (Value::from(format!("observation/{k}")), v))
                    .collect()
            };
            top.extend(prompt.map(|p| (Value::from("prompt"), Value::from(p))));
            Value::Map(top)
        })
}

/// One change to a document. Indices pick a map of the document (depth first) and an
/// entry of it; array edits pick among the numpy array maps.
#[derive(Debug, Clone)]
enum Mutation {
    Drop(Index, Index),
    /// The value swapped for any other document (a type swap).
    Replace(Index, Index, Value),
    Rekey(Index, Index, Value),
    Duplicate(Index, Index),
    /// The value buried under this many maps (or arrays).
    Nest(Index, Index, usize, bool),
    Dtype(Index, Value),
    Shape(Index, Vec<Value>),
    /// The data cut short at some point, then grown by these bytes.
    Data(Index, Index, Vec<u8>),
    /// Every element of a float array set to this value (NaN, inf, huge).
    Poison(Index, f64),
}

fn dim() -> impl Strategy<Value = Value> {
    prop_oneof![
        4 => (0u64..8).prop_map(Value::from),
        1 => Just(Value::from(u64::MAX)),
        1 => Just(Value::from(1u64 << 62)),
        1 => (i64::MIN..0).prop_map(Value::from),
        1 => Just(Value::F64(3.0)),
        1 => Just(Value::from("3")),
        1 => Just(Value::Nil),
    ]
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let ix = any::<Index>;
    prop_oneof![
        (ix(), ix()).prop_map(|(m, e)| Mutation::Drop(m, e)),
        (ix(), ix(), document()).prop_map(|(m, e, v)| Mutation::Replace(m, e, v)),
        (ix(), ix(), key()).prop_map(|(m, e, k)| Mutation::Rekey(m, e, k)),
        (ix(), ix()).prop_map(|(m, e)| Mutation::Duplicate(m, e)),
        (ix(), ix(), 1usize..40, any::<bool>()).prop_map(|(m, e, d, a)| Mutation::Nest(m, e, d, a)),
        (ix(), leaf()).prop_map(|(a, v)| Mutation::Dtype(a, v)),
        (ix(), vec(dim(), 0..5)).prop_map(|(a, s)| Mutation::Shape(a, s)),
        (ix(), ix(), vec(any::<u8>(), 0..8)).prop_map(|(a, c, b)| Mutation::Data(a, c, b)),
        (
            ix(),
            prop_oneof![
                Just(f64::NAN),
                Just(f64::INFINITY),
                Just(-1e300),
                Just(1e30),
                Just(-1.0)
            ]
        )
            .prop_map(|(a, x)| Mutation::Poison(a, x)),
    ]
}

/// Calls `f` on the `pick`-th map of `v` (depth first) that `want` selects, if any.
fn with_map(
    v: &mut Value,
    want: fn(&Value) -> bool,
    pick: &Index,
    f: impl FnOnce(&mut Vec<(Value, Value)>),
) {
    fn count(v: &Value, want: fn(&Value) -> bool) -> usize {
        let here = usize::from(matches!(v, Value::Map(_)) && want(v));
        here + match v {
            Value::Map(m) => m.iter().map(|(_, c)| count(c, want)).sum(),
            Value::Array(a) => a.iter().map(|c| count(c, want)).sum(),
            _ => 0,
        }
    }
    fn nth<'a>(v: &'a mut Value, want: fn(&Value) -> bool, n: &mut usize) -> Option<&'a mut Value> {
        if matches!(v, Value::Map(_)) && want(v) {
            if *n == 0 {
                return Some(v);
            }
            *n -= 1;
        }
        let children: Vec<&mut Value> = match v {
            Value::Map(m) => m.iter_mut().map(|(_, c)| c).collect(),
            Value::Array(a) => a.iter_mut().collect(),
            _ => Vec::new(),
        };
        children.into_iter().find_map(|c| nth(c, want, n))
    }
    let total = count(v, want);
    if total == 0 {
        return;
    }
    if let Some(Value::Map(m)) = nth(v, want, &mut pick.index(total)) {
        f(m);
    }
}

/// The value under `key` (str or bin) in a map.
fn get<'a>(m: &'a mut [(Value, Value)], key: &str) -> Option<&'a mut Value> {
    m.iter_mut()
        .find(|(k, _)| k.as_slice() == Some(key.as_bytes()))
        .map(|(_, v)| v)
}

impl Mutation {
    fn apply(self, doc: &mut Value) {
        let any = |_: &Value| true;
        let array = msgpack::is_ndarray;
        match self {
            Mutation::Drop(m, e) => with_map(doc, any, &m, |m| {
                if !m.is_empty() {
                    m.remove(e.index(m.len()));
                }
            }),
            Mutation::Replace(m, e, v) => with_map(doc, any, &m, |m| {
                if !m.is_empty() {
                    let i = e.index(m.len());
                    m[i].1 = v;
                }
            }),
            Mutation::Rekey(m, e, k) => with_map(doc, any, &m, |m| {
                if !m.is_empty() {
                    let i = e.index(m.len());
                    m[i].0 = k;
                }
            }),
            Mutation::Duplicate(m, e) => with_map(doc, any, &m, |m| {
                if !m.is_empty() {
                    let entry = m[e.index(m.len())].clone();
                    m.push(entry);
                }
            }),
            Mutation::Nest(m, e, depth, as_array) => with_map(doc, any, &m, |m| {
                if !m.is_empty() {
                    let i = e.index(m.len());
                    let mut v = std::mem::replace(&mut m[i].1, Value::Nil);
                    for _ in 0..depth {
                        v = match as_array {
                            true => Value::Array(vec![v]),
                            false => Value::Map(vec![(Value::from("image"), v)]),
                        };
                    }
                    m[i].1 = v;
                }
            }),
            Mutation::Dtype(a, v) => with_map(doc, array, &a, |m| {
                if let Some(d) = get(m, "dtype") {
                    *d = v;
                }
            }),
            Mutation::Shape(a, s) => with_map(doc, array, &a, |m| {
                if let Some(d) = get(m, "shape") {
                    *d = Value::Array(s);
                }
            }),
            Mutation::Data(a, cut, tail) => with_map(doc, array, &a, |m| {
                if let Some(Value::Binary(b)) = get(m, "data") {
                    b.truncate(cut.index(b.len() + 1));
                    b.extend(tail);
                }
            }),
            Mutation::Poison(a, x) => with_map(doc, array, &a, |m| {
                let dtype = get(m, "dtype").and_then(|v| v.as_str()).map(str::to_string);
                let Some(Value::Binary(b)) = get(m, "data") else {
                    return;
                };
                match dtype.as_deref() {
                    Some("<f4") => b
                        .chunks_exact_mut(4)
                        .for_each(|c| c.copy_from_slice(&(x as f32).to_le_bytes())),
                    Some("<f8") => b
                        .chunks_exact_mut(8)
                        .for_each(|c| c.copy_from_slice(&x.to_le_bytes())),
                    _ => {}
                }
            }),
        }
    }
}

fn mutated() -> impl Strategy<Value = Value> {
    (libero(), vec(mutation(), 0..4)).prop_map(|(mut doc, mutations)| {
        for m in mutations {
            m.apply(&mut doc);
        }
        doc
    })
}

#[test]
fn arbitrary_msgpack_bytes() {
    run(
        "msgpack bytes",
        ARBITRARY_BYTES,
        vec(any::<u8>(), 0..256),
        |b| check_bytes(&b),
    );
}

#[test]
fn arbitrary_msgpack_documents() {
    run(
        "msgpack documents",
        ARBITRARY_DOCUMENTS,
        document(),
        |doc| {
            // Whatever was written reads back as written (these are well within the depth
            // bound); compared encoded, as NaN is not equal to itself.
            let bytes = msgpack::encode(&doc);
            let back = msgpack::decode(&bytes).map_err(|e| TestCaseError::fail(e.to_string()))?;
            prop_assert_eq!(msgpack::encode(&back), bytes);
            check(&doc)
        },
    );
}

#[test]
fn mutated_libero_observations() {
    let t = run("mutated LIBERO observations", MUTATED, mutated(), |doc| {
        let outcome = check(&doc)?;
        // Nesting past the reader's depth bound is refused as the body; otherwise the
        // wire form reads back to the same document.
        let bytes = msgpack::encode(&doc);
        match msgpack::decode(&bytes) {
            Ok(back) => prop_assert_eq!(msgpack::encode(&back), bytes),
            Err(e) => prop_assert!(e.to_string().contains("depth"), "{}", e),
        }
        Ok(outcome)
    });
    // The generator reaches both ends: valid observations the model runs, and refusals.
    assert!(t.accepted > 0 && t.decoder > 0, "{t:?}");
}

#[test]
fn damaged_libero_bytes() {
    let strategy = (libero(), damage());
    let t = run(
        "damaged LIBERO bytes",
        DAMAGED,
        strategy,
        |(doc, d): (Value, Damage)| check_bytes(&d.apply(msgpack::encode(&doc))),
    );
    assert!(t.accepted > 0 && t.decoder > 0, "{t:?}");
}

/// One long key over a map of many short ones, somewhere in a LIBERO observation or in
/// place of it: spelling out every leaf's path would cost the long key once per leaf, and
/// an error that quotes paths would quote it whole.
fn long_key_over_many_leaves() -> impl Strategy<Value = Value> {
    (
        libero(),
        1_000usize..20_000,
        vec(vec(any::<u8>(), 0..4), 50..400),
        any::<bool>(),
        prop::option::of(select(&["observation", "images", "rtc", ""][..])),
    )
        .prop_map(|(doc, len, leaves, replace, under)| {
            let long = "k".repeat(len);
            let leaves: Vec<(Value, Value)> = leaves
                .into_iter()
                .map(|k| (raw_str(&k), Value::Nil))
                .collect();
            let mut attack = Value::Map(vec![(Value::from(long), Value::Map(leaves))]);
            if let Some(key) = under {
                attack = Value::Map(vec![(Value::from(key), attack)]);
            }
            match (replace, doc) {
                (true, _) => attack,
                (false, Value::Map(mut m)) => {
                    m.push((Value::from("extra"), attack));
                    Value::Map(m)
                }
                (false, other) => other,
            }
        })
}

#[test]
fn long_keys_over_many_leaves_cost_their_bytes_once() {
    run(
        "long keys over many leaves",
        64,
        long_key_over_many_leaves(),
        |doc| {
            let result = mapping().request(&doc);
            if let Err(e) = &result {
                // Whatever the keys, an error stays a few lines long.
                let len = e.to_string().len();
                prop_assert!(len < 4096, "a {} byte error", len);
            }
            check(&doc)
        },
    );
}
