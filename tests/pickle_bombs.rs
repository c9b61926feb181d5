//! The LeRobot pickle reader against hostile pickles, measured by the allocator: the
//! shapes that once made one small message ask for gigabytes or minutes (a memoised
//! value copied at every use, an argument tuple copied at every REDUCE, a flood of
//! one-byte opcodes), and random opcode streams over the same building blocks. Each read
//! must end, and what it allocates, at its peak and in all (the work it did), must stay
//! within a small multiple of its input, whether it is accepted or refused.
//!
//! One test function: the allocator's counters are process-wide, so the cases run one
//! after another.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

mod common;

use common::pickle::{HELPERS, P};
use proptest::prelude::*;
use proptest::test_runner::{Config, TestRunner};
use vla_serve::engine::EngineError;
use vla_serve::transport::grpc::lerobot::pickle::{
    observation, policy_setup, BUDGET_FLOOR, BUDGET_PER_INPUT_BYTE,
};

/// Counts live and total allocated bytes.
struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
static TOTAL: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded to the system allocator unchanged; the counters are
// only added to.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let live = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
        PEAK.fetch_max(live, Ordering::Relaxed);
        TOTAL.fetch_add(layout.size(), Ordering::Relaxed);
        // SAFETY: the caller's layout, passed on.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        // SAFETY: `ptr` came from `alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// What one read allocated beyond what was live before it: (peak, total).
fn measured(f: impl FnOnce()) -> (usize, usize) {
    let (live, total) = (LIVE.load(Ordering::SeqCst), TOTAL.load(Ordering::SeqCst));
    PEAK.store(live, Ordering::SeqCst);
    f();
    (
        PEAK.load(Ordering::SeqCst) - live,
        TOTAL.load(Ordering::SeqCst) - total,
    )
}

/// The reader's budget for `input` bytes.
fn budget(input: usize) -> usize {
    input * BUDGET_PER_INPUT_BYTE + BUDGET_FLOOR
}

/// Reads `bytes` as both messages, checking each read's allocations against the bound.
fn check(name: &str, bytes: Vec<u8>) {
    let n = bytes.len();
    // At the peak, the budget twice over (the slack of growing vectors and hash maps)
    // and the error's text; in all, the vectors' every reallocation too.
    let (peak_limit, total_limit) = (2 * budget(n) + (64 << 10), 6 * budget(n));
    type Read = fn(Vec<u8>) -> Result<(), EngineError>;
    for (what, read) in [
        ("observation", observation_read as Read),
        ("setup", setup_read as Read),
    ] {
        let copy = bytes.clone();
        let mut outcome = String::new();
        let (peak, total) = measured(|| {
            outcome = match read(copy) {
                Ok(_) => "accepted".into(),
                Err(e) => e.to_string(),
            };
        });
        // The figures, for `cargo test --test pickle_bombs -- --nocapture`.
        eprintln!(
            "{name:>40} as {what:<11}: {n:>9} B in, {peak:>10} B peak, {total:>10} B in all: {}",
            outcome.chars().take(90).collect::<String>()
        );
        assert!(
            peak <= peak_limit && total <= total_limit,
            "{name} as {what}: {n} bytes in took {peak} bytes at the peak and {total} in \
             all (bounds {peak_limit} and {total_limit}): {outcome}"
        );
    }
}

/// Both reads as one type of function, their results reduced to ().
fn observation_read(b: Vec<u8>) -> Result<(), EngineError> {
    observation(b).map(|_| ())
}

fn setup_read(b: Vec<u8>) -> Result<(), EngineError> {
    policy_setup(b).map(|_| ())
}

fn attack_shapes() -> Vec<(&'static str, Vec<u8>)> {
    let big = "k".repeat(100 << 10);
    let mut shapes = Vec::new();

    // A 100 KB string memoised, then used as the value of 20,000 feature names and the
    // key of 20,000 pairs (each copied out once per use, before).
    let mut p = P::new()
        .global(HELPERS, "RemotePolicyConfig")
        .op(b")\x81}(")
        .str("lerobot_features")
        .op(b"}(")
        .str("observation.state")
        .op(b"}(")
        .str("dtype")
        .str(&big)
        .put(0)
        .str("names")
        .op(b"(");
    for _ in 0..20_000 {
        p = p.get(0);
    }
    p = p.op(b"lu").op(b"u");
    p = p.str("rename_map").op(b"}(");
    for i in 0..20_000u32 {
        p = p.get(0).str(&i.to_string());
    }
    shapes.push(("a memoised string at every use", p.op(b"uub").stop()));

    // A 200 KB image memoised, then the value of 30,000 observation keys.
    let image = vec![7u8; 200 << 10];
    let p = P::new().observation(|mut p| {
        p = p.str("front").array(&image, 1, (200 << 10) / 3).put(1);
        for i in 0..30_000u32 {
            p = p.str(&format!("k{i}")).get(1);
        }
        p
    });
    shapes.push(("a memoised array at every key", p.0));

    // A 100,000-item argument tuple memoised, then reduced 20,000 times.
    let mut p = P::new().global("numpy", "dtype").put(2).op(b"(").str("f4");
    for _ in 0..100_000 {
        p = p.op(b"N");
    }
    p = p.op(b"t").put(3).op(b"0");
    for _ in 0..20_000 {
        p = p.get(2).get(3).op(b"R0");
    }
    shapes.push(("a long argument tuple at every REDUCE", p.op(b"N").stop()));

    // One-byte opcodes, each a node or a memo entry.
    let mut flood = vec![0x80, 4];
    for _ in 0..(2 << 20) {
        flood.extend(b"N\x94");
    }
    flood.push(b'.');
    shapes.push(("NONE and MEMOIZE", flood));
    let mut tuples = vec![0x80, 4];
    tuples.extend(std::iter::repeat_n(b')', 4 << 20));
    tuples.push(b'.');
    shapes.push(("EMPTY_TUPLE", tuples));

    // A memoised list of 200,000 items used as 1,000 features' shape.
    let mut p = P::new()
        .global(HELPERS, "RemotePolicyConfig")
        .op(b")\x81}(")
        .str("lerobot_features")
        .op(b"}(")
        .op(b"(");
    for _ in 0..200_000 {
        p = p.op(b"K\x01");
    }
    p = p.op(b"l").put(4).op(b"0");
    for i in 0..1_000u32 {
        p = p
            .str(&format!("f{i}"))
            .op(b"}(")
            .str("dtype")
            .str("image")
            .str("shape")
            .get(4)
            .op(b"u");
    }
    shapes.push(("a memoised shape at every feature", p.op(b"uub").stop()));
    shapes
}

/// What an opcode needs and does to the stack, for [`Program`]: the values it takes
/// from above the topmost mark, and what it leaves.
#[derive(Clone, Copy)]
enum Effect {
    /// Pushes one value.
    Push,
    /// Pushes a mark.
    Mark,
    /// Takes `n` values and pushes one (or none: `Take(n, false)`).
    Take(usize, bool),
    /// Collapses what is above the mark into one value (TUPLE, LIST, DICT).
    Collapse,
    /// Takes what is above the mark and the mark (APPENDS, SETITEMS, POP_MARK).
    Drop,
}

/// The opcodes a random program is made of: values (strings, byte strings and the
/// globals the reader accepts among them), and what builds, shares, calls and fills.
fn ops() -> Vec<(Vec<u8>, Effect)> {
    use Effect::*;
    let mut ops: Vec<(Vec<u8>, Effect)> = vec![
        (b"(".to_vec(), Mark),
        (b"t".to_vec(), Collapse),
        (b"l".to_vec(), Collapse),
        (b"d".to_vec(), Collapse),
        (b"u".to_vec(), Drop),
        (b"e".to_vec(), Drop),
        (b"1".to_vec(), Drop),
        (b"a".to_vec(), Take(2, true)),
        (b"s".to_vec(), Take(3, true)),
        (b"2".to_vec(), Take(1, true)),
        (b"2".to_vec(), Push),
        (b"0".to_vec(), Take(1, false)),
        (b"R".to_vec(), Take(2, true)),
        (b"b".to_vec(), Take(2, true)),
        (b"\x81".to_vec(), Take(2, true)),
        (b"\x85".to_vec(), Take(1, true)),
        (b"\x86".to_vec(), Take(2, true)),
        (b"\x87".to_vec(), Take(3, true)),
        (b"\x94".to_vec(), Take(1, true)),
    ];
    for k in 0..4u8 {
        ops.push((vec![b'q', k], Take(1, true)));
        ops.push((vec![b'h', k], Push));
    }
    for v in [&b"N"[..], b")", b"]", b"}", b"K\x03", b"\x88", b"\x89"] {
        ops.push((v.to_vec(), Push));
    }
    for n in [0, 1, 7, 300, 3000] {
        ops.push((P::default().str(&"s".repeat(n)).0, Push));
        ops.push((P::default().bytes(&vec![1; n]).0, Push));
    }
    for s in [
        "u1",
        "f4",
        "<",
        "|",
        "C",
        "observation",
        "timestamp",
        "timestep",
    ] {
        ops.push((P::default().str(s).0, Push));
    }
    for (m, n) in [
        ("numpy", "dtype"),
        ("numpy", "ndarray"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        (HELPERS, "TimedObservation"),
        (HELPERS, "RemotePolicyConfig"),
    ] {
        ops.push((P::default().global(m, n).0, Push));
    }
    ops
}

/// Assembles a program of opcode choices, each one taken among the opcodes whose
/// needs the stack meets (so that reads go far, not stop at an underflow), a head once
/// and a body many times over, as a bomb is built.
struct Program {
    ops: Vec<(Vec<u8>, Effect)>,
    /// The values above each mark (the first: below every mark).
    above: Vec<usize>,
    out: Vec<u8>,
}

impl Program {
    fn emit(&mut self, choice: u16) {
        let v = *self.above.last().unwrap();
        let marks = self.above.len() - 1;
        let valid: Vec<usize> = (0..self.ops.len())
            .filter(|&i| match self.ops[i].1 {
                Effect::Push | Effect::Mark => true,
                Effect::Take(n, _) => v >= n,
                Effect::Collapse | Effect::Drop => marks > 0,
            })
            .collect();
        let i = valid[choice as usize % valid.len()];
        let (bytes, effect) = &self.ops[i];
        self.out.extend(bytes);
        let top = self.above.last_mut().unwrap();
        match *effect {
            Effect::Push => *top += 1,
            Effect::Mark => self.above.push(0),
            Effect::Take(n, keeps) => *top = *top - n + keeps as usize,
            Effect::Collapse => {
                self.above.pop();
                *self.above.last_mut().unwrap() += 1;
            }
            Effect::Drop => {
                self.above.pop();
            }
        }
    }
}

fn hostile() -> impl Strategy<Value = Vec<u8>> {
    (
        prop::collection::vec(any::<u16>(), 1..60),
        prop::collection::vec(any::<u16>(), 1..10),
        0usize..3_000,
    )
        .prop_map(|(head, body, times)| {
            let mut p = Program {
                ops: ops(),
                above: vec![0],
                out: vec![0x80, 4],
            };
            // Memo slots 0 to 3 hold something from the start.
            for k in 0..4u8 {
                p.out.extend([b')', b'q', k, b'0']);
            }
            head.iter().for_each(|&c| p.emit(c));
            for _ in 0..times {
                body.iter().for_each(|&c| p.emit(c));
            }
            p.out.extend(b"N.");
            p.out
        })
}

#[test]
fn hostile_pickles_take_a_small_multiple_of_their_size() {
    for (name, bytes) in attack_shapes() {
        check(name, bytes);
    }

    // What a robot sends: two 480 x 640 cameras. Their bytes are views of the message,
    // so reading it allocates a fraction of it.
    let cam = vec![9u8; 480 * 640 * 3];
    let real = P::new().observation(|p| {
        p.str("shoulder.pos")
            .op(&[b'G', 0x3f, 0xf8, 0, 0, 0, 0, 0, 0])
            .str("task")
            .str("pick up the red cube")
            .str("front")
            .array(&cam, 480, 640)
            .str("wrist")
            .array(&cam, 480, 640)
    });
    let n = real.0.len();
    let mut read = None;
    let (peak, total) = measured(|| read = Some(observation_read(real.0)));
    read.unwrap().unwrap();
    assert!(
        peak < n / 8 && total < n / 8,
        "{n} bytes: {peak} at the peak, {total} in all"
    );

    let mut runner = TestRunner::new(Config {
        cases: 64,
        ..Config::default()
    });
    runner
        .run(&hostile(), |bytes| {
            check("a random pickle", bytes);
            Ok(())
        })
        .unwrap();
}
