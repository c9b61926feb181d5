//! What `REDUCE`, `NEWOBJ` and `BUILD` make of the accepted globals, as data: a numpy
//! dtype (its type code and byte order), an array (dtype, shape, C-order bytes; protocol
//! 5's `_frombuffer` or the older `_reconstruct` then `BUILD`), a numpy scalar's number,
//! and a dataclass instance (`NEWOBJ` of the class with no arguments, `BUILD` with its
//! field dict). Anything else called or built is refused.
//!
//! Each looks at a fixed number of its arguments, in place: an argument tuple of a
//! million items, reduced a thousand times, costs no more than a short one.

use std::sync::Arc;

use super::read::{quoted, Vm};
use super::value::{Array, Id, Known, Node};
use super::PickleError;

/// numpy's type codes are a letter and a size (`u1`, `f4`, `U12`); longer ones are not
/// numbers or images.
const MAX_DTYPE_CODE: usize = 8;
/// numpy's own limit on an array's dimensions.
const MAX_DIMS: usize = 64;
/// numpy's byte orders: little, big, not applicable, native.
const ORDERS: &[char] = &['<', '>', '|', '='];

impl Vm<'_> {
    /// A tuple's items, borrowed.
    fn args(&self, tuple: Id) -> Result<&[Id], PickleError> {
        match &self.nodes[tuple] {
            Node::Tuple(v) => Ok(v),
            _ => Err(self.malformed("arguments that are not a tuple")),
        }
    }

    fn str_arg(&self, id: Id, what: &str) -> Result<&Arc<str>, PickleError> {
        match &self.nodes[id] {
            Node::Str(s) => Ok(s),
            _ => Err(self.malformed(format!("{what} is not a string"))),
        }
    }

    /// A dtype's type code, checked: ASCII letters and digits, short, perhaps after a
    /// byte order of its own.
    fn dtype_code(&self, id: Id) -> Result<Arc<str>, PickleError> {
        let s = self.str_arg(id, "a dtype's name")?;
        let code = s.strip_prefix(ORDERS).unwrap_or(s);
        if code.is_empty()
            || code.len() > MAX_DTYPE_CODE
            || !code.bytes().all(|b| b.is_ascii_alphanumeric())
        {
            return Err(self.malformed(format!("a dtype named {:?}", quoted(s))));
        }
        Ok(s.clone())
    }

    /// An array's dtype as numpy spells it: its byte order, then its type code.
    fn dtype(&self, id: Id) -> Result<String, PickleError> {
        match &self.nodes[id] {
            // A name that carries its own byte order keeps it.
            Node::Dtype { name, .. } if name.starts_with(ORDERS) => Ok(name.to_string()),
            Node::Dtype { name, order } => Ok(format!("{}{name}", order.map_or('=', char::from))),
            _ => Err(self.malformed("an array's dtype is not a numpy dtype")),
        }
    }

    fn shape(&self, id: Id) -> Result<Vec<usize>, PickleError> {
        let dims = match &self.nodes[id] {
            Node::Tuple(v) | Node::List(v) => v,
            Node::Int(n) => return Ok(vec![usize::try_from(*n).unwrap_or(usize::MAX)]),
            _ => return Err(self.malformed("an array's shape is not a tuple")),
        };
        if dims.len() > MAX_DIMS {
            return Err(self.malformed(format!(
                "an array of {} dimensions (numpy allows {MAX_DIMS})",
                dims.len()
            )));
        }
        dims.iter()
            .map(|&d| match self.nodes[d] {
                Node::Int(n) if n >= 0 => Ok(n as usize),
                _ => Err(self.malformed("an array's shape holds something not a size")),
            })
            .collect()
    }

    fn bytes(&self, id: Id) -> Result<bytes::Bytes, PickleError> {
        match &self.nodes[id] {
            // A view: cloning shares the input's bytes.
            Node::Bytes(b) => Ok(b.clone()),
            _ => Err(self.malformed("an array's data is not bytes")),
        }
    }

    fn array(&self, dtype: Id, shape: Id, data: Id) -> Result<Node, PickleError> {
        Ok(Node::Array(Arc::new(Array {
            dtype: self.dtype(dtype)?,
            shape: self.shape(shape)?,
            data: self.bytes(data)?,
        })))
    }

    pub(super) fn reduce(&mut self) -> Result<(), PickleError> {
        let args = self.pop()?;
        let callable = self.pop()?;
        let node = match (&self.nodes[callable], self.args(args)?) {
            (Node::Global(Known::Dtype), [name, ..]) => Node::Dtype {
                name: self.dtype_code(*name)?,
                order: None,
            },
            (Node::Global(Known::NdReconstruct), [cls, ..])
                if matches!(self.nodes[*cls], Node::Global(Known::NdArrayType)) =>
            {
                Node::EmptyArray
            }
            (Node::Global(Known::FromBuffer), &[buf, dtype, shape, order]) => {
                if &**self.str_arg(order, "an array's order")? != "C" {
                    return Err(self.malformed("a Fortran-order array"));
                }
                self.array(dtype, shape, buf)?
            }
            (Node::Global(Known::Scalar), &[dtype, data]) => {
                scalar(&self.dtype(dtype)?, &self.bytes(data)?)
                    .ok_or_else(|| self.malformed("a numpy scalar that is not a number"))?
            }
            (Node::Global(Known::Class(_)), _) => {
                return Err(self.malformed("a class called with arguments"))
            }
            _ => return Err(self.malformed("REDUCE of something that is not callable here")),
        };
        self.push(node)
    }

    pub(super) fn newobj(&mut self) -> Result<(), PickleError> {
        let args = self.pop()?;
        let cls = self.pop()?;
        match (&self.nodes[cls], self.args(args)?.is_empty()) {
            (&Node::Global(Known::Class(class)), true) => self.push(Node::Object {
                class,
                fields: None,
            }),
            _ => Err(self.malformed("NEWOBJ of something that is not an accepted class")),
        }
    }

    pub(super) fn build(&mut self) -> Result<(), PickleError> {
        let state = self.pop()?;
        let target = self.top()?;
        let built = match &self.nodes[target] {
            Node::Object {
                class,
                fields: None,
            } => {
                // A dataclass's state is its field dict (with slots: (None, slot dict)).
                let fields = match &self.nodes[state] {
                    Node::Dict(_) => state,
                    Node::Tuple(t) if t.len() == 2 && matches!(self.nodes[t[1]], Node::Dict(_)) => {
                        t[1]
                    }
                    _ => return Err(self.malformed("an object's state is not a dict")),
                };
                Node::Object {
                    class: *class,
                    fields: Some(fields),
                }
            }
            Node::Dtype { name, order: None } => {
                // (version, byte order, subarray, names, fields, elsize, alignment, flags)
                let order = match self.args(state)?.get(1) {
                    Some(&o) => match self.str_arg(o, "a dtype's byte order")?.as_bytes() {
                        &[b @ (b'<' | b'>' | b'|' | b'=')] => b,
                        _ => return Err(self.malformed("a dtype's byte order is not <, >, | or =")),
                    },
                    None => return Err(self.malformed("a dtype's state has no byte order")),
                };
                Node::Dtype {
                    name: name.clone(),
                    order: Some(order),
                }
            }
            Node::EmptyArray => {
                // (version, shape, dtype, is_fortran, raw bytes)
                let &[_, shape, dtype, fortran, data] = self.args(state)? else {
                    return Err(self.malformed("an array's state is not 5 items"));
                };
                if !matches!(self.nodes[fortran], Node::Bool(false) | Node::Int(0)) {
                    return Err(self.malformed("a Fortran-order array"));
                }
                self.array(dtype, shape, data)?
            }
            _ => return Err(self.malformed("BUILD of something that takes no state here")),
        };
        self.nodes[target] = built;
        Ok(())
    }
}

/// A numpy scalar's value from its dtype (a byte order, then a type code) and raw bytes.
fn scalar(dtype: &str, b: &[u8]) -> Option<Node> {
    let (order, kind) = match dtype.as_bytes() {
        [o @ (b'<' | b'>' | b'|' | b'='), ..] => (*o, &dtype[1..]),
        _ => return None,
    };
    let big = order == b'>';
    let f = |n: usize| -> Option<[u8; 8]> {
        let mut w = [0u8; 8];
        if b.len() != n {
            return None;
        }
        w[..n].copy_from_slice(b);
        if big {
            w[..n].reverse();
        }
        Some(w)
    };
    Some(match kind {
        "f8" => Node::Float(f64::from_le_bytes(f(8)?)),
        "f4" => Node::Float(f32::from_le_bytes(f(4)?[..4].try_into().ok()?) as f64),
        "i8" => Node::Int(i64::from_le_bytes(f(8)?)),
        "i4" => Node::Int(i32::from_le_bytes(f(4)?[..4].try_into().ok()?) as i64),
        "u1" => Node::Int(*b.first().filter(|_| b.len() == 1)? as i64),
        "b1" => Node::Bool(*b.first().filter(|_| b.len() == 1)? != 0),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::scalar;
    use crate::transport::grpc::lerobot::pickle::value::Node;

    #[test]
    fn a_scalar_of_any_dtype_string_is_a_number_or_refused() {
        assert_eq!(scalar("<f8", &1.5f64.to_le_bytes()), Some(Node::Float(1.5)));
        assert_eq!(scalar(">i4", &7i32.to_be_bytes()), Some(Node::Int(7)));
        // What used to split inside a character or an empty string.
        for bad in ["", "é", "<", "éf8", "<f8é", "?f8"] {
            assert_eq!(scalar(bad, &[0; 8]), None, "{bad:?}");
        }
    }
}
