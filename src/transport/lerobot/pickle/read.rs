//! A pickle reader that runs nothing: it interprets the opcodes of protocols 2 to 5 into
//! a value tree, and resolves a global only when it is on an allow-list that the caller
//! gives, as data (a numpy array is its dtype, shape and bytes, a dataclass instance its
//! class name and field map). Any other global, and the opcodes that would call or look
//! up arbitrary objects (`INST`, `OBJ`, `EXT*`, persistent ids, out-of-band buffers), are
//! refused with an error naming them.
//!
//! Why not a crate: serde-pickle, the maintained one, drops a class's name at `NEWOBJ`
//! and a numpy dtype's name at `REDUCE`, so it can neither tell a `TimedObservation` from
//! any other object nor a `uint8` image from an `int8` one; the pickle readers that keep
//! them are 0.0.x releases.
//!
//! Objects live in an arena owned by one read, values are indices into it: the memo and
//! the stack share objects as Python's do (a dict memoised before its items are set is
//! the same dict), a self-referencing list costs nothing, and everything is freed
//! together. Every opcode reads at least one byte and makes at most one node, so a read
//! holds at most a small multiple of its input.

use std::collections::HashMap;

/// Why a pickle was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PickleError {
    #[error("the pickle ends early (at byte {0})")]
    Truncated(usize),
    #[error("the pickle names the global `{0}`, which this server does not accept")]
    Global(String),
    #[error("opcode {name} at byte {at} is not accepted")]
    Opcode { name: String, at: usize },
    #[error("malformed pickle at byte {at}: {message}")]
    Malformed { at: usize, message: String },
}

/// A global the caller accepts, resolved to what it stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Known {
    /// A class instantiated by `NEWOBJ` with no arguments and filled by `BUILD` with its
    /// field dict (what pickle does for a dataclass); the index is the caller's.
    Class(usize),
    /// `numpy.core.multiarray._reconstruct` (the array's protocol-2 to -4 form).
    NdReconstruct,
    /// `numpy.ndarray`, the first argument of `_reconstruct`.
    NdArrayType,
    /// `numpy.dtype`.
    Dtype,
    /// `numpy.core.numeric._frombuffer` (protocol 5).
    FromBuffer,
    /// `numpy.core.multiarray.scalar` (a numpy scalar).
    Scalar,
}

/// numpy's globals under both of their module names (numpy 2 moved `core` to `_core`).
pub fn numpy_global(module: &str, name: &str) -> Option<Known> {
    let core = module
        .strip_prefix("numpy._core.")
        .or_else(|| module.strip_prefix("numpy.core."));
    Some(match (core, module, name) {
        (Some("multiarray"), _, "_reconstruct") => Known::NdReconstruct,
        (Some("multiarray"), _, "scalar") => Known::Scalar,
        (Some("numeric"), _, "_frombuffer") => Known::FromBuffer,
        (_, "numpy", "ndarray") => Known::NdArrayType,
        (_, "numpy", "dtype") => Known::Dtype,
        _ => return None,
    })
}

/// A numpy array: its dtype as numpy spells it (`|u1`, `<f4`), shape and raw C-order bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

/// An index into a read's arena.
pub type Id = usize;

/// What one read produced.
#[derive(Debug, Clone, PartialEq)]
pub enum Node {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Id>),
    List(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    /// An instance of an accepted class; `fields` is its dict once `BUILD` gave it one.
    Object {
        class: usize,
        fields: Option<Id>,
    },
    Array(Array),
    /// An accepted global itself (a class or function not applied yet).
    Global(Known),
    /// A numpy dtype: its name (`u1`) and, after `BUILD`, its byte order.
    Dtype {
        name: String,
        order: Option<String>,
    },
    /// `_reconstruct`'s empty array, waiting for `BUILD` to give it its contents.
    EmptyArray,
    /// The stack marker (never in a finished value).
    Mark,
}

/// The value tree of one pickle.
#[derive(Debug)]
pub struct Pickle {
    nodes: Vec<Node>,
    pub root: Id,
}

impl Pickle {
    pub fn node(&self, id: Id) -> &Node {
        &self.nodes[id]
    }
}

/// Reads one pickle; `resolve` maps a global's module and name to what it stands for, or
/// refuses it (None). Bytes after `STOP` are refused too.
pub fn read(
    bytes: &[u8],
    resolve: &dyn Fn(&str, &str) -> Option<Known>,
) -> Result<Pickle, PickleError> {
    let mut vm = Vm {
        input: bytes,
        pos: 0,
        nodes: Vec::new(),
        stack: Vec::new(),
        memo: HashMap::new(),
        resolve,
    };
    let root = vm.run()?;
    if vm.pos != bytes.len() {
        return Err(vm.malformed(format!("{} bytes after STOP", bytes.len() - vm.pos)));
    }
    Ok(Pickle {
        nodes: vm.nodes,
        root,
    })
}

struct Vm<'a> {
    input: &'a [u8],
    pos: usize,
    nodes: Vec<Node>,
    stack: Vec<Id>,
    memo: HashMap<u64, Id>,
    resolve: &'a dyn Fn(&str, &str) -> Option<Known>,
}

/// Opcodes by name, for errors.
fn opcode_name(op: u8) -> String {
    let name = match op {
        b'c' => "GLOBAL",
        b'i' => "INST",
        b'o' => "OBJ",
        b'P' => "PERSID",
        b'Q' => "BINPERSID",
        0x82..=0x84 => "EXT",
        0x92 => "NEWOBJ_EX",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        b'0'..=b'z' => return format!("'{}' (protocol 0 or 1)", op as char),
        _ => return format!("0x{op:02x}"),
    };
    name.to_string()
}

impl Vm<'_> {
    fn malformed(&self, message: impl Into<String>) -> PickleError {
        PickleError::Malformed {
            at: self.pos,
            message: message.into(),
        }
    }

    fn take(&mut self, n: usize) -> Result<&[u8], PickleError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.input.len())
            .ok_or(PickleError::Truncated(self.input.len()))?;
        let s = &self.input[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }

    fn le<const N: usize>(&mut self) -> Result<[u8; N], PickleError> {
        Ok(self.take(N)?.try_into().expect("N bytes"))
    }

    /// A length prefix of `N` bytes, checked against what is left of the input.
    fn len<const N: usize>(&mut self) -> Result<usize, PickleError> {
        let mut b = [0u8; 8];
        b[..N].copy_from_slice(&self.le::<N>()?);
        let n = u64::from_le_bytes(b);
        if n > (self.input.len() - self.pos) as u64 {
            return Err(PickleError::Truncated(self.input.len()));
        }
        Ok(n as usize)
    }

    fn push(&mut self, node: Node) {
        self.nodes.push(node);
        self.stack.push(self.nodes.len() - 1);
    }

    fn pop(&mut self) -> Result<Id, PickleError> {
        match self.stack.pop() {
            Some(id) if !matches!(self.nodes[id], Node::Mark) => Ok(id),
            _ => Err(self.malformed("stack underflow")),
        }
    }

    fn top(&self) -> Result<Id, PickleError> {
        match self.stack.last() {
            Some(&id) if !matches!(self.nodes[id], Node::Mark) => Ok(id),
            _ => Err(self.malformed("stack underflow")),
        }
    }

    /// Everything above the topmost mark, the mark removed.
    fn pop_mark(&mut self) -> Result<Vec<Id>, PickleError> {
        let at = self
            .stack
            .iter()
            .rposition(|&id| matches!(self.nodes[id], Node::Mark))
            .ok_or_else(|| self.malformed("no MARK on the stack"))?;
        let items = self.stack.split_off(at + 1);
        self.stack.pop();
        Ok(items)
    }

    fn text(&mut self, n: usize) -> Result<String, PickleError> {
        let b = self.take(n)?.to_vec();
        String::from_utf8(b).map_err(|_| self.malformed("a string that is not UTF-8"))
    }

    fn str_of(&self, id: Id) -> Result<&str, PickleError> {
        match &self.nodes[id] {
            Node::Str(s) => Ok(s),
            _ => Err(self.malformed("STACK_GLOBAL needs two strings")),
        }
    }

    fn global(&mut self, module: &str, name: &str) -> Result<(), PickleError> {
        let known = (self.resolve)(module, name)
            .ok_or_else(|| PickleError::Global(format!("{module}.{name}")))?;
        self.push(Node::Global(known));
        Ok(())
    }

    fn memo_put(&mut self, key: u64) -> Result<(), PickleError> {
        let id = self.top()?;
        self.memo.insert(key, id);
        Ok(())
    }

    fn memo_get(&mut self, key: u64) -> Result<(), PickleError> {
        let id = *self
            .memo
            .get(&key)
            .ok_or_else(|| self.malformed(format!("memo {key} was never stored")))?;
        self.stack.push(id);
        Ok(())
    }

    fn run(&mut self) -> Result<Id, PickleError> {
        loop {
            let at = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if !(2..=5).contains(&proto) {
                        return Err(self.malformed(format!("protocol {proto} (2 to 5 accepted)")));
                    }
                }
                0x95 => {
                    self.le::<8>()?; // FRAME: a hint of the frame's length
                }
                b'.' => return self.pop(),
                b'(' => self.push(Node::Mark),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let id = self.top()?;
                    self.stack.push(id);
                }
                b'N' => self.push(Node::None),
                0x88 => self.push(Node::Bool(true)),
                0x89 => self.push(Node::Bool(false)),
                b'J' => {
                    let v = i32::from_le_bytes(self.le::<4>()?);
                    self.push(Node::Int(v as i64));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Node::Int(v as i64));
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.le::<2>()?);
                    self.push(Node::Int(v as i64));
                }
                0x8a => {
                    // LONG1: a little-endian two's complement integer of n bytes.
                    let n = self.u8()? as usize;
                    if n > 8 {
                        return Err(self.malformed("an integer wider than 64 bits"));
                    }
                    let b = self.take(n)?;
                    let fill = if b.last().is_some_and(|&x| x & 0x80 != 0) {
                        0xff
                    } else {
                        0
                    };
                    let mut w = [fill; 8];
                    w[..n].copy_from_slice(b);
                    self.push(Node::Int(i64::from_le_bytes(w)));
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.le::<8>()?);
                    self.push(Node::Float(v));
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let s = self.text(n)?;
                    self.push(Node::Str(s));
                }
                b'X' => {
                    let n = self.len::<4>()?;
                    let s = self.text(n)?;
                    self.push(Node::Str(s));
                }
                0x8d => {
                    let n = self.len::<8>()?;
                    let s = self.text(n)?;
                    self.push(Node::Str(s));
                }
                b'C' | b'B' | 0x8e | 0x96 => {
                    // SHORT_BINBYTES, BINBYTES, BINBYTES8, BYTEARRAY8 (in-band buffers).
                    let n = match op {
                        b'C' => self.u8()? as usize,
                        b'B' => self.len::<4>()?,
                        _ => self.len::<8>()?,
                    };
                    let b = self.take(n)?.to_vec();
                    self.push(Node::Bytes(b));
                }
                b')' => self.push(Node::Tuple(Vec::new())),
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Node::Tuple(items));
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        return Err(self.malformed("stack underflow"));
                    }
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    self.push(Node::Tuple(items));
                }
                b']' => self.push(Node::List(Vec::new())),
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Node::List(items));
                }
                b'a' => {
                    let item = self.pop()?;
                    self.extend_list(vec![item])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    self.extend_list(items)?;
                }
                b'}' => self.push(Node::Dict(Vec::new())),
                b'd' => {
                    let items = self.pop_mark()?;
                    let pairs = self.pairs(items)?;
                    self.push(Node::Dict(pairs));
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.extend_dict(vec![(k, v)])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let pairs = self.pairs(items)?;
                    self.extend_dict(pairs)?;
                }
                0x94 => {
                    let key = self.memo.len() as u64;
                    self.memo_put(key)?;
                }
                b'q' => {
                    let key = self.u8()? as u64;
                    self.memo_put(key)?;
                }
                b'r' => {
                    let key = u32::from_le_bytes(self.le::<4>()?) as u64;
                    self.memo_put(key)?;
                }
                b'h' => {
                    let key = self.u8()? as u64;
                    self.memo_get(key)?;
                }
                b'j' => {
                    let key = u32::from_le_bytes(self.le::<4>()?) as u64;
                    self.memo_get(key)?;
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (module, name) = (
                        self.str_of(module)?.to_string(),
                        self.str_of(name)?.to_string(),
                    );
                    self.global(&module, &name)?;
                }
                b'c' => {
                    // GLOBAL (protocol 0 to 2): "module\nname\n".
                    let module = self.line()?;
                    let name = self.line()?;
                    self.global(&module, &name)?;
                }
                b'R' => self.reduce()?,
                0x81 => self.newobj()?,
                b'b' => self.build()?,
                _ => {
                    return Err(PickleError::Opcode {
                        name: opcode_name(op),
                        at,
                    })
                }
            }
        }
    }

    fn line(&mut self) -> Result<String, PickleError> {
        let rest = &self.input[self.pos..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or(PickleError::Truncated(self.input.len()))?;
        let s = self.text(n)?;
        self.pos += 1;
        Ok(s)
    }

    fn pairs(&self, items: Vec<Id>) -> Result<Vec<(Id, Id)>, PickleError> {
        if !items.len().is_multiple_of(2) {
            return Err(self.malformed("a dict with a key and no value"));
        }
        Ok(items.chunks(2).map(|p| (p[0], p[1])).collect())
    }

    fn extend_list(&mut self, items: Vec<Id>) -> Result<(), PickleError> {
        let list = self.top()?;
        match &mut self.nodes[list] {
            Node::List(v) => {
                v.extend(items);
                Ok(())
            }
            _ => Err(self.malformed("APPEND to something not a list")),
        }
    }

    fn extend_dict(&mut self, pairs: Vec<(Id, Id)>) -> Result<(), PickleError> {
        let dict = self.top()?;
        match &mut self.nodes[dict] {
            Node::Dict(v) => {
                v.extend(pairs);
                Ok(())
            }
            _ => Err(self.malformed("SETITEM on something not a dict")),
        }
    }

    fn args(&self, tuple: Id) -> Result<Vec<Id>, PickleError> {
        match &self.nodes[tuple] {
            Node::Tuple(v) => Ok(v.clone()),
            _ => Err(self.malformed("arguments that are not a tuple")),
        }
    }

    fn string(&self, id: Id, what: &str) -> Result<String, PickleError> {
        match &self.nodes[id] {
            Node::Str(s) => Ok(s.clone()),
            _ => Err(self.malformed(format!("{what} is not a string"))),
        }
    }

    fn dtype(&self, id: Id) -> Result<String, PickleError> {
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

    fn shape(&self, id: Id) -> Result<Vec<usize>, PickleError> {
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

    fn bytes(&self, id: Id) -> Result<Vec<u8>, PickleError> {
        match &self.nodes[id] {
            Node::Bytes(b) => Ok(b.clone()),
            _ => Err(self.malformed("an array's data is not bytes")),
        }
    }

    fn reduce(&mut self) -> Result<(), PickleError> {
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

    fn newobj(&mut self) -> Result<(), PickleError> {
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

    fn build(&mut self) -> Result<(), PickleError> {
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
