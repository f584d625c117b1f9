//! A word-level tokenizer for the benchmark tier: its vocabulary is built from
//! the training instructions, and words it has not seen map to `[UNK]`, so
//! that paraphrase perturbations with unseen words are honest.
//!
//! The advantage conditioning of the paper appends "Advantage: positive" or
//! "Advantage: negative" to the prompt (openpi turns the "\n" before it into a
//! space); the unconditional prompt has nothing appended. Those words are
//! always in the vocabulary.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Padding token id.
pub const PAD: u32 = 0;
/// Unknown-word token id.
pub const UNK: u32 = 1;

/// The advantage label appended to a prompt.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum AdvantageLabel {
    /// "Advantage: positive".
    Positive,
    /// "Advantage: negative".
    Negative,
}

impl AdvantageLabel {
    /// The text appended to the prompt.
    pub fn suffix(self) -> &'static str {
        match self {
            AdvantageLabel::Positive => "Advantage: positive",
            AdvantageLabel::Negative => "Advantage: negative",
        }
    }
}

/// The prompt for a task, with an optional advantage label.
pub fn prompt(task: &str, label: Option<AdvantageLabel>) -> String {
    match label {
        None => task.to_string(),
        Some(l) => format!("{task} {}", l.suffix()),
    }
}

/// A prompt with more tokens than the policy's prompt length: it would have
/// been cut, and with it (at the end of the prompt) the advantage label.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "the prompt {prompt:?} is {tokens} tokens, more than the policy's max_prompt_len of {max_len}"
)]
pub struct PromptTooLong {
    /// The prompt.
    pub prompt: String,
    /// Its length in tokens.
    pub tokens: usize,
    /// The tokenizer's (and the policy's) prompt length.
    pub max_len: usize,
}

/// Word-level vocabulary.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WordTokenizer {
    /// Word → id (ids 0 and 1 are `[PAD]` and `[UNK]`).
    vocab: BTreeMap<String, u32>,
    /// Prompt length in tokens (a longer prompt is an error, never cut).
    pub max_len: usize,
}

fn words(text: &str) -> impl Iterator<Item = String> + '_ {
    // Lowercase; punctuation (":" of "Advantage:") is its own token.
    text.split(|c: char| c.is_whitespace())
        .flat_map(|w| {
            let mut out = Vec::new();
            let mut cur = String::new();
            for ch in w.chars() {
                if ch.is_alphanumeric() || ch == '_' || ch == '-' {
                    cur.extend(ch.to_lowercase());
                } else {
                    if !cur.is_empty() {
                        out.push(std::mem::take(&mut cur));
                    }
                    out.push(ch.to_string());
                }
            }
            if !cur.is_empty() {
                out.push(cur);
            }
            out
        })
        .filter(|w| !w.is_empty())
}

impl WordTokenizer {
    /// A vocabulary of every word in `texts`, plus the advantage words.
    pub fn build<'a>(texts: impl IntoIterator<Item = &'a str>, max_len: usize) -> Self {
        let mut vocab = BTreeMap::new();
        vocab.insert("[PAD]".to_string(), PAD);
        vocab.insert("[UNK]".to_string(), UNK);
        let add = |w: String, vocab: &mut BTreeMap<String, u32>| {
            let next = vocab.len() as u32;
            vocab.entry(w).or_insert(next);
        };
        for l in [AdvantageLabel::Positive, AdvantageLabel::Negative] {
            for w in words(l.suffix()) {
                add(w, &mut vocab);
            }
        }
        let mut all: Vec<String> = texts
            .into_iter()
            .flat_map(|t| words(t).collect::<Vec<_>>())
            .collect();
        all.sort();
        all.dedup();
        for w in all {
            add(w, &mut vocab);
        }
        Self { vocab, max_len }
    }

    /// Vocabulary size.
    pub fn len(&self) -> usize {
        self.vocab.len()
    }

    /// Whether the vocabulary is empty (never: it holds the special tokens).
    pub fn is_empty(&self) -> bool {
        self.vocab.is_empty()
    }

    /// Token ids, padded with `[PAD]` to `max_len`, and the validity mask;
    /// a prompt of more than `max_len` tokens is an error (cutting it would
    /// drop the advantage label at its end).
    pub fn encode(&self, text: &str) -> Result<(Vec<u32>, Vec<u8>), PromptTooLong> {
        let mut ids: Vec<u32> = words(text)
            .map(|w| self.vocab.get(&w).copied().unwrap_or(UNK))
            .collect();
        let n = ids.len();
        if n > self.max_len {
            return Err(PromptTooLong {
                prompt: text.to_string(),
                tokens: n,
                max_len: self.max_len,
            });
        }
        ids.resize(self.max_len, PAD);
        let mut mask = vec![1u8; n];
        mask.resize(self.max_len, 0);
        Ok((ids, mask))
    }

    /// The words of `text` as this tokenizer splits them (lowercased,
    /// punctuation its own token): what `encode` maps to ids.
    pub fn words(text: &str) -> Vec<String> {
        words(text).collect()
    }

    /// The number of tokens of `text` (its words as `encode` splits them).
    pub fn token_count(text: &str) -> usize {
        words(text).count()
    }

    /// The prompt length that holds every one of `instructions` with either
    /// advantage label appended: the longest instruction plus the longest
    /// suffix, in tokens.
    pub fn prompt_len_for<'a>(instructions: impl IntoIterator<Item = &'a str>) -> usize {
        let suffix = [AdvantageLabel::Positive, AdvantageLabel::Negative]
            .iter()
            .map(|l| Self::token_count(l.suffix()))
            .max()
            .unwrap_or(0);
        let longest = instructions
            .into_iter()
            .map(Self::token_count)
            .max()
            .unwrap_or(0);
        // `prompt` joins with a space, which adds no token.
        longest + suffix
    }

    /// How many words of `text` are unknown.
    pub fn unknown_words(&self, text: &str) -> usize {
        words(text).filter(|w| !self.vocab.contains_key(w)).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encodes_with_unknowns_padding_and_advantage_words() {
        let t = WordTokenizer::build(["push the red block", "pick up the object"], 8);
        let enc = |text: &str| t.encode(text).unwrap();
        let (ids, mask) = enc(&prompt("push the red cube", Some(AdvantageLabel::Positive)));
        assert_eq!(ids.len(), 8);
        assert_eq!(ids[3], UNK, "cube is unseen");
        assert_eq!(mask, vec![1, 1, 1, 1, 1, 1, 1, 0]);
        assert_eq!(t.unknown_words("push the red cube"), 1);
        let (neg, _) = enc(&prompt("push the red cube", Some(AdvantageLabel::Negative)));
        assert_ne!(ids, neg);
        let (none, m) = enc(&prompt("push the red cube", None));
        assert_eq!(&none[..4], &ids[..4]);
        assert_eq!(m.iter().filter(|&&v| v == 1).count(), 4);
    }

    #[test]
    fn an_over_long_prompt_is_an_error_never_cut() {
        let task = "put the red block on the left and the blue block on the right";
        assert_eq!(WordTokenizer::token_count(task), 14);
        let need = WordTokenizer::prompt_len_for([task, "push the block"]);
        assert_eq!(need, 17, "14 words + `advantage` `:` `positive`");
        let short = WordTokenizer::build([task], need - 1);
        let long = prompt(task, Some(AdvantageLabel::Positive));
        let err = short.encode(&long).unwrap_err();
        assert_eq!((err.tokens, err.max_len), (17, 16));
        assert!(err.to_string().contains(&long), "{err}");
        let fits = WordTokenizer::build([task], need);
        let (ids, mask) = fits.encode(&long).unwrap();
        assert!(mask.iter().all(|&m| m == 1));
        assert_eq!(ids[16], fits.encode("positive").unwrap().0[0]);
        assert_ne!(ids[16], UNK);
    }
}
