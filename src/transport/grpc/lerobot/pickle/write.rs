//! The reply to LeRobot's `GetActions`: a pickled `list[TimedAction]` whose `action` is a
//! 1-D float32 `torch.Tensor`, written opcode by opcode so the robot client's
//! `pickle.loads` builds exactly what LeRobot's own server sends.
//!
//! Each tensor is `torch.tensor([a0, a1, ...])`: the list of floats gives float32 (torch's
//! default dtype), without the `torch.save` blob inside a pickled tensor's storage. Each
//! `TimedAction` is made as pickle makes a dataclass: `NEWOBJ` of the class with no
//! arguments, then `BUILD` with its field dict.

/// One action of a chunk, as LeRobot stamps it.
pub struct TimedAction<'a> {
    /// Seconds since the epoch (the observation's time plus `i * dt`).
    pub timestamp: f64,
    pub timestep: i64,
    pub action: &'a [f32],
}

const PROTO: u8 = 0x80;
const SHORT_BINUNICODE: u8 = 0x8c;
const STACK_GLOBAL: u8 = 0x93;
const BINPUT: u8 = b'q';
const BINGET: u8 = b'h';
const EMPTY_LIST: u8 = b']';
const EMPTY_TUPLE: u8 = b')';
const EMPTY_DICT: u8 = b'}';
const MARK: u8 = b'(';
const APPENDS: u8 = b'e';
const SETITEMS: u8 = b'u';
const NEWOBJ: u8 = 0x81;
const BUILD: u8 = b'b';
const REDUCE: u8 = b'R';
const TUPLE1: u8 = 0x85;
const BINFLOAT: u8 = b'G';
const BININT: u8 = b'J';
const LONG1: u8 = 0x8a;
const STOP: u8 = b'.';

/// Memo slots of the two globals.
const TIMED_ACTION: u8 = 0;
const TENSOR: u8 = 1;

struct Writer(Vec<u8>);

impl Writer {
    fn str(&mut self, s: &str) {
        debug_assert!(s.len() < 256);
        self.0.extend([SHORT_BINUNICODE, s.len() as u8]);
        self.0.extend_from_slice(s.as_bytes());
    }

    fn global(&mut self, module: &str, name: &str, slot: u8) {
        self.str(module);
        self.str(name);
        self.0.extend([STACK_GLOBAL, BINPUT, slot]);
    }

    fn float(&mut self, v: f64) {
        self.0.push(BINFLOAT);
        self.0.extend_from_slice(&v.to_be_bytes());
    }

    fn int(&mut self, v: i64) {
        match i32::try_from(v) {
            Ok(v) => {
                self.0.push(BININT);
                self.0.extend_from_slice(&v.to_le_bytes());
            }
            Err(_) => {
                self.0.extend([LONG1, 8]);
                self.0.extend_from_slice(&v.to_le_bytes());
            }
        }
    }
}

/// The pickle of `[TimedAction(timestamp, timestep, torch.tensor(action)), ...]`.
pub fn timed_actions(actions: &[TimedAction<'_>]) -> Vec<u8> {
    let dims: usize = actions.iter().map(|a| a.action.len()).sum();
    let mut w = Writer(Vec::with_capacity(128 + actions.len() * 64 + dims * 9));
    w.0.extend([PROTO, 4]);
    w.global(
        "lerobot.async_inference.helpers",
        "TimedAction",
        TIMED_ACTION,
    );
    w.global("torch", "tensor", TENSOR);
    w.0.extend([EMPTY_LIST, MARK]);
    for a in actions {
        w.0.extend([BINGET, TIMED_ACTION, EMPTY_TUPLE, NEWOBJ, EMPTY_DICT, MARK]);
        w.str("timestamp");
        w.float(a.timestamp);
        w.str("timestep");
        w.int(a.timestep);
        w.str("action");
        w.0.extend([BINGET, TENSOR, EMPTY_LIST, MARK]);
        for &v in a.action {
            w.float(v as f64);
        }
        w.0.extend([APPENDS, TUPLE1, REDUCE]);
        w.0.extend([SETITEMS, BUILD]);
    }
    w.0.extend([APPENDS, STOP]);
    w.0
}
