//! The reward ablations of the studies beyond the paper: one change to
//! DistAL's reward per arm, named as in `studies.ablations`.

use std::fmt;
use std::str::FromStr;

use anyhow::{Result, bail};
use distal_core::reward::DistalRewardConfig;

use crate::pipeline::detect::DetectorId;

/// The ablations the paper lists as missing (§VI): the terminal penalty,
/// the reward normalisation, other detectors as the reward, and k.
pub const STANDARD: [&str; 8] = [
    "no_terminal_penalty",
    "minmax",
    "no_rescale",
    "reward=mahalanobis",
    "reward=vae",
    "k=1",
    "k=5",
    "k=50",
];

/// `standard` stands for [`STANDARD`]; anything else for itself.
pub fn expand(name: &str) -> Vec<String> {
    if name == "standard" {
        STANDARD.iter().map(|s| s.to_string()).collect()
    } else {
        vec![name.to_string()]
    }
}

/// One change to DistAL's reward, the rest of the method as in the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ablation {
    /// No terminal failure penalty (`c_fail = 0`).
    NoTerminalPenalty,
    /// Min-max normalisation of the distances (percentiles 0 and 100
    /// instead of 1 and 99).
    MinMax,
    /// No rescale of the rewards to mean −1.
    NoRescale,
    /// The authors' relative mode: each episode's first-frame distance is
    /// subtracted.
    Relative,
    /// Another detector's score as the distance (never the paper's kNN).
    Reward(DetectorId),
    /// kNN with this many neighbours.
    K(usize),
}

impl FromStr for Ablation {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "no_terminal_penalty" => Self::NoTerminalPenalty,
            "minmax" => Self::MinMax,
            "no_rescale" => Self::NoRescale,
            "relative" => Self::Relative,
            _ => {
                if let Some(d) = s.strip_prefix("reward=") {
                    let others = &DetectorId::ALL[1..];
                    match d.parse::<DetectorId>() {
                        Ok(det) if others.contains(&det) => Self::Reward(det),
                        _ => {
                            let names: Vec<String> = others.iter().map(|d| d.to_string()).collect();
                            bail!(
                                "`{s}`: the reward detector must be one of {} (knn_pre_lm is DistAL itself)",
                                names.join(", ")
                            )
                        }
                    }
                } else if let Some(k) = s.strip_prefix("k=") {
                    match k.parse::<usize>() {
                        Ok(k) if k > 0 => Self::K(k),
                        _ => bail!("`{s}`: k must be a positive integer"),
                    }
                } else {
                    bail!(
                        "unknown ablation `{s}` (choose from no_terminal_penalty, minmax, no_rescale, relative, reward=<detector>, k=<K>, or standard)"
                    )
                }
            }
        })
    }
}

impl fmt::Display for Ablation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NoTerminalPenalty => write!(f, "no_terminal_penalty"),
            Self::MinMax => write!(f, "minmax"),
            Self::NoRescale => write!(f, "no_rescale"),
            Self::Relative => write!(f, "relative"),
            Self::Reward(d) => write!(f, "reward={d}"),
            Self::K(k) => write!(f, "k={k}"),
        }
    }
}

impl Ablation {
    /// A name usable in a stage directory: `abl_k50`, `abl_reward_vae`.
    pub fn slug(&self) -> String {
        match self {
            Self::Reward(d) => format!("abl_reward_{d}"),
            Self::K(k) => format!("abl_k{k}"),
            other => format!("abl_{other}"),
        }
    }

    /// The reward configuration of this arm.
    pub fn reward(&self, base: DistalRewardConfig) -> DistalRewardConfig {
        match self {
            Self::NoTerminalPenalty => DistalRewardConfig {
                c_fail: 0.0,
                ..base
            },
            Self::MinMax => DistalRewardConfig {
                p_lo: 0.0,
                p_hi: 100.0,
                ..base
            },
            Self::NoRescale => DistalRewardConfig {
                rescale_to_mean: false,
                ..base
            },
            Self::Relative => DistalRewardConfig {
                relative: true,
                ..base
            },
            Self::Reward(_) | Self::K(_) => base,
        }
    }

    /// The detector whose scores the arm's reward is computed from.
    pub fn scores(&self) -> DetectorId {
        match self {
            Self::Reward(d) => *d,
            Self::K(k) => DetectorId::KnnPreLm { k: Some(*k) },
            _ => DetectorId::KNN,
        }
    }

    /// What the arm changes, for the report.
    pub fn describe(&self) -> String {
        match self {
            Self::NoTerminalPenalty => "no terminal failure penalty (c_fail = 0)".into(),
            Self::MinMax => "min-max normalisation (p0/p100 instead of p1/p99)".into(),
            Self::NoRescale => "no rescale of the rewards to mean −1".into(),
            Self::Relative => "relative distances (minus each episode's first frame)".into(),
            Self::Reward(d) => format!("{d} score as the distance"),
            Self::K(k) => format!("kNN with k = {k}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_bad_ones_are_named() {
        for s in STANDARD.iter().chain(&["relative", "reward=variance"]) {
            let a: Ablation = s.parse().unwrap();
            assert_eq!(a.to_string(), *s);
        }
        assert_eq!("k=50".parse::<Ablation>().unwrap().slug(), "abl_k50");
        assert_eq!(
            "reward=vae".parse::<Ablation>().unwrap().slug(),
            "abl_reward_vae"
        );
        for bad in [
            "k=0",
            "k=x",
            "reward=knn_pre_lm",
            "reward=knn_pre_lm_k5",
            "reward=foo",
            "terminal",
        ] {
            let e = bad.parse::<Ablation>().unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
        }
        assert_eq!(expand("standard").len(), STANDARD.len());
        assert_eq!(expand("minmax"), vec!["minmax".to_string()]);
    }

    #[test]
    fn each_arm_changes_one_thing() {
        let base = DistalRewardConfig::default();
        let a = |s: &str| s.parse::<Ablation>().unwrap();
        assert_eq!(a("no_terminal_penalty").reward(base).c_fail, 0.0);
        let m = a("minmax").reward(base);
        assert_eq!((m.p_lo, m.p_hi), (0.0, 100.0));
        assert!(!a("no_rescale").reward(base).rescale_to_mean);
        assert!(a("relative").reward(base).relative);
        assert_eq!(a("k=5").reward(base), base);
        assert_eq!(a("k=5").scores().to_string(), "knn_pre_lm_k5");
        assert_eq!(a("reward=vae").scores(), DetectorId::Vae);
        assert_eq!(a("minmax").scores(), DetectorId::KNN);
    }
}
