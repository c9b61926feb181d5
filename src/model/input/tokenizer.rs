//! Prompt tokenization: a model directory's `tokenizer.json` (Hugging Face `tokenizers`),
//! or the built-in byte-level tokenizer.
//!
//! The byte-level tokenizer maps each UTF-8 byte `b` of the prompt to id `b + 3`, after a
//! BOS token; ids 0, 1 and 2 are PAD, EOS and BOS as in Gemma's vocabulary. It needs a
//! vocabulary of at least 259 entries and keeps the seeded presets self-contained.

use std::path::Path;

use crate::model::error::{ModelError, Result};

pub const PAD_ID: u32 = 0;
pub const EOS_ID: u32 = 1;
pub const BOS_ID: u32 = 2;
pub const BYTE_OFFSET: u32 = 3;
pub const BYTE_VOCAB: usize = 256 + BYTE_OFFSET as usize;

pub enum PromptTokenizer {
    Bytes,
    /// `tokenizer.json`; its post-processor is trusted to add BOS.
    Hf(Box<tokenizers::Tokenizer>),
}

/// Token ids of one prompt, truncated to the model's limit.
#[derive(Debug, Clone, PartialEq)]
pub struct PromptTokens {
    pub ids: Vec<u32>,
    pub truncated: bool,
}

impl PromptTokenizer {
    pub fn from_file(path: &Path) -> Result<PromptTokenizer> {
        let t = tokenizers::Tokenizer::from_file(path).map_err(|e| ModelError::io(path, e))?;
        Ok(PromptTokenizer::Hf(Box::new(t)))
    }

    pub fn name(&self) -> &'static str {
        match self {
            PromptTokenizer::Bytes => "bytes",
            PromptTokenizer::Hf(_) => "tokenizer.json",
        }
    }

    /// The smallest vocabulary this tokenizer's ids fit in.
    pub fn vocab_size(&self) -> usize {
        match self {
            PromptTokenizer::Bytes => BYTE_VOCAB,
            PromptTokenizer::Hf(t) => t.get_vocab_size(true),
        }
    }

    /// Tokenizes `text` (already formatted for the model variant), keeping at most
    /// `max_tokens`: longer prompts are truncated at the end, as openpi does.
    pub fn encode(&self, text: &str, max_tokens: usize) -> Result<PromptTokens> {
        let mut ids = match self {
            PromptTokenizer::Bytes => std::iter::once(BOS_ID)
                .chain(text.bytes().map(|b| b as u32 + BYTE_OFFSET))
                .collect::<Vec<_>>(),
            PromptTokenizer::Hf(t) => t
                .encode(text, true)
                .map_err(|e| ModelError::Tokenizer(e.to_string()))?
                .get_ids()
                .to_vec(),
        };
        let truncated = ids.len() > max_tokens;
        ids.truncate(max_tokens);
        Ok(PromptTokens { ids, truncated })
    }
}

/// openpi's prompt cleaning: trimmed, underscores and newlines as spaces.
pub fn clean_prompt(prompt: &str) -> String {
    prompt.trim().replace(['_', '\n'], " ")
}

/// pi0's prompt text: the cleaned task followed by a newline.
pub fn pi0_prompt(prompt: &str) -> String {
    format!("{}\n", clean_prompt(prompt))
}

/// LeRobot's pi0 prompt text: the task as given, with a newline appended when it has
/// none (its preprocessor does not clean the task as openpi does).
pub fn lerobot_pi0_prompt(prompt: &str) -> String {
    if prompt.ends_with('\n') {
        prompt.to_string()
    } else {
        format!("{prompt}\n")
    }
}

/// pi0.5's prompt text: the state (in [-1, 1] after normalisation) discretised into 256
/// bins and written after the task.
pub fn pi05_prompt(prompt: &str, state: &[f32]) -> String {
    let bins: Vec<String> = state
        .iter()
        .map(|&s| discretize_state(s).to_string())
        .collect();
    format!(
        "Task: {}, State: {};\nAction: ",
        clean_prompt(prompt),
        bins.join(" ")
    )
}

/// Bin of `x` among 256 equal bins over [-1, 1]: numpy's
/// `digitize(x, linspace(-1, 1, 257)[:-1]) - 1`, as openpi and LeRobot write it, so a
/// value below -1 is bin -1 and one at or above the last edge is bin 255.
pub fn discretize_state(x: f32) -> i32 {
    let edges = |i: i32| -1.0f64 + 2.0 * i as f64 / 256.0;
    let x = x as f64;
    // digitize: the number of left edges <= x (they ascend), minus one.
    let count = (0..256).take_while(|&i| x >= edges(i)).count() as i32;
    count - 1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_tokenizer_adds_bos_and_offsets_bytes() {
        let t = PromptTokenizer::Bytes;
        let p = t.encode("ab", 10).unwrap();
        assert_eq!(p.ids, vec![BOS_ID, 97 + 3, 98 + 3]);
        assert!(!p.truncated);
        let p = t.encode("abcdef", 4).unwrap();
        assert_eq!(p.ids.len(), 4);
        assert!(p.truncated);
        assert!(t
            .encode("é", 10)
            .unwrap()
            .ids
            .iter()
            .all(|&i| (i as usize) < BYTE_VOCAB));
    }

    #[test]
    fn prompts_are_formatted_like_openpi() {
        assert_eq!(pi0_prompt(" pick_up the\ncube "), "pick up the cube\n");
        assert_eq!(
            pi05_prompt("go", &[-1.0, 0.0, 0.999, 1.0]),
            "Task: go, State: 0 128 255 255;\nAction: "
        );
        // numpy's digitize puts values below the first edge in bin -1 and values past
        // the last edge in the last bin; openpi and LeRobot write those as they are.
        assert_eq!(discretize_state(-5.0), -1);
        assert_eq!(discretize_state(-0.99), 1);
        assert_eq!(discretize_state(7.0), 255);
        assert_eq!(lerobot_pi0_prompt(" pick_up"), " pick_up\n");
        assert_eq!(lerobot_pi0_prompt("go\n"), "go\n");
    }

    #[test]
    fn hf_tokenizer_file_loads() {
        use tokenizers::models::wordlevel::WordLevel;
        let vocab = [
            ("[UNK]".to_string(), 0u32),
            ("pick".to_string(), 1),
            ("cube".to_string(), 2),
        ];
        let model = WordLevel::builder()
            .vocab(vocab.into_iter().collect())
            .unk_token("[UNK]".into())
            .build()
            .unwrap();
        let mut tok = tokenizers::Tokenizer::new(model);
        tok.with_pre_tokenizer(Some(tokenizers::pre_tokenizers::whitespace::Whitespace {}));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tokenizer.json");
        tok.save(&path, false).unwrap();
        let t = PromptTokenizer::from_file(&path).unwrap();
        assert_eq!(t.encode("pick the cube", 8).unwrap().ids, vec![1, 0, 2]);
        assert!(PromptTokenizer::from_file(&dir.path().join("missing.json")).is_err());
    }
}
