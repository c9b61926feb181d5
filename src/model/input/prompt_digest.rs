//! What a session's caches remember of its prompt.
//!
//! The reuse key and the committed chunk only need to tell whether the next request's
//! prompt is the same one. Keeping the prompt itself would let each session hold as many
//! bytes as a request may carry (megabytes) outside every cache byte count, so they keep
//! its SHA-256 and length instead: 40 bytes whatever was sent.

use sha2::{Digest, Sha256};

#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct PromptDigest {
    len: usize,
    sha256: [u8; 32],
}

impl PromptDigest {
    pub fn of(prompt: &str) -> PromptDigest {
        PromptDigest {
            len: prompt.len(),
            sha256: Sha256::digest(prompt.as_bytes()).into(),
        }
    }

    /// Bytes it takes to keep.
    pub const fn size_bytes() -> usize {
        std::mem::size_of::<PromptDigest>()
    }
}

impl From<&str> for PromptDigest {
    fn from(prompt: &str) -> PromptDigest {
        PromptDigest::of(prompt)
    }
}

impl std::fmt::Debug for PromptDigest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let head: String = self.sha256[..4]
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        write!(f, "PromptDigest({} bytes, sha256 {head}…)", self.len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equal_prompts_and_only_those_match_in_fixed_bytes() {
        let long = "pick up the cube ".repeat(100_000);
        assert_eq!(PromptDigest::of(&long), PromptDigest::of(&long.clone()));
        assert_ne!(PromptDigest::of(&long), PromptDigest::of(&long[1..]));
        assert_ne!(PromptDigest::of("pick"), PromptDigest::of("place"));
        assert_ne!(PromptDigest::of(""), PromptDigest::of("a"));
        assert_eq!(PromptDigest::size_bytes(), 40);
    }
}
