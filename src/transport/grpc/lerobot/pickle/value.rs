//! What a read pickle is: a tree of nodes in an arena, and the globals a caller accepts.
//!
//! Strings, byte strings and arrays are shared, not copied: a memoised value used a
//! thousand times is one node, and every use of it is an index (or a reference count).

use std::sync::Arc;

use bytes::Bytes;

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

/// A numpy array: its dtype as numpy spells it (`|u1`, `<f4`), shape and raw C-order
/// bytes (a view of the pickle's own bytes, not a copy).
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub data: Bytes,
}

/// An index into a read's arena.
pub type Id = usize;

/// The arena's first nodes, shared by every use: `None`, `True`, `False` and the stack
/// marker cost a reader one stack slot, not a node.
pub const NONE: Id = 0;
pub const TRUE: Id = 1;
pub const FALSE: Id = 2;
pub const MARK: Id = 3;
pub const SHARED: [Node; 4] = [Node::None, Node::Bool(true), Node::Bool(false), Node::Mark];

/// What one read produced.
#[derive(Debug, Clone, PartialEq)]
pub enum Node {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(Arc<str>),
    Bytes(Bytes),
    Tuple(Vec<Id>),
    List(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    /// An instance of an accepted class; `fields` is its dict once `BUILD` gave it one.
    Object {
        class: usize,
        fields: Option<Id>,
    },
    Array(Arc<Array>),
    /// An accepted global itself (a class or function not applied yet).
    Global(Known),
    /// A numpy dtype: its type code (`u1`, checked short and ASCII) and, after `BUILD`,
    /// its byte order (one of `<>|=`).
    Dtype {
        name: Arc<str>,
        order: Option<u8>,
    },
    /// `_reconstruct`'s empty array, waiting for `BUILD` to give it its contents.
    EmptyArray,
    /// The stack marker (never in a finished value).
    Mark,
}

/// The value tree of one pickle.
#[derive(Debug)]
pub struct Pickle {
    pub(super) nodes: Vec<Node>,
    pub root: Id,
    /// What is left of the read's budget, for the caller's copies out of the tree.
    pub(super) budget: super::budget::Budget,
}

impl Pickle {
    pub fn node(&self, id: Id) -> &Node {
        &self.nodes[id]
    }
}
