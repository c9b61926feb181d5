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
//! together. Nothing is copied where it can be shared: a byte string is a view of the
//! input, a string or array one reference-counted value however often it is used, and no
//! opcode copies its arguments. What is left — nodes, stack slots, items, memo entries,
//! string bytes — is charged to the read's [`Budget`], which refuses past a small
//! multiple of the input.

use std::collections::HashMap;
use std::sync::Arc;

use bytes::Bytes;

use super::budget::{self, Budget};
pub use super::error::PickleError;
use super::value::{Id, Known, Node, Pickle, FALSE, MARK, NONE, SHARED, TRUE};

/// How much of a client's string an error quotes.
const QUOTED: usize = 80;

/// Reads one pickle; `resolve` maps a global's module and name to what it stands for, or
/// refuses it (None). Bytes after `STOP` are refused too.
pub fn read(
    input: Bytes,
    resolve: &dyn Fn(&str, &str) -> Option<Known>,
) -> Result<Pickle, PickleError> {
    let budget = Budget::for_input(input.len());
    let mut vm = Vm {
        input,
        pos: 0,
        nodes: SHARED.to_vec(),
        stack: Vec::new(),
        memo: HashMap::new(),
        resolve,
        budget,
    };
    let root = vm.run()?;
    if vm.pos != vm.input.len() {
        return Err(vm.malformed(format!("{} bytes after STOP", vm.input.len() - vm.pos)));
    }
    Ok(Pickle {
        nodes: vm.nodes,
        root,
        budget: vm.budget,
    })
}

/// The interpreter's state; `reconstruct.rs` adds what `REDUCE`, `NEWOBJ` and `BUILD` do.
pub(super) struct Vm<'a> {
    input: Bytes,
    pos: usize,
    pub(super) nodes: Vec<Node>,
    stack: Vec<Id>,
    memo: HashMap<u64, Id>,
    resolve: &'a dyn Fn(&str, &str) -> Option<Known>,
    budget: Budget,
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

/// `s`, cut to its first [`QUOTED`] bytes for an error.
pub(super) fn quoted(s: &str) -> std::borrow::Cow<'_, str> {
    crate::engine::clipped(s, QUOTED)
}

impl Vm<'_> {
    pub(super) fn malformed(&self, message: impl Into<String>) -> PickleError {
        PickleError::Malformed {
            at: self.pos,
            message: message.into(),
        }
    }

    fn take(&mut self, n: usize) -> Result<Bytes, PickleError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.input.len())
            .ok_or(PickleError::Truncated(self.input.len()))?;
        let s = self.input.slice(self.pos..end);
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }

    fn le<const N: usize>(&mut self) -> Result<[u8; N], PickleError> {
        Ok(self.take(N)?[..].try_into().expect("N bytes"))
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

    /// Adds a node and pushes it.
    pub(super) fn push(&mut self, node: Node) -> Result<(), PickleError> {
        self.budget
            .charge(std::mem::size_of::<Node>() + budget::ID)?;
        self.nodes.push(node);
        self.stack.push(self.nodes.len() - 1);
        Ok(())
    }

    /// Pushes a node that exists already (a shared one, a memo entry, a duplicate).
    fn push_id(&mut self, id: Id) -> Result<(), PickleError> {
        self.budget.charge(budget::ID)?;
        self.stack.push(id);
        Ok(())
    }

    pub(super) fn pop(&mut self) -> Result<Id, PickleError> {
        match self.stack.pop() {
            Some(id) if id != MARK => Ok(id),
            _ => Err(self.malformed("stack underflow")),
        }
    }

    pub(super) fn top(&self) -> Result<Id, PickleError> {
        match self.stack.last() {
            Some(&id) if id != MARK => Ok(id),
            _ => Err(self.malformed("stack underflow")),
        }
    }

    /// Everything above the topmost mark, the mark removed. The scan visits only what it
    /// removes (or, with no mark, the stack once before the read is refused).
    fn pop_mark(&mut self) -> Result<Vec<Id>, PickleError> {
        let at = self
            .stack
            .iter()
            .rposition(|&id| id == MARK)
            .ok_or_else(|| self.malformed("no MARK on the stack"))?;
        let items = self.stack.split_off(at + 1);
        self.stack.pop();
        // The items now live in a container of their own.
        self.budget.charge(items.len() * budget::ID)?;
        Ok(items)
    }

    fn text(&mut self, n: usize) -> Result<Arc<str>, PickleError> {
        self.budget.charge(n)?;
        let b = self.take(n)?;
        std::str::from_utf8(&b)
            .map(Arc::from)
            .map_err(|_| self.malformed("a string that is not UTF-8"))
    }

    fn global(&mut self, module: &str, name: &str) -> Result<(), PickleError> {
        let known = (self.resolve)(module, name)
            .ok_or_else(|| PickleError::Global(format!("{}.{}", quoted(module), quoted(name))))?;
        self.push(Node::Global(known))
    }

    fn memo_put(&mut self, key: u64) -> Result<(), PickleError> {
        let id = self.top()?;
        if self.memo.insert(key, id).is_none() {
            self.budget.charge(budget::MEMO_ENTRY)?;
        }
        Ok(())
    }

    fn memo_get(&mut self, key: u64) -> Result<(), PickleError> {
        let id = *self
            .memo
            .get(&key)
            .ok_or_else(|| self.malformed(format!("memo {key} was never stored")))?;
        self.push_id(id)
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
                b'(' => self.push_id(MARK)?,
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let id = self.top()?;
                    self.push_id(id)?;
                }
                b'N' => self.push_id(NONE)?,
                0x88 => self.push_id(TRUE)?,
                0x89 => self.push_id(FALSE)?,
                b'J' => {
                    let v = i32::from_le_bytes(self.le::<4>()?);
                    self.push(Node::Int(v as i64))?;
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Node::Int(v as i64))?;
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.le::<2>()?);
                    self.push(Node::Int(v as i64))?;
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
                    w[..n].copy_from_slice(&b);
                    self.push(Node::Int(i64::from_le_bytes(w)))?;
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.le::<8>()?);
                    self.push(Node::Float(v))?;
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let s = self.text(n)?;
                    self.push(Node::Str(s))?;
                }
                b'X' => {
                    let n = self.len::<4>()?;
                    let s = self.text(n)?;
                    self.push(Node::Str(s))?;
                }
                0x8d => {
                    let n = self.len::<8>()?;
                    let s = self.text(n)?;
                    self.push(Node::Str(s))?;
                }
                b'C' | b'B' | 0x8e | 0x96 => {
                    // SHORT_BINBYTES, BINBYTES, BINBYTES8, BYTEARRAY8 (in-band buffers):
                    // views of the input.
                    let n = match op {
                        b'C' => self.u8()? as usize,
                        b'B' => self.len::<4>()?,
                        _ => self.len::<8>()?,
                    };
                    let b = self.take(n)?;
                    self.push(Node::Bytes(b))?;
                }
                b')' => self.push(Node::Tuple(Vec::new()))?,
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Node::Tuple(items))?;
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = vec![0; n];
                    for slot in items.iter_mut().rev() {
                        *slot = self.pop()?;
                    }
                    self.push(Node::Tuple(items))?;
                }
                b']' => self.push(Node::List(Vec::new()))?,
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Node::List(items))?;
                }
                b'a' => {
                    let item = self.pop()?;
                    self.budget.charge(budget::ID)?;
                    self.extend_list(vec![item])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    self.extend_list(items)?;
                }
                b'}' => self.push(Node::Dict(Vec::new()))?,
                b'd' => {
                    let items = self.pop_mark()?;
                    let pairs = self.pairs(items)?;
                    self.push(Node::Dict(pairs))?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.budget.charge(2 * budget::ID)?;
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
                    let (Node::Str(module), Node::Str(name)) =
                        (&self.nodes[module], &self.nodes[name])
                    else {
                        return Err(self.malformed("STACK_GLOBAL needs two strings"));
                    };
                    // Shared, not copied: a memoised name may be used many times.
                    let (module, name) = (module.clone(), name.clone());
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

    fn line(&mut self) -> Result<Arc<str>, PickleError> {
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
}
