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

/// Word-level vocabulary.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WordTokenizer {
    /// Word → id (ids 0 and 1 are `[PAD]` and `[UNK]`).
    vocab: BTreeMap<String, u32>,
    /// Prompt length in tokens (longer prompts are truncated).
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

    /// Token ids, padded with `[PAD]` to `max_len`, and the validity mask.
    pub fn encode(&self, text: &str) -> (Vec<u32>, Vec<u8>) {
        let mut ids: Vec<u32> = words(text)
            .map(|w| self.vocab.get(&w).copied().unwrap_or(UNK))
            .take(self.max_len)
            .collect();
        let n = ids.len();
        ids.resize(self.max_len, PAD);
        let mut mask = vec![1u8; n];
        mask.resize(self.max_len, 0);
        (ids, mask)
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
        let (ids, mask) = t.encode(&prompt("push the red cube", Some(AdvantageLabel::Positive)));
        assert_eq!(ids.len(), 8);
        assert_eq!(ids[3], UNK, "cube is unseen");
        assert_eq!(mask, vec![1, 1, 1, 1, 1, 1, 1, 0]);
        assert_eq!(t.unknown_words("push the red cube"), 1);
        let (neg, _) = t.encode(&prompt("push the red cube", Some(AdvantageLabel::Negative)));
        assert_ne!(ids, neg);
        let (none, m) = t.encode(&prompt("push the red cube", None));
        assert_eq!(&none[..4], &ids[..4]);
        assert_eq!(m.iter().filter(|&&v| v == 1).count(), 4);
    }
}
