//! Pickles written opcode by opcode, as Python's pickle protocol 4 and 5 write LeRobot's
//! async-inference messages: for hostile shapes and for messages fitted to a model.

/// A pickle written opcode by opcode.
#[derive(Default, Clone)]
pub struct P(pub Vec<u8>);

pub const HELPERS: &str = "lerobot.async_inference.helpers";

impl P {
    pub fn new() -> P {
        P(vec![0x80, 4])
    }
    pub fn op(mut self, b: &[u8]) -> P {
        self.0.extend_from_slice(b);
        self
    }
    pub fn str(mut self, s: &str) -> P {
        self.0.push(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
        self
    }
    pub fn bytes(mut self, b: &[u8]) -> P {
        self.0.push(0x8e);
        self.0.extend((b.len() as u64).to_le_bytes());
        self.0.extend(b);
        self
    }
    pub fn int(self, n: u32) -> P {
        let mut b = vec![b'J'];
        b.extend(n.to_le_bytes());
        self.op(&b)
    }
    pub fn put(self, key: u32) -> P {
        let mut b = vec![b'r'];
        b.extend(key.to_le_bytes());
        self.op(&b)
    }
    pub fn get(self, key: u32) -> P {
        let mut b = vec![b'j'];
        b.extend(key.to_le_bytes());
        self.op(&b)
    }
    pub fn global(self, module: &str, name: &str) -> P {
        self.str(module).str(name).op(&[0x93])
    }
    /// `np.dtype("u1")` with its byte order set, as numpy pickles it.
    pub fn dtype_u1(self) -> P {
        self.global("numpy", "dtype")
            .str("u1")
            .op(b"\x89\x88\x87R")
            .op(b"(K\x03")
            .str("|")
            .op(b"NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb")
    }
    /// A protocol-5 array of `data`, shape (h, w, 3).
    pub fn array(self, data: &[u8], h: u32, w: u32) -> P {
        self.global("numpy.core.numeric", "_frombuffer")
            .op(b"(")
            .bytes(data)
            .dtype_u1()
            .int(h)
            .int(w)
            .op(b"K\x03\x87")
            .str("C")
            .op(b"tR")
    }
    /// `TimedObservation(timestamp, timestep, observation=<the dict on the stack>)`:
    /// the class and an empty field dict go first, the dict's pairs come from `body`.
    pub fn observation(self, body: impl FnOnce(P) -> P) -> P {
        let p = self
            .global(HELPERS, "TimedObservation")
            .op(b")\x81}(")
            .str("timestamp")
            .op(&[b'G', 0, 0, 0, 0, 0, 0, 0, 0])
            .str("timestep")
            .op(b"K\x01")
            .str("observation")
            .op(b"}(");
        body(p).op(b"uub.")
    }
    pub fn stop(self) -> Vec<u8> {
        let mut v = self.0;
        v.push(b'.');
        v
    }
}

/// A `RemotePolicyConfig` for a robot with `motors` (`<motor>.pos`) and RGB cameras of
/// `h x w` under `observation.images.<camera>`.
pub fn setup(motors: &[&str], cameras: &[&str], h: u32, w: u32) -> Vec<u8> {
    let mut p = P::new()
        .global(HELPERS, "RemotePolicyConfig")
        .op(b")\x81}(")
        .str("policy_type")
        .str("pi0")
        .str("pretrained_name_or_path")
        .str("user/model")
        .str("lerobot_features")
        .op(b"}(")
        .str("observation.state")
        .op(b"}(")
        .str("dtype")
        .str("float32")
        .str("shape")
        .int(motors.len() as u32)
        .op(b"\x85")
        .str("names")
        .op(b"(");
    for m in motors {
        p = p.str(&format!("{m}.pos"));
    }
    p = p.op(b"lu");
    for c in cameras {
        p = p
            .str(&format!("observation.images.{c}"))
            .op(b"}(")
            .str("dtype")
            .str("image")
            .str("shape")
            .int(h)
            .int(w)
            .op(b"K\x03\x87")
            .str("names")
            .op(b"(")
            .str("height")
            .str("width")
            .str("channels")
            .op(b"lu");
    }
    p.op(b"u")
        .str("actions_per_chunk")
        .op(b"K\x05")
        .str("device")
        .str("cpu")
        .op(b"ub")
        .stop()
}

/// A `TimedObservation` at `timestep` of `motors` at `state` and `cameras` of `h x w`.
pub fn observation(
    timestep: u8,
    motors: &[&str],
    state: &[f64],
    cameras: &[&str],
    (h, w): (u32, u32),
) -> Vec<u8> {
    let image = vec![timestep; (h * w * 3) as usize];
    let p = P::new()
        .global(HELPERS, "TimedObservation")
        .op(b")\x81}(")
        .str("timestamp")
        .op(&[b'G', 0x41, 0xd9, 0, 0, 0, 0, 0, 0])
        .str("timestep")
        .op(&[b'K', timestep])
        .str("observation")
        .op(b"}(");
    let mut p = p;
    for (m, v) in motors.iter().zip(state) {
        let mut g = vec![b'G'];
        g.extend(v.to_be_bytes());
        p = p.str(&format!("{m}.pos")).op(&g);
    }
    for c in cameras {
        p = p.str(c).array(&image, h, w);
    }
    p.str("task").str("pick up the red cube").op(b"uub").stop()
}
