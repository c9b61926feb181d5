//! What `REDUCE`, `NEWOBJ` and `BUILD` make of the accepted globals, as data: a numpy
//! dtype (its name and byte order), an array (dtype, shape, C-order bytes; protocol 5's
//! `_frombuffer` or the older `_reconstruct` then `BUILD`), a numpy scalar's number, and a
//! dataclass instance (`NEWOBJ` of the class with no arguments, `BUILD` with its field
//! dict). Anything else called or built is refused.

use super::read::Vm;
use super::value::{Array, Id, Known, Node};
use super::PickleError;

impl Vm<'_> {
    pub(super) fn args(&self, tuple: Id) -> Result<Vec<Id>, PickleError> {
        match &self.nodes[tuple] {
            Node::Tuple(v) => Ok(v.clone()),
            _ => Err(self.malformed("arguments that are not a tuple")),
        }
    }

    pub(super) fn string(&self, id: Id, what: &str) -> Result<String, PickleError> {
        match &self.nodes[id] {
            Node::Str(s) => Ok(s.clone()),
            _ => Err(self.malformed(format!("{what} is not a string"))),
        }
    }

    pub(super) fn dtype(&self, id: Id) -> Result<String, PickleError> {
        match &self.nodes[id] {
            Node::Dtype { name, order } => Ok(match (order.as_deref(), name.as_bytes()) {
                // A name that carries its own byte order keeps it.
                (_, [b'<' | b'>' | b'|' | b'=', ..]) => name.clone(),
                (Some(o), _) => format!("{o}{name}"),
                (None, _) => format!("={name}"),
            }),
            _ => Err(self.malformed("an array's dtype is not a numpy dtype")),
        }
    }

    pub(super) fn shape(&self, id: Id) -> Result<Vec<usize>, PickleError> {
        let dims = match &self.nodes[id] {
            Node::Tuple(v) | Node::List(v) => v,
            Node::Int(n) => return Ok(vec![usize::try_from(*n).unwrap_or(usize::MAX)]),
            _ => return Err(self.malformed("an array's shape is not a tuple")),
        };
        dims.iter()
            .map(|&d| match self.nodes[d] {
                Node::Int(n) if n >= 0 => Ok(n as usize),
                _ => Err(self.malformed("an array's shape holds something not a size")),
            })
            .collect()
    }

    pub(super) fn bytes(&self, id: Id) -> Result<Vec<u8>, PickleError> {
        match &self.nodes[id] {
            Node::Bytes(b) => Ok(b.clone()),
            _ => Err(self.malformed("an array's data is not bytes")),
        }
    }

    pub(super) fn reduce(&mut self) -> Result<(), PickleError> {
        let args = self.pop()?;
        let callable = self.pop()?;
        let args = self.args(args)?;
        let node = match (&self.nodes[callable], args.as_slice()) {
            (Node::Global(Known::Dtype), [name, ..]) => Node::Dtype {
                name: self.string(*name, "a dtype's name")?,
                order: None,
            },
            (Node::Global(Known::NdReconstruct), [cls, ..])
                if matches!(self.nodes[*cls], Node::Global(Known::NdArrayType)) =>
            {
                Node::EmptyArray
            }
            (Node::Global(Known::FromBuffer), [buf, dtype, shape, order]) => {
                if self.string(*order, "an array's order")? != "C" {
                    return Err(self.malformed("a Fortran-order array"));
                }
                Node::Array(Array {
                    dtype: self.dtype(*dtype)?,
                    shape: self.shape(*shape)?,
                    data: self.bytes(*buf)?,
                })
            }
            (Node::Global(Known::Scalar), [dtype, data]) => {
                scalar(&self.dtype(*dtype)?, &self.bytes(*data)?)
                    .ok_or_else(|| self.malformed("a numpy scalar that is not a number"))?
            }
            (Node::Global(Known::Class(_)), _) => {
                return Err(self.malformed("a class called with arguments"))
            }
            _ => return Err(self.malformed("REDUCE of something that is not callable here")),
        };
        self.push(node);
        Ok(())
    }

    pub(super) fn newobj(&mut self) -> Result<(), PickleError> {
        let args = self.pop()?;
        let cls = self.pop()?;
        match (&self.nodes[cls], self.args(args)?.is_empty()) {
            (&Node::Global(Known::Class(class)), true) => {
                self.push(Node::Object {
                    class,
                    fields: None,
                });
                Ok(())
            }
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
                    Some(&o) => self.string(o, "a dtype's byte order")?,
                    None => return Err(self.malformed("a dtype's state has no byte order")),
                };
                Node::Dtype {
                    name: name.clone(),
                    order: Some(order),
                }
            }
            Node::EmptyArray => {
                // (version, shape, dtype, is_fortran, raw bytes)
                let s = self.args(state)?;
                let [_, shape, dtype, fortran, data] = s[..] else {
                    return Err(self.malformed("an array's state is not 5 items"));
                };
                if !matches!(self.nodes[fortran], Node::Bool(false) | Node::Int(0)) {
                    return Err(self.malformed("a Fortran-order array"));
                }
                Node::Array(Array {
                    dtype: self.dtype(dtype)?,
                    shape: self.shape(shape)?,
                    data: self.bytes(data)?,
                })
            }
            _ => return Err(self.malformed("BUILD of something that takes no state here")),
        };
        self.nodes[target] = built;
        Ok(())
    }
}

/// A numpy scalar's value from its dtype and raw bytes.
fn scalar(dtype: &str, b: &[u8]) -> Option<Node> {
    let (order, kind) = dtype.split_at(1);
    let big = order == ">";
    let f = |n: usize| -> Option<[u8; 8]> {
        let mut w = [0u8; 8];
        if b.len() != n {
            return None;
        }
        if big {
            w[..n].copy_from_slice(&b.iter().rev().copied().collect::<Vec<_>>());
        } else {
            w[..n].copy_from_slice(b);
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
