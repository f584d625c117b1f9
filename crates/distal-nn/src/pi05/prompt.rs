//! pi0.5 prompts through the PaliGemma tokenizer, with the advantage suffix.
//!
//! * [`PromptFormat::LeRobotState`] (LeRobot, always): the normalised state
//!   is padded to `max_state_dim`, discretised into 256 bins over [-1, 1] and
//!   written into `"Task: {task}, State: {ints};\nAction: "`, encoded with
//!   `<bos>`.
//! * [`PromptFormat::OpenpiNoState`] (openpi `pi05_libero`): the task alone,
//!   encoded with `<bos>`, then `"\n"` encoded on its own.
//!
//! In both the task is cleaned first (trimmed, `_` and `\n` become spaces).
//! The advantage label is appended to the task as `"\nAdvantage: positive"`
//! (or `negative`) before cleaning, so it reads `"task Advantage: positive"`;
//! the unconditional prompt has nothing appended.

use candle_core::{Device, Tensor};

use crate::hf_tokenizer::{HfTokenizer, Padded, TokenizerError, pad_ids, to_tensors};

/// Which prompt pi0.5 was trained with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PromptFormat {
    /// LeRobot's discrete-state prompt (the default of LeRobot checkpoints).
    #[default]
    LeRobotState,
    /// openpi's no-state prompt (`pi05_libero`).
    OpenpiNoState,
}

/// The task with the advantage suffix: `task + "\nAdvantage: positive"`
/// (`Some(true)`), `"…negative"` (`Some(false)`) or the task alone (`None`,
/// the unconditional branch).
pub fn with_advantage(task: &str, advantage: Option<bool>) -> String {
    match advantage {
        None => task.to_string(),
        Some(true) => format!("{task}\nAdvantage: positive"),
        Some(false) => format!("{task}\nAdvantage: negative"),
    }
}

/// openpi's / LeRobot's task cleaning: trimmed, `_` and `\n` become spaces.
pub fn clean_task(task: &str) -> String {
    task.trim().replace(['_', '\n'], " ")
}

/// The state padded with zeros to `max_state_dim` and discretised into 256
/// bins over [-1, 1] (`np.digitize(s, linspace(-1, 1, 257)[:-1]) − 1`: −1
/// below −1, 255 from 1 − 2/256 up).
pub fn discretize_state(state: &[f32], max_state_dim: usize) -> Vec<i32> {
    let mut s: Vec<f64> = state.iter().map(|&x| f64::from(x)).collect();
    if s.len() < max_state_dim {
        s.resize(max_state_dim, 0.0);
    }
    let step = 2.0 / 256.0;
    s.iter()
        .map(|&x| {
            // The number of bin edges −1 + k·step (k < 256) at or below x.
            let count = (0..256)
                .take_while(|&k| -1.0 + f64::from(k) * step <= x)
                .count() as i32;
            count - 1
        })
        .collect()
}

/// Builds pi0.5 prompts.
#[derive(Debug)]
pub struct PromptBuilder {
    tokenizer: HfTokenizer,
    /// The format.
    pub format: PromptFormat,
    /// Prompt length (`tokenizer_max_length`).
    pub max_len: usize,
    /// State padding width (`max_state_dim`).
    pub max_state_dim: usize,
}

impl PromptBuilder {
    /// A builder over a loaded tokenizer.
    pub fn new(
        tokenizer: HfTokenizer,
        format: PromptFormat,
        max_len: usize,
        max_state_dim: usize,
    ) -> Self {
        Self {
            tokenizer,
            format,
            max_len,
            max_state_dim,
        }
    }

    /// The tokenizer.
    pub fn tokenizer(&self) -> &HfTokenizer {
        &self.tokenizer
    }

    /// The prompt text before tokenisation (for the discrete-state format,
    /// `state` is the normalised state and is required).
    pub fn text(
        &self,
        task: &str,
        state: Option<&[f32]>,
        advantage: Option<bool>,
    ) -> Result<String, TokenizerError> {
        let cleaned = clean_task(&with_advantage(task, advantage));
        match self.format {
            PromptFormat::OpenpiNoState => Ok(cleaned),
            PromptFormat::LeRobotState => {
                let Some(state) = state else {
                    return Err(TokenizerError::Encode {
                        path: self.tokenizer.path().to_path_buf(),
                        text: cleaned,
                        msg: "the discrete-state prompt needs the (normalised) state".into(),
                    });
                };
                let ints = discretize_state(state, self.max_state_dim)
                    .iter()
                    .map(|i| i.to_string())
                    .collect::<Vec<_>>()
                    .join(" ");
                Ok(format!("Task: {cleaned}, State: {ints};\nAction: "))
            }
        }
    }

    /// Ids and mask of one prompt, `max_len` long.
    pub fn build(
        &self,
        task: &str,
        state: Option<&[f32]>,
        advantage: Option<bool>,
    ) -> Result<Padded, TokenizerError> {
        let text = self.text(task, state, advantage)?;
        let ids = match self.format {
            PromptFormat::LeRobotState => self.tokenizer.encode(&text, true)?,
            PromptFormat::OpenpiNoState => {
                let mut ids = self.tokenizer.encode(&text, true)?;
                ids.extend(self.tokenizer.encode("\n", false)?);
                ids
            }
        };
        // openpi pads with 0 (False); LeRobot with the tokenizer's pad id
        // (0 for PaliGemma).
        let pad = match self.format {
            PromptFormat::LeRobotState => self.tokenizer.pad_id(),
            PromptFormat::OpenpiNoState => 0,
        };
        Ok(pad_ids(ids, self.max_len, pad))
    }

    /// A batch of prompts as `(B, max_len)` id and mask tensors; `states`
    /// and `advantages` are per sample (or empty / `None`).
    pub fn batch(
        &self,
        tasks: &[&str],
        states: Option<&[Vec<f32>]>,
        advantages: &[Option<bool>],
        device: &Device,
    ) -> Result<(Tensor, Tensor), TokenizerError> {
        let rows = tasks
            .iter()
            .enumerate()
            .map(|(i, task)| {
                let state = states.and_then(|s| s.get(i)).map(Vec::as_slice);
                self.build(task, state, advantages.get(i).copied().flatten())
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(to_tensors(&rows, device)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn discretisation_matches_numpy_digitize() {
        // np.digitize(x, np.linspace(-1, 1, 257)[:-1]) - 1
        let got = discretize_state(&[-1.5, -1.0, -0.99, 0.0, 0.5, 0.99, 1.0, 7.0], 10);
        assert_eq!(got, vec![-1, 0, 1, 128, 192, 254, 255, 255, 128, 128]);
    }

    #[test]
    fn advantage_suffix_and_cleaning() {
        assert_eq!(
            clean_task(&with_advantage(" open_the drawer ", Some(true))),
            "open the drawer  Advantage: positive"
        );
        assert_eq!(with_advantage("t", Some(false)), "t\nAdvantage: negative");
        assert_eq!(with_advantage("t", None), "t");
    }
}
