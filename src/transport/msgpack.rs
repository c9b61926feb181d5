//! openpi's msgpack-numpy form over `rmpv`: a numpy array is a map whose keys are msgpack
//! *bin* `__ndarray__`, `data`, `dtype`, `shape`; ordinary keys are str.

use rmpv::Value;

use super::convert::{invalid, ArrayView, Dtype};
use crate::engine::EngineError;

/// Nesting deeper than this is rejected: an observation is a few levels deep at most, and
/// the bound keeps a hostile body from exhausting the stack.
const MAX_DEPTH: usize = 32;

/// Elements (values, keys, array items) a document may hold. An observation has a few
/// dozen; the bound matters because one byte of msgpack (a nil) becomes a 32-byte
/// `Value`, so a 16 MB body of nils would take half a gigabyte to build.
const MAX_ELEMENTS: usize = 100_000;

/// Counts the elements of `bytes` from their markers alone, without building any, and
/// refuses a document with more than `max`.
fn count_elements(bytes: &[u8], max: usize) -> Result<(), String> {
    use rmp::Marker;
    let mut at = 0usize;
    // Elements still to read: the document, then each container's items as opened.
    let mut pending: u64 = 1;
    let mut seen = 0usize;
    let take = |at: &mut usize, n: usize| -> Result<u64, String> {
        let b = bytes
            .get(*at..*at + n)
            .ok_or_else(|| "ends inside a value".to_string())?;
        *at += n;
        Ok(b.iter().fold(0u64, |v, &x| v << 8 | x as u64))
    };
    while pending > 0 {
        pending -= 1;
        seen += 1;
        if seen > max {
            return Err(format!("more than {max} elements"));
        }
        let marker = Marker::from_u8(take(&mut at, 1)? as u8);
        let skip = match marker {
            Marker::FixPos(_) | Marker::FixNeg(_) | Marker::Null | Marker::True | Marker::False => {
                0
            }
            Marker::U8 | Marker::I8 => 1,
            Marker::U16 | Marker::I16 => 2,
            Marker::U32 | Marker::I32 | Marker::F32 => 4,
            Marker::U64 | Marker::I64 | Marker::F64 => 8,
            Marker::FixStr(n) => n as u64,
            Marker::Str8 | Marker::Bin8 => take(&mut at, 1)?,
            Marker::Str16 | Marker::Bin16 => take(&mut at, 2)?,
            Marker::Str32 | Marker::Bin32 => take(&mut at, 4)?,
            Marker::FixExt1 => 2,
            Marker::FixExt2 => 3,
            Marker::FixExt4 => 5,
            Marker::FixExt8 => 9,
            Marker::FixExt16 => 17,
            Marker::Ext8 => take(&mut at, 1)? + 1,
            Marker::Ext16 => take(&mut at, 2)? + 1,
            Marker::Ext32 => take(&mut at, 4)? + 1,
            Marker::FixArray(n) => {
                pending += n as u64;
                0
            }
            Marker::Array16 => {
                pending += take(&mut at, 2)?;
                0
            }
            Marker::Array32 => {
                pending += take(&mut at, 4)?;
                0
            }
            Marker::FixMap(n) => {
                pending += 2 * n as u64;
                0
            }
            Marker::Map16 => {
                pending += 2 * take(&mut at, 2)?;
                0
            }
            Marker::Map32 => {
                pending += 2 * take(&mut at, 4)?;
                0
            }
            Marker::Reserved => return Err("a reserved marker (0xc1)".into()),
        };
        at = at
            .checked_add(skip as usize)
            .filter(|&end| end <= bytes.len())
            .ok_or_else(|| "ends inside a value".to_string())?;
    }
    Ok(())
}

/// Decodes one msgpack document; trailing bytes are an error.
pub fn decode(bytes: &[u8]) -> Result<Value, EngineError> {
    count_elements(bytes, MAX_ELEMENTS)
        .map_err(|e| invalid("body", format!("malformed msgpack: {e}")))?;
    let mut rd = bytes;
    let value = rmpv::decode::read_value_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| invalid("body", format!("malformed msgpack: {e}")))?;
    if !rd.is_empty() {
        return Err(invalid(
            "body",
            format!("malformed msgpack: {} bytes after the value", rd.len()),
        ));
    }
    Ok(value)
}

pub fn encode(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, value).expect("writing to a Vec cannot fail");
    out
}

/// A map key as text, whether the writer used str or bin.
fn key_str(k: &Value) -> Option<&str> {
    match k {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

fn entry<'a>(map: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    map.iter()
        .find(|(k, _)| key_str(k) == Some(key))
        .map(|(_, v)| v)
}

/// The value of `map`'s own key `key` (str or bin), not looked for in nested maps; None
/// when `map` is not a map or has no such key.
pub fn top_entry<'a>(map: &'a Value, key: &str) -> Option<&'a Value> {
    match map {
        Value::Map(m) => entry(m, key),
        _ => None,
    }
}

/// An array of the msgpack-numpy map form: its dtype and shape decoded, its bytes
/// borrowed from the message.
#[derive(Debug, Clone)]
pub struct NdArray<'a> {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: &'a [u8],
}

impl NdArray<'_> {
    pub fn view(&self, field: &str) -> Result<ArrayView<'_>, EngineError> {
        ArrayView::new(self.dtype, &self.shape, self.data, field)
    }
}

/// Whether `v` is a msgpack-numpy array map (keys read as str or bin).
pub fn is_ndarray(v: &Value) -> bool {
    matches!(v, Value::Map(m) if entry(m, "__ndarray__").is_some())
}

/// `v` as an array; `field` names it in errors.
pub fn ndarray<'a>(v: &'a Value, field: &str) -> Result<NdArray<'a>, EngineError> {
    let Value::Map(m) = v else {
        return Err(invalid(field, "expected a numpy array"));
    };
    if entry(m, "__ndarray__").is_none() {
        return Err(invalid(
            field,
            "expected a numpy array (a map with `__ndarray__`)",
        ));
    }
    let data = match entry(m, "data") {
        Some(Value::Binary(b)) => b.as_slice(),
        _ => return Err(invalid(format!("{field}.data"), "expected bytes")),
    };
    let dtype = match entry(m, "dtype") {
        Some(Value::String(s)) => s.as_str().unwrap_or(""),
        _ => return Err(invalid(format!("{field}.dtype"), "expected a string")),
    };
    let dtype = Dtype::parse(dtype, field)?;
    let shape = match entry(m, "shape") {
        Some(Value::Array(dims)) => dims
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| invalid(format!("{field}.shape"), "expected non-negative integers"))?,
        _ => {
            return Err(invalid(
                format!("{field}.shape"),
                "expected an array of integers",
            ))
        }
    };
    let arr = NdArray { dtype, shape, data };
    arr.view(field)?;
    Ok(arr)
}

/// A float vector from a numpy array, a numpy scalar or a msgpack array of numbers.
pub fn floats(v: &Value, field: &str) -> Result<Vec<f32>, EngineError> {
    if is_ndarray(v) {
        let arr = ndarray(v, field)?;
        return Ok(arr.view(field)?.to_f32());
    }
    let number = |x: &Value| -> Option<f32> {
        x.as_f64()
            .or_else(|| x.as_i64().map(|i| i as f64))
            .or_else(|| x.as_u64().map(|u| u as f64))
            .map(|f| f as f32)
    };
    match v {
        Value::Array(items) => items
            .iter()
            .map(number)
            .collect::<Option<Vec<f32>>>()
            .ok_or_else(|| invalid(field, "expected numbers")),
        Value::Map(m) if entry(m, "__npgeneric__").is_some() => entry(m, "data")
            .and_then(number)
            .map(|f| vec![f])
            .ok_or_else(|| invalid(field, "expected a numeric numpy scalar")),
        other => number(other)
            .map(|f| vec![f])
            .ok_or_else(|| invalid(field, "expected a numeric array")),
    }
}

/// A float32 array in msgpack-numpy form, keys as bin in numpy's order.
pub fn f32_array(values: &[f32], shape: &[usize]) -> Value {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// An array of non-negative integers (a shape).
pub fn uint_array(values: &[usize]) -> Value {
    Value::Array(values.iter().map(|&v| Value::from(v)).collect())
}

/// A map with str keys.
pub fn str_map<const N: usize>(entries: [(&str, Value); N]) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    )
}

/// Longest key text an error message quotes; a longer key is cut with `...`.
const SHOWN_KEY_BYTES: usize = 64;
/// Keys an error message lists at most.
const LISTED_KEYS: usize = 20;

/// Whether `v` is a map of observation keys (not an array, nor a numpy scalar).
fn is_branch(v: &Value) -> bool {
    matches!(v, Value::Map(m) if !is_ndarray(v) && entry(m, "__npgeneric__").is_none())
}

/// The value named `path` (`a/b`): openpi's nested ALOHA `images` map and LIBERO's
/// literal `observation/image` keys meet in one namespace, so `a/b` is found as the key
/// `a/b`, or as `b` inside `a`, the first in document order. Arrays and numpy scalars
/// are leaves.
///
/// Only keys that are a prefix of `path` are followed, and no path is ever built, so the
/// work is the document's size times `path`'s length, whatever the keys are: spelling
/// out every leaf's full path instead costs one long key times every leaf below it.
pub fn lookup<'a>(v: &'a Value, path: &str) -> Option<&'a Value> {
    lookup_in(v, path, true)
}

fn lookup_in<'a>(v: &'a Value, path: &str, top: bool) -> Option<&'a Value> {
    let Value::Map(m) = v else { return None };
    if !is_branch(v) {
        return None;
    }
    for (k, child) in m {
        let Some(k) = key_str(k) else { continue };
        let found = if k == path && !is_branch(child) {
            Some(child)
        } else if top && k.is_empty() {
            // An empty key at the top adds nothing to its children's paths.
            lookup_in(child, path, true)
        } else {
            path.strip_prefix(k)
                .and_then(|rest| rest.strip_prefix('/'))
                .and_then(|rest| lookup_in(child, rest, false))
        };
        if found.is_some() {
            return found;
        }
    }
    None
}

/// `key` as an error message quotes it: whole when short, else its first
/// [`SHOWN_KEY_BYTES`] bytes (at a character boundary) and `...`.
pub fn shown(key: &str) -> String {
    if key.len() <= SHOWN_KEY_BYTES {
        return key.to_string();
    }
    let mut end = SHOWN_KEY_BYTES;
    while !key.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}...", &key[..end])
}

/// The first [`LISTED_KEYS`] leaf paths of `v` in document order, each cut as [`shown`]
/// cuts a key, and `...` when there are more: what an error lists of a document it
/// could not use, in bounded time and bytes whatever the document's keys.
pub fn listed_keys(v: &Value) -> Vec<String> {
    let mut out = Vec::new();
    list_into(v, String::new(), &mut out);
    if out.len() > LISTED_KEYS {
        out.truncate(LISTED_KEYS);
        out.push("...".into());
    }
    out
}

fn list_into(v: &Value, prefix: String, out: &mut Vec<String>) {
    let Value::Map(m) = v else { return };
    for (k, child) in m {
        // One past the limit tells the caller there are more.
        if out.len() > LISTED_KEYS {
            return;
        }
        let Some(k) = key_str(k) else { continue };
        let path = if prefix.is_empty() {
            shown(k)
        } else if prefix.len() >= SHOWN_KEY_BYTES {
            // Already cut: the rest of the path would not be shown anyway.
            prefix.clone()
        } else {
            shown(&format!("{prefix}/{}", shown(k)))
        };
        if is_branch(child) {
            list_into(child, path, out);
        } else {
            out.push(path);
        }
    }
}

#[cfg(test)]
#[path = "msgpack_tests.rs"]
mod tests;
