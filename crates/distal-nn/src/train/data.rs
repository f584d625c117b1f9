//! Seeded data order and the seeded noise RNG, both restorable exactly.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{Result, config_err};

/// The ChaCha stream of the noise RNG; data-order epochs use streams
/// `0, 1, 2, …` of the same key, so the two never overlap.
const NOISE_STREAM: u64 = u64::MAX;

/// The permutation of `0..len` that epoch `epoch` visits: a Fisher–Yates
/// shuffle driven by `ChaCha8Rng::seed_from_u64(seed)` on stream `epoch`.
///
/// A pure function of its arguments (the shuffle and its bounded draws are
/// written here, not borrowed from `rand`, so a `rand` upgrade cannot change
/// the order), hence a checkpoint needs only the epoch and the position.
pub fn epoch_permutation(seed: u64, epoch: u64, len: usize) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(epoch);
    let mut perm: Vec<usize> = (0..len).collect();
    for i in (1..len).rev() {
        let j = below(&mut rng, i as u64 + 1) as usize;
        perm.swap(i, j);
    }
    perm
}

/// An unbiased draw from `0..n` (`n > 0`), Lemire's multiply-and-reject.
fn below(rng: &mut ChaCha8Rng, n: u64) -> u64 {
    let threshold = n.wrapping_neg() % n;
    loop {
        let m = u128::from(rng.next_u64()) * u128::from(n);
        if (m as u64) >= threshold {
            return (m >> 64) as u64;
        }
    }
}

/// The noise RNG handed to the loss closure (flow-matching times and
/// noise, label dropout): `ChaCha8Rng::seed_from_u64(seed)` on its own
/// stream.
pub fn noise_rng(seed: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(NOISE_STREAM);
    rng
}

/// Walks through the dataset in seeded epochs: each epoch is a fresh
/// [`epoch_permutation`]; a batch that runs past the end of an epoch
/// continues into the next one, so every sample is seen equally often.
#[derive(Debug, Clone)]
pub struct DataOrder {
    seed: u64,
    len: usize,
    epoch: u64,
    position: usize,
    perm: Vec<usize>,
}

impl DataOrder {
    /// The start of epoch 0 over `len` samples.
    pub fn new(seed: u64, len: usize) -> Result<Self> {
        Self::at(seed, len, 0, 0)
    }

    /// Position `position` of epoch `epoch` (as saved by
    /// [`epoch`](Self::epoch) and [`position`](Self::position)).
    pub fn at(seed: u64, len: usize, epoch: u64, position: usize) -> Result<Self> {
        if len == 0 {
            return Err(config_err("the dataset is empty (dataset_len = 0)"));
        }
        if position >= len {
            return Err(config_err(format!(
                "data position {position} is outside the dataset of {len} samples"
            )));
        }
        Ok(Self {
            seed,
            len,
            epoch,
            position,
            perm: epoch_permutation(seed, epoch, len),
        })
    }

    /// The next `n` sample indices.
    pub fn next_batch(&mut self, n: usize) -> Vec<usize> {
        let mut out = Vec::with_capacity(n);
        while out.len() < n {
            let take = (n - out.len()).min(self.len - self.position);
            out.extend_from_slice(&self.perm[self.position..self.position + take]);
            self.position += take;
            if self.position == self.len {
                self.epoch += 1;
                self.position = 0;
                self.perm = epoch_permutation(self.seed, self.epoch, self.len);
            }
        }
        out
    }

    /// The current epoch (0-based).
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// The position within the current epoch's permutation.
    pub fn position(&self) -> usize {
        self.position
    }

    /// The dataset length.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Always false (an empty dataset is refused).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// The exact state of a [`ChaCha8Rng`], as JSON-friendly text: the key
/// (64 hex digits), the stream and the word position (a decimal string,
/// since it is a 68-bit number).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RngState {
    /// The 32-byte key, in hex.
    pub seed: String,
    /// The ChaCha stream (nonce).
    pub stream: u64,
    /// The position in 32-bit words from the start of the stream.
    pub word_pos: String,
}

impl RngState {
    /// Captures `rng`'s state.
    pub fn capture(rng: &ChaCha8Rng) -> Self {
        let seed = rng.get_seed().iter().map(|b| format!("{b:02x}")).collect();
        Self {
            seed,
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    /// Rebuilds the RNG, which then continues exactly where the captured
    /// one was; the error names the bad field.
    pub fn restore(&self) -> std::result::Result<ChaCha8Rng, String> {
        let s = self.seed.as_bytes();
        if s.len() != 64 {
            return Err(format!(
                "seed: expected 64 hex digits, got {} characters",
                s.len()
            ));
        }
        let mut key = [0u8; 32];
        for (i, k) in key.iter_mut().enumerate() {
            let pair =
                std::str::from_utf8(&s[2 * i..2 * i + 2]).map_err(|e| format!("seed: {e}"))?;
            *k = u8::from_str_radix(pair, 16).map_err(|e| format!("seed: `{pair}`: {e}"))?;
        }
        let pos: u128 = self
            .word_pos
            .parse()
            .map_err(|e| format!("word_pos: `{}`: {e}", self.word_pos))?;
        let mut rng = ChaCha8Rng::from_seed(key);
        rng.set_stream(self.stream);
        rng.set_word_pos(pos);
        Ok(rng)
    }
}
