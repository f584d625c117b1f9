//! The task names and their fixed facts ([`TaskKind`]: name, description,
//! failure visibility, arms, episode length), apart from the tasks' logic
//! so that a variant ([`crate::perturb::Variant`]) can name its task
//! without depending on how tasks build their scenes.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// The tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskKind {
    /// Push a block into a goal circle.
    PushBlock,
    /// Push a T-shaped block onto a goal pose (coverage ≥ 0.95).
    PushT,
    /// Pick an object and place it in a bin; the grasp can slip (hidden mass
    /// and friction).
    PickPlace,
    /// Insert a peg into a slot held steady by the other arm (the ethernet
    /// analogue).
    PegInsert,
    /// Pull a cap off a pen body held by the other arm (the pen-lid analogue):
    /// hidden friction decides.
    CapPull,
    /// Sort a red and a blue block into the zones the instruction names.
    SortBlocks,
}

/// Whether a task's failures show in the camera images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureVisibility {
    /// Misses, overshoots and misalignments are visible as they develop.
    Visual,
    /// Failures come from hidden physical parameters (mass, friction) and
    /// look like successes until late.
    Hidden,
}

impl TaskKind {
    /// Every task.
    pub const ALL: [TaskKind; 6] = [
        TaskKind::PushBlock,
        TaskKind::PushT,
        TaskKind::PickPlace,
        TaskKind::PegInsert,
        TaskKind::CapPull,
        TaskKind::SortBlocks,
    ];

    /// The name used in variant strings.
    pub fn name(self) -> &'static str {
        match self {
            TaskKind::PushBlock => "push_block",
            TaskKind::PushT => "push_t",
            TaskKind::PickPlace => "pick_place",
            TaskKind::PegInsert => "peg_insert",
            TaskKind::CapPull => "cap_pull",
            TaskKind::SortBlocks => "sort_blocks",
        }
    }

    /// A one-line description.
    pub fn describe(self) -> &'static str {
        match self {
            TaskKind::PushBlock => {
                "push a block into a goal circle (visible misses and overshoots)"
            }
            TaskKind::PushT => "push a T block onto a goal pose, success at coverage >= 0.95",
            TaskKind::PickPlace => {
                "pick an object and place it in a bin; hidden mass/friction make grasps slip"
            }
            TaskKind::PegInsert => {
                "insert a peg into a slot held steady by the other arm (ethernet analogue)"
            }
            TaskKind::CapPull => {
                "pull a cap off a pen held by the other arm; hidden friction decides (pen-lid analogue)"
            }
            TaskKind::SortBlocks => {
                "sort a red and a blue block into the zones the instruction names"
            }
        }
    }

    /// Whether failures are visible.
    pub fn visibility(self) -> FailureVisibility {
        match self {
            TaskKind::PickPlace | TaskKind::CapPull => FailureVisibility::Hidden,
            _ => FailureVisibility::Visual,
        }
    }

    /// Arms the task uses (1 or 2).
    pub fn arms(self) -> usize {
        match self {
            TaskKind::PegInsert | TaskKind::CapPull => 2,
            _ => 1,
        }
    }

    /// Whether the hands push objects (pushing tasks) rather than move above
    /// them to grasp (grasping tasks).
    pub fn pushes(self) -> bool {
        matches!(
            self,
            TaskKind::PushBlock | TaskKind::PushT | TaskKind::SortBlocks
        )
    }

    /// Maximum episode length in control steps (10 Hz): about twice the
    /// scripted expert's longest clean episode over 100 seeds (push_block 38,
    /// push_t 266, pick_place 46, peg_insert 51, cap_pull 25, sort_blocks
    /// 49), so a failure costs a bounded multiple of a success.
    pub fn max_steps(self) -> usize {
        match self {
            TaskKind::PushBlock => 80,
            TaskKind::PushT => 300,
            TaskKind::PickPlace => 100,
            TaskKind::PegInsert => 110,
            TaskKind::CapPull => 50,
            TaskKind::SortBlocks => 100,
        }
    }
}

impl fmt::Display for TaskKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TaskKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        TaskKind::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = TaskKind::ALL.iter().map(|t| t.name()).collect();
                format!("unknown task `{s}` (expected one of {})", names.join(", "))
            })
    }
}
