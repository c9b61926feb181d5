//! The pickled messages of LeRobot's async inference (`lerobot.async_inference.helpers`),
//! read into plain structs without running anything, and the pickled reply.
//!
//! A message must be exactly the structure LeRobot's `RobotClient` sends: the dataclass
//! it names, with its fields, holding dicts, lists, tuples, strings, numbers and numpy
//! arrays; any other global is refused by name, and a field of the wrong kind is refused
//! naming the field.

mod budget;
mod error;
mod read;
mod reconstruct;
mod value;
mod write;

pub use budget::{FLOOR as BUDGET_FLOOR, PER_INPUT_BYTE as BUDGET_PER_INPUT_BYTE};
pub use error::PickleError;
pub use value::Array;
pub use write::{timed_actions, TimedAction};

use std::collections::HashMap;
use std::sync::Arc;

use bytes::Bytes;
use value::{numpy_global, Id, Known, Node, Pickle};

use crate::engine::EngineError;
use crate::transport::convert::invalid;

const HELPERS: &str = "lerobot.async_inference.helpers";

/// The classes a message may name, by their index in [`Known::Class`].
const OBSERVATION: usize = 0;
const POLICY_CONFIG: usize = 1;
const CLASSES: [&str; 2] = ["TimedObservation", "RemotePolicyConfig"];

/// One entry of `lerobot_features`: what the robot sends under a key.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    /// `float32` for the state, `image` or `video` for a camera.
    pub dtype: String,
    pub shape: Vec<usize>,
    /// The state's motor keys in order (`shoulder_pan.pos`), or a camera's axis names.
    pub names: Vec<String>,
}

/// `RemotePolicyConfig`, sent once by `SendPolicyInstructions`.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySetup {
    pub policy_type: String,
    pub pretrained_name_or_path: String,
    /// `observation.state`, `observation.images.<camera>`, in the robot's order.
    pub lerobot_features: Vec<(String, Feature)>,
    pub actions_per_chunk: i64,
    pub device: String,
    /// Feature key the robot uses → key the policy expects.
    pub rename_map: Vec<(String, String)>,
}

/// One value of an observation dict.
#[derive(Debug, Clone, PartialEq)]
pub enum ObsValue {
    Number(f64),
    /// Shared with every other use of the same pickled array.
    Array(Arc<Array>),
    Text(Arc<str>),
    /// Something else (None, a list, a nested dict): its kind, for the error if it is used.
    Other(&'static str),
}

/// `TimedObservation`, one per `SendObservations` call.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    pub timestamp: f64,
    pub timestep: i64,
    pub must_go: bool,
    /// The robot's raw observation: `<motor>.pos` numbers, camera arrays, `task`.
    pub values: Vec<(String, ObsValue)>,
}

impl Observation {
    pub fn get(&self, key: &str) -> Option<&ObsValue> {
        self.values.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }
}

fn refused(what: &str, e: PickleError) -> EngineError {
    invalid(what, e.to_string())
}

fn resolver(class: usize, numpy: bool) -> impl Fn(&str, &str) -> Option<Known> {
    move |module: &str, name: &str| {
        if module == HELPERS && name == CLASSES[class] {
            return Some(Known::Class(class));
        }
        numpy.then(|| numpy_global(module, name)).flatten()
    }
}

/// Reads `PolicySetup.data`.
pub fn policy_setup(bytes: impl Into<Bytes>) -> Result<PolicySetup, EngineError> {
    let p = read::read(bytes.into(), &resolver(POLICY_CONFIG, false))
        .map_err(|e| refused("RemotePolicyConfig", e))?;
    let v = View(&p);
    let f = v.object(p.root, POLICY_CONFIG, "RemotePolicyConfig")?;
    let field = |name: &str| required(&f, "RemotePolicyConfig", name);
    let features_field = "RemotePolicyConfig.lerobot_features";
    let mut lerobot_features = Vec::new();
    for (key, id) in v.dict(field("lerobot_features")?, features_field)? {
        let at = format!("{features_field}[{:?}]", read::quoted(&key));
        lerobot_features.push((key, v.feature(id, &at)?));
    }
    let rename_map = match optional(&f, "rename_map") {
        None => Vec::new(),
        Some(id) => {
            let at = "RemotePolicyConfig.rename_map";
            v.dict(id, at)?
                .into_iter()
                .map(|(k, id)| {
                    let value = v.str(id, &format!("{at}[{:?}]", read::quoted(&k)))?;
                    Ok((k, value))
                })
                .collect::<Result<_, EngineError>>()?
        }
    };
    Ok(PolicySetup {
        policy_type: v.str(field("policy_type")?, "RemotePolicyConfig.policy_type")?,
        pretrained_name_or_path: v.str(
            field("pretrained_name_or_path")?,
            "RemotePolicyConfig.pretrained_name_or_path",
        )?,
        lerobot_features,
        actions_per_chunk: v.int(
            field("actions_per_chunk")?,
            "RemotePolicyConfig.actions_per_chunk",
        )?,
        device: match optional(&f, "device") {
            Some(id) => v.str(id, "RemotePolicyConfig.device")?,
            None => "cpu".into(),
        },
        rename_map,
    })
}

/// Reads one observation's reassembled bytes (the arrays keep views of them).
pub fn observation(bytes: impl Into<Bytes>) -> Result<Observation, EngineError> {
    let p = read::read(bytes.into(), &resolver(OBSERVATION, true))
        .map_err(|e| refused("TimedObservation", e))?;
    let v = View(&p);
    let f = v.object(p.root, OBSERVATION, "TimedObservation")?;
    let field = |name: &str| required(&f, "TimedObservation", name);
    let at = "TimedObservation.observation";
    let values = v
        .dict(field("observation")?, at)?
        .into_iter()
        .map(|(k, id)| (k, v.obs_value(id)))
        .collect();
    tracing::trace!(
        bytes = p.budget.used(),
        limit = p.budget.limit(),
        "LeRobot observation read"
    );
    Ok(Observation {
        timestamp: v.number(field("timestamp")?, "TimedObservation.timestamp")?,
        timestep: v.int(field("timestep")?, "TimedObservation.timestep")?,
        must_go: match optional(&f, "must_go") {
            Some(id) => v.bool(id, "TimedObservation.must_go")?,
            None => false,
        },
        values,
    })
}

/// A dataclass's field by name.
fn optional(fields: &[(String, Id)], name: &str) -> Option<Id> {
    fields.iter().find(|(k, _)| k == name).map(|(_, id)| *id)
}

/// A field the dataclass must have.
fn required(fields: &[(String, Id)], class: &str, name: &str) -> Result<Id, EngineError> {
    optional(fields, name).ok_or_else(|| invalid(format!("{class}.{name}"), "missing"))
}

/// Typed access to a read pickle, each refusal naming the field. What it copies out
/// (strings, a dict's entries) is charged to the read's budget: a memoised string listed
/// a million times is one node in the tree, but would be a million strings here.
struct View<'a>(&'a Pickle);

fn kind(n: &Node) -> &'static str {
    match n {
        Node::None => "None",
        Node::Bool(_) => "a bool",
        Node::Int(_) => "an int",
        Node::Float(_) => "a float",
        Node::Str(_) => "a string",
        Node::Bytes(_) => "bytes",
        Node::Tuple(_) => "a tuple",
        Node::List(_) => "a list",
        Node::Dict(_) => "a dict",
        Node::Object { .. } => "an object",
        Node::Array(_) => "a numpy array",
        Node::Global(_) => "a class or function",
        Node::Dtype { .. } => "a numpy dtype",
        Node::EmptyArray => "an unfinished array",
        Node::Mark => "a mark",
    }
}

impl View<'_> {
    fn node(&self, id: Id) -> &Node {
        self.0.node(id)
    }

    fn wrong(&self, id: Id, at: &str, want: &str) -> EngineError {
        invalid(at, format!("expected {want}, got {}", kind(self.node(id))))
    }

    fn charge(&self, bytes: usize, at: &str) -> Result<(), EngineError> {
        self.0
            .budget
            .charge(bytes)
            .map_err(|e| refused(at, e.into()))
    }

    fn object(&self, id: Id, class: usize, at: &str) -> Result<Vec<(String, Id)>, EngineError> {
        match self.node(id) {
            Node::Object {
                class: c,
                fields: Some(f),
            } if *c == class => self.dict(*f, at),
            _ => Err(self.wrong(id, at, &format!("a {}", CLASSES[class]))),
        }
    }

    /// A dict with string keys, as Python builds it: a key set again keeps its place
    /// and takes the later value.
    fn dict(&self, id: Id, at: &str) -> Result<Vec<(String, Id)>, EngineError> {
        let Node::Dict(pairs) = self.node(id) else {
            return Err(self.wrong(id, at, "a dict"));
        };
        let mut out: Vec<(String, Id)> = Vec::new();
        let mut index: HashMap<&str, usize> = HashMap::new();
        for &(k, v) in pairs {
            let Node::Str(key) = self.node(k) else {
                return Err(invalid(at, format!("a key is {}", kind(self.node(k)))));
            };
            match index.get(&**key) {
                Some(&i) => out[i].1 = v,
                None => {
                    self.charge(key.len() + 64, at)?;
                    index.insert(key, out.len());
                    out.push((key.to_string(), v));
                }
            }
        }
        Ok(out)
    }

    fn str(&self, id: Id, at: &str) -> Result<String, EngineError> {
        match self.node(id) {
            Node::Str(s) => {
                self.charge(s.len() + std::mem::size_of::<String>(), at)?;
                Ok(s.to_string())
            }
            _ => Err(self.wrong(id, at, "a string")),
        }
    }

    fn int(&self, id: Id, at: &str) -> Result<i64, EngineError> {
        match self.node(id) {
            Node::Int(n) => Ok(*n),
            _ => Err(self.wrong(id, at, "an int")),
        }
    }

    fn number(&self, id: Id, at: &str) -> Result<f64, EngineError> {
        match self.node(id) {
            Node::Int(n) => Ok(*n as f64),
            Node::Float(x) => Ok(*x),
            _ => Err(self.wrong(id, at, "a number")),
        }
    }

    fn bool(&self, id: Id, at: &str) -> Result<bool, EngineError> {
        match self.node(id) {
            Node::Bool(b) => Ok(*b),
            _ => Err(self.wrong(id, at, "a bool")),
        }
    }

    fn feature(&self, id: Id, at: &str) -> Result<Feature, EngineError> {
        let f = self.dict(id, at)?;
        let get = |k: &str| f.iter().find(|(n, _)| n == k).map(|(_, id)| *id);
        let dtype = match get("dtype") {
            Some(d) => self.str(d, &format!("{at}.dtype"))?,
            None => return Err(invalid(format!("{at}.dtype"), "missing")),
        };
        let shape_at = format!("{at}.shape");
        let shape = match get("shape").map(|s| (s, self.node(s))) {
            Some((_, Node::Tuple(d) | Node::List(d))) => {
                self.charge(d.len() * std::mem::size_of::<usize>(), &shape_at)?;
                d.iter()
                    .map(|&d| match self.node(d) {
                        Node::Int(n) if *n >= 0 => Ok(*n as usize),
                        _ => Err(invalid(&shape_at, "holds something not a size")),
                    })
                    .collect::<Result<_, _>>()?
            }
            Some((s, _)) => return Err(self.wrong(s, &shape_at, "a tuple")),
            None => Vec::new(),
        };
        let names_at = format!("{at}.names");
        let names = match get("names").map(|n| (n, self.node(n))) {
            None | Some((_, Node::None)) => Vec::new(),
            Some((_, Node::List(items) | Node::Tuple(items))) => items
                .iter()
                .enumerate()
                .map(|(i, &n)| self.str(n, &format!("{names_at}[{i}]")))
                .collect::<Result<_, _>>()?,
            Some((n, _)) => return Err(self.wrong(n, &names_at, "a list")),
        };
        Ok(Feature {
            dtype,
            shape,
            names,
        })
    }

    fn obs_value(&self, id: Id) -> ObsValue {
        match self.node(id) {
            Node::Int(n) => ObsValue::Number(*n as f64),
            Node::Float(x) => ObsValue::Number(*x),
            Node::Bool(b) => ObsValue::Number(*b as u8 as f64),
            Node::Str(s) => ObsValue::Text(s.clone()),
            Node::Array(a) => ObsValue::Array(a.clone()),
            other => ObsValue::Other(kind(other)),
        }
    }
}

#[cfg(test)]
mod tests;
