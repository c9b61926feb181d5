//! What one read may take: a byte budget proportional to its input, charged for every
//! node, stack slot, container item, memo entry and copied byte, by the reader and by the
//! caller's copies out of the tree. Every opcode reads at least one byte and does work in
//! proportion to what it is charged, so the budget bounds the read's time as well as its
//! memory, whatever the opcodes: a pickle that would take more is refused, naming the
//! limit, before it has taken it.

use std::cell::Cell;

/// Bytes a read may take per byte of input. A real observation's images are views of
/// the input and cost nothing; its keys, numbers and containers take well under this.
pub const PER_INPUT_BYTE: usize = 4;
/// And beyond that, for the small pickles (a setup is a few hundred bytes of dicts).
pub const FLOOR: usize = 1 << 20;

/// What a stored index costs (a stack slot, a container item).
pub const ID: usize = std::mem::size_of::<usize>();
/// What a memo entry costs (the hash map's key, value and control bytes, at its load).
pub const MEMO_ENTRY: usize = 48;

/// A read that would take more than its limit.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "reading this {input}-byte pickle takes more than {limit} bytes (at most {PER_INPUT_BYTE} \
     per byte of input plus {} KiB); refused",
    FLOOR >> 10
)]
pub struct OverBudget {
    pub input: usize,
    pub limit: usize,
}

#[derive(Debug)]
pub struct Budget {
    input: usize,
    limit: usize,
    used: Cell<usize>,
}

impl Budget {
    pub fn for_input(input: usize) -> Budget {
        Budget {
            input,
            limit: input.saturating_mul(PER_INPUT_BYTE).saturating_add(FLOOR),
            used: Cell::new(0),
        }
    }

    /// Takes `n` bytes, or refuses once the read would go over its limit.
    pub fn charge(&self, n: usize) -> Result<(), OverBudget> {
        let used = self.used.get().saturating_add(n);
        if used > self.limit {
            return Err(OverBudget {
                input: self.input,
                limit: self.limit,
            });
        }
        self.used.set(used);
        Ok(())
    }

    /// Bytes taken so far.
    pub fn used(&self) -> usize {
        self.used.get()
    }

    pub fn limit(&self) -> usize {
        self.limit
    }
}
