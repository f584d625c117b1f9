//! How frames are grouped into episodes.
//!
//! Every per-frame array in distal (distances, rewards, returns, values,
//! advantages, labels) is laid out episode after episode, frames in time
//! order, exactly as a LeRobot dataset's global `index`. [`EpisodeLayout`]
//! records where each episode starts and ends.

use std::ops::Range;

use crate::error::{Result, invalid};

/// Contiguous episode boundaries over a flat array of frames.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeLayout {
    /// `offsets[e]..offsets[e + 1]` are the frames of episode `e`.
    offsets: Vec<usize>,
}

impl EpisodeLayout {
    /// Builds a layout from episode lengths. Every length must be at least 1.
    pub fn from_lengths(lengths: &[usize]) -> Result<Self> {
        if lengths.is_empty() {
            return Err(invalid("episode layout: no episodes"));
        }
        let mut offsets = Vec::with_capacity(lengths.len() + 1);
        offsets.push(0);
        for (e, &len) in lengths.iter().enumerate() {
            if len == 0 {
                return Err(invalid(format!(
                    "episode layout: episode {e} has no frames"
                )));
            }
            offsets.push(offsets[e] + len);
        }
        Ok(Self { offsets })
    }

    /// Builds a layout from a per-frame episode id (for example LeRobot's
    /// `episode_index` column). The frames of one episode must be contiguous;
    /// ids need not be sorted or dense.
    pub fn from_episode_ids(ids: &[i64]) -> Result<Self> {
        if ids.is_empty() {
            return Err(invalid("episode layout: no frames"));
        }
        let mut offsets = vec![0];
        let mut seen = std::collections::HashSet::new();
        seen.insert(ids[0]);
        for t in 1..ids.len() {
            if ids[t] != ids[t - 1] {
                if !seen.insert(ids[t]) {
                    return Err(invalid(format!(
                        "episode layout: frames of episode id {} are not contiguous (it appears again at frame {t})",
                        ids[t]
                    )));
                }
                offsets.push(t);
            }
        }
        offsets.push(ids.len());
        Ok(Self { offsets })
    }

    /// Number of episodes.
    pub fn n_episodes(&self) -> usize {
        self.offsets.len() - 1
    }

    /// Total number of frames.
    pub fn n_frames(&self) -> usize {
        *self.offsets.last().expect("offsets is never empty")
    }

    /// Frame range of episode `e`.
    pub fn range(&self, e: usize) -> Range<usize> {
        self.offsets[e]..self.offsets[e + 1]
    }

    /// Length of episode `e`.
    pub fn len_of(&self, e: usize) -> usize {
        self.offsets[e + 1] - self.offsets[e]
    }

    /// All episode lengths.
    pub fn lengths(&self) -> Vec<usize> {
        self.offsets.windows(2).map(|w| w[1] - w[0]).collect()
    }

    /// Iterates over the frame ranges of all episodes.
    pub fn ranges(&self) -> impl Iterator<Item = Range<usize>> + '_ {
        self.offsets.windows(2).map(|w| w[0]..w[1])
    }

    /// Episode number (0-based, in layout order) of every frame.
    pub fn episode_of_frames(&self) -> Vec<usize> {
        let mut out = Vec::with_capacity(self.n_frames());
        for (e, r) in self.ranges().enumerate() {
            out.extend(std::iter::repeat_n(e, r.len()));
        }
        out
    }

    /// Checks that a per-frame array has one entry per frame.
    pub fn check_frames(&self, what: &str, len: usize) -> Result<()> {
        if len != self.n_frames() {
            return Err(invalid(format!(
                "{what} has {len} entries but the episodes hold {} frames",
                self.n_frames()
            )));
        }
        Ok(())
    }

    /// Checks that a per-episode array has one entry per episode.
    pub fn check_episodes(&self, what: &str, len: usize) -> Result<()> {
        if len != self.n_episodes() {
            return Err(invalid(format!(
                "{what} has {len} entries but there are {} episodes",
                self.n_episodes()
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lengths_and_ids_agree() {
        let a = EpisodeLayout::from_lengths(&[3, 1, 2]).unwrap();
        let b = EpisodeLayout::from_episode_ids(&[7, 7, 7, 2, 5, 5]).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.n_episodes(), 3);
        assert_eq!(a.n_frames(), 6);
        assert_eq!(a.range(2), 4..6);
        assert_eq!(a.episode_of_frames(), vec![0, 0, 0, 1, 2, 2]);
    }

    #[test]
    fn rejects_bad_layouts() {
        assert!(EpisodeLayout::from_lengths(&[]).is_err());
        assert!(EpisodeLayout::from_lengths(&[2, 0]).is_err());
        assert!(EpisodeLayout::from_episode_ids(&[]).is_err());
        let e = EpisodeLayout::from_episode_ids(&[1, 1, 2, 1]).unwrap_err();
        assert!(e.to_string().contains("not contiguous"), "{e}");
    }
}
