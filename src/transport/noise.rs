//! A request's initial noise (the flow-matching sampler's x_1) as each transport's body
//! carries it: a JSON array, flat or nested, and msgpack's numpy array or (nested) list.
//! gRPC's `repeated float` needs no reader. The shape is checked against the model by the
//! engine ([`RequestNoise::check`]); here only the form: numbers, rows of one length.
//!
//! What is built is one `Vec<f32>` of the values sent, never a vector per row, so it is
//! bounded by the body limit (a JSON number takes at least 2 bytes for its 4; msgpack's
//! values are already bounded by its element cap, and a numpy array must be float32 or
//! float64).

use rmpv::Value;
use serde::de::{DeserializeSeed, Deserializer, Error as _, SeqAccess, Visitor};
use serde::Deserialize;
use std::fmt;

use super::convert::{invalid, Dtype};
use super::msgpack;
use crate::engine::{EngineError, RequestNoise};

/// The JSON body's `noise`: `[[f32; D]; H]` or the flat `[f32; H * D]`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseField(pub RequestNoise);

impl<'de> Deserialize<'de> for NoiseField {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_seq(Rows).map(NoiseField)
    }
}

struct Rows;

/// What one element of the outer array was.
enum Item {
    Number,
    Row(usize),
}

impl<'de> Visitor<'de> for Rows {
    type Value = RequestNoise;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of numbers, or an array of rows of numbers")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<RequestNoise, A::Error> {
        let mut values = Vec::new();
        let (mut numbers, mut rows, mut columns) = (0usize, 0usize, None);
        while let Some(item) = seq.next_element_seed(ItemSeed(&mut values))? {
            match item {
                Item::Number => numbers += 1,
                Item::Row(n) => {
                    if columns.is_some_and(|c| c != n) {
                        return Err(A::Error::custom(format!(
                            "row {rows} has {n} values, the rows before it {}",
                            columns.unwrap_or(0)
                        )));
                    }
                    columns = Some(n);
                    rows += 1;
                }
            }
            if numbers > 0 && rows > 0 {
                return Err(A::Error::custom("mixes numbers and rows"));
            }
        }
        Ok(RequestNoise {
            values,
            shape: columns.map(|c| [rows, c]),
        })
    }
}

/// One element of the outer array, its numbers pushed onto the one vector.
struct ItemSeed<'a>(&'a mut Vec<f32>);

impl<'de> DeserializeSeed<'de> for ItemSeed<'_> {
    type Value = Item;

    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Item, D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for ItemSeed<'_> {
    type Value = Item;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a number or a row of numbers")
    }

    fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<Item, E> {
        self.0.push(v as f32);
        Ok(Item::Number)
    }

    fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Item, E> {
        self.visit_f64(v as f64)
    }

    fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Item, E> {
        self.visit_f64(v as f64)
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Item, A::Error> {
        let mut n = 0;
        while let Some(v) = seq.next_element::<f32>()? {
            self.0.push(v);
            n += 1;
        }
        Ok(Item::Row(n))
    }
}

/// The observation dict's top-level `noise` (openpi websocket, msgpack bodies): a numpy
/// array of float32 or float64, `(H, D)` or flat, or a list of numbers or of rows of
/// numbers; None when absent or nil.
pub fn from_msgpack(obs: &Value) -> Result<Option<RequestNoise>, EngineError> {
    const FIELD: &str = "noise";
    let v = match msgpack::top_entry(obs, FIELD) {
        None | Some(Value::Nil) => return Ok(None),
        Some(v) => v,
    };
    if msgpack::is_ndarray(v) {
        let arr = msgpack::ndarray(v, FIELD)?;
        if !matches!(arr.dtype, Dtype::F32 | Dtype::F64) {
            return Err(invalid(
                format!("{FIELD}.dtype"),
                format!("expected float32 or float64, got {:?}", arr.dtype),
            ));
        }
        let shape = match arr.shape[..] {
            [_] => None,
            [rows, columns] => Some([rows, columns]),
            _ => {
                return Err(invalid(
                    format!("{FIELD}.shape"),
                    format!(
                        "expected (action_horizon, action_dim) without a batch axis, or a \
                         flat array; got shape {:?}",
                        arr.shape
                    ),
                ))
            }
        };
        let values = arr.view(FIELD)?.to_f32();
        return Ok(Some(RequestNoise { values, shape }));
    }
    let Value::Array(items) = v else {
        return Err(invalid(
            FIELD,
            "expected a numpy array, or a list of numbers or of rows of numbers",
        ));
    };
    let number = |x: &Value| x.as_f64().map(|f| f as f32);
    if items.iter().all(|x| !matches!(x, Value::Array(_))) {
        let values = items.iter().map(number).collect::<Option<Vec<f32>>>();
        let values = values.ok_or_else(|| invalid(FIELD, "expected numbers"))?;
        return Ok(Some(RequestNoise {
            values,
            shape: None,
        }));
    }
    let columns = match &items[0] {
        Value::Array(row) => row.len(),
        _ => 0,
    };
    // Grown value by value: rows times the first row's length would trust two lengths
    // the client sent (50,000 empty rows under one of 50,000 values fit the element cap).
    let mut values = Vec::new();
    for (i, row) in items.iter().enumerate() {
        let field = format!("{FIELD}[{i}]");
        let Value::Array(row) = row else {
            return Err(invalid(
                field,
                "expected a row of numbers (the list mixes them)",
            ));
        };
        if row.len() != columns {
            return Err(invalid(
                field,
                format!("has {} values, row 0 has {columns}", row.len()),
            ));
        }
        for x in row {
            values.push(number(x).ok_or_else(|| invalid(&field, "expected numbers"))?);
        }
    }
    Ok(Some(RequestNoise {
        values,
        shape: Some([items.len(), columns]),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn json(text: &str) -> Result<RequestNoise, String> {
        serde_json::from_str::<NoiseField>(text)
            .map(|n| n.0)
            .map_err(|e| e.to_string())
    }

    #[test]
    fn json_noise_is_flat_or_rows_of_one_length() {
        let flat = json("[1, -2.5, 3e0]").unwrap();
        assert_eq!(flat.values, [1.0, -2.5, 3.0]);
        assert_eq!(flat.shape, None);
        let rows = json("[[1, 2, 3], [4, 5, 6]]").unwrap();
        assert_eq!(rows.values, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(rows.shape, Some([2, 3]));
        assert_eq!(json("[[]]").unwrap().shape, Some([1, 0]));
        assert!(json("[[1, 2], [3]]").unwrap_err().contains("row 1 has 1"));
        assert!(json("[1, [2]]").unwrap_err().contains("mixes"));
        assert!(json("[[1], 2]").unwrap_err().contains("mixes"));
        assert!(json("[\"a\"]").is_err());
        assert!(json("[[1, \"a\"]]").is_err());
        assert!(json("[[[1]]]").is_err());
        assert!(json("3").is_err());
        // Past f32's range is infinite: the engine's check refuses it.
        assert!(json("[1e39]").unwrap().values[0].is_infinite());
    }

    fn obs(noise: Value) -> Value {
        msgpack::str_map([("prompt", Value::from("x")), ("noise", noise)])
    }

    #[test]
    fn msgpack_noise_is_a_float_array_or_a_list() {
        let none = msgpack::str_map([("prompt", Value::from("x"))]);
        assert_eq!(from_msgpack(&none).unwrap(), None);
        assert_eq!(from_msgpack(&obs(Value::Nil)).unwrap(), None);
        let arr = msgpack::f32_array(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[2, 3]);
        let n = from_msgpack(&obs(arr)).unwrap().unwrap();
        assert_eq!((n.values.len(), n.shape), (6, Some([2, 3])));
        let flat = msgpack::f32_array(&[1.0, 2.0], &[2]);
        assert_eq!(from_msgpack(&obs(flat)).unwrap().unwrap().shape, None);
        let batched = msgpack::f32_array(&[1.0, 2.0], &[1, 1, 2]);
        let e = from_msgpack(&obs(batched)).unwrap_err().to_string();
        assert!(e.contains("noise.shape") && e.contains("batch"), "{e}");
        let list = |rows: Vec<Vec<f64>>| {
            Value::Array(
                rows.into_iter()
                    .map(|r| Value::Array(r.into_iter().map(Value::F64).collect()))
                    .collect(),
            )
        };
        let n = from_msgpack(&obs(list(vec![vec![1.0, 2.0], vec![3.0, 4.0]])))
            .unwrap()
            .unwrap();
        assert_eq!(
            (n.values, n.shape),
            (vec![1.0, 2.0, 3.0, 4.0], Some([2, 2]))
        );
        let e = from_msgpack(&obs(list(vec![vec![1.0, 2.0], vec![3.0]])))
            .unwrap_err()
            .to_string();
        assert!(e.contains("noise[1]"), "{e}");
        let flat = Value::Array(vec![Value::from(1), Value::F32(f32::NAN)]);
        let n = from_msgpack(&obs(flat)).unwrap().unwrap();
        assert_eq!((n.values.len(), n.shape), (2, None));
        let words = Value::Array(vec![Value::from("a")]);
        assert!(from_msgpack(&obs(words))
            .unwrap_err()
            .to_string()
            .contains("noise"));
        let e = from_msgpack(&obs(Value::from("a")))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("invalid noise:"), "{e}");
    }
}
