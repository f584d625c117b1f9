//! Variants: a task, optionally with one of the seven LIBERO-plus
//! perturbation axes at level 1–3, named `task` or `task/kind/level`
//! (e.g. `push_block/camera/2`).

use std::fmt;
use std::str::FromStr;

use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use crate::render::{Camera, Look, Texture};
use crate::tasks::kind::TaskKind;

/// The seven perturbation axes of LIBERO-plus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PerturbKind {
    /// Scene camera viewpoint: shift, roll and zoom.
    Camera,
    /// Initial poses of the effectors.
    RobotInit,
    /// Paraphrased instructions, with words unseen in training at level 3.
    Language,
    /// Brightness and colour cast.
    Light,
    /// Table texture.
    Texture,
    /// Sensor noise.
    Noise,
    /// Wider object placement and distractor objects.
    Layout,
}

impl PerturbKind {
    /// All axes, in a fixed order.
    pub const ALL: [PerturbKind; 7] = [
        PerturbKind::Camera,
        PerturbKind::RobotInit,
        PerturbKind::Language,
        PerturbKind::Light,
        PerturbKind::Texture,
        PerturbKind::Noise,
        PerturbKind::Layout,
    ];

    /// The name used in variant strings.
    pub fn name(self) -> &'static str {
        match self {
            PerturbKind::Camera => "camera",
            PerturbKind::RobotInit => "robot_init",
            PerturbKind::Language => "language",
            PerturbKind::Light => "light",
            PerturbKind::Texture => "texture",
            PerturbKind::Noise => "noise",
            PerturbKind::Layout => "layout",
        }
    }

    /// What the axis changes.
    pub fn describe(self) -> &'static str {
        match self {
            PerturbKind::Camera => {
                "scene camera shifted 3/6/9 cm, rolled 5/10/15°, zoomed 8/16/24%"
            }
            PerturbKind::RobotInit => {
                "effectors start up to 6/12/18 cm and 0.3/0.6/0.9 rad further from nominal"
            }
            PerturbKind::Language => "paraphrased instruction: synonyms / reordered / unseen words",
            PerturbKind::Light => {
                "brightness ×0.8–1.2 / 0.65–1.35 / 0.5–1.5 and a 10/20/30% colour cast"
            }
            PerturbKind::Texture => {
                "table pattern: faint stripes / checker / high-contrast tinted checker"
            }
            PerturbKind::Noise => "Gaussian pixel noise σ = 6 / 12 / 24 (of 255)",
            PerturbKind::Layout => {
                "objects placed over a 1.3/1.6/1.9× wider area, plus 1/2/3 distractors"
            }
        }
    }
}

impl FromStr for PerturbKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        PerturbKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = PerturbKind::ALL.iter().map(|k| k.name()).collect();
                format!(
                    "unknown perturbation `{s}` (expected one of {})",
                    names.join(", ")
                )
            })
    }
}

/// A task with an optional perturbation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Variant {
    /// The task.
    pub task: TaskKind,
    /// The perturbation axis and its level (1–3), if any.
    pub perturbation: Option<(PerturbKind, u8)>,
}

impl Variant {
    /// The clean (unperturbed) task.
    pub fn clean(task: TaskKind) -> Self {
        Self {
            task,
            perturbation: None,
        }
    }

    /// A perturbed task; `level` must be 1–3.
    pub fn perturbed(task: TaskKind, kind: PerturbKind, level: u8) -> Result<Self, String> {
        if !(1..=3).contains(&level) {
            return Err(format!("perturbation level {level} must be 1, 2 or 3"));
        }
        Ok(Self {
            task,
            perturbation: Some((kind, level)),
        })
    }

    /// Level of `kind` in this variant (0 if not perturbed along it).
    pub fn level(&self, kind: PerturbKind) -> u8 {
        match self.perturbation {
            Some((k, l)) if k == kind => l,
            _ => 0,
        }
    }

    /// Every variant of a task: clean, then each axis at each level.
    pub fn all_of(task: TaskKind) -> Vec<Variant> {
        let mut v = vec![Variant::clean(task)];
        for k in PerturbKind::ALL {
            for l in 1..=3 {
                v.push(Variant {
                    task,
                    perturbation: Some((k, l)),
                });
            }
        }
        v
    }
}

impl fmt::Display for Variant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.perturbation {
            None => write!(f, "{}", self.task.name()),
            Some((k, l)) => write!(f, "{}/{}/{}", self.task.name(), k.name(), l),
        }
    }
}

impl FromStr for Variant {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split('/').collect();
        let task: TaskKind = parts[0].parse()?;
        match parts.as_slice() {
            [_] => Ok(Variant::clean(task)),
            [_, kind, level] => {
                let kind: PerturbKind = kind.parse()?;
                let level: u8 = level
                    .parse()
                    .map_err(|_| format!("variant `{s}`: level `{level}` is not 1, 2 or 3"))?;
                Variant::perturbed(task, kind, level).map_err(|e| format!("variant `{s}`: {e}"))
            }
            _ => Err(format!("variant `{s}` is not `task` or `task/kind/level`")),
        }
    }
}

/// How widely a task spreads its objects, and how many distractors it adds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Layout {
    /// Multiplier on the placement ranges (1 = training distribution).
    pub spread: f32,
    /// Distractor objects to add.
    pub distractors: usize,
}

impl Layout {
    /// The layout of a variant.
    pub fn of(v: &Variant) -> Self {
        let l = v.level(PerturbKind::Layout);
        Self {
            spread: 1.0 + 0.3 * f32::from(l),
            distractors: usize::from(l),
        }
    }
}

/// The scene camera of a variant, drawn with `rng`.
pub fn scene_camera<R: Rng>(v: &Variant, rng: &mut R) -> Camera {
    let mut cam = Camera::scene();
    let l = f32::from(v.level(PerturbKind::Camera));
    if l > 0.0 {
        let dir: f32 = rng.random_range(0.0..std::f32::consts::TAU);
        let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        cam.center = [0.03 * l * dir.cos(), 0.03 * l * dir.sin()];
        cam.rotation = sign * (5.0 * l).to_radians();
        cam.half_width *= 1.0 - 0.08 * l;
    }
    cam
}

/// The photometric look of a variant (shared by all its cameras).
pub fn look<R: Rng>(v: &Variant, rng: &mut R) -> Look {
    let mut look = Look::default();
    let light = f32::from(v.level(PerturbKind::Light));
    if light > 0.0 {
        let delta = [0.2, 0.35, 0.5][light as usize - 1];
        look.brightness = if rng.random_bool(0.5) {
            1.0 - delta
        } else {
            1.0 + delta
        };
        let ch = rng.random_range(0..3usize);
        look.tint[ch] += 0.1 * light;
    }
    look.texture = match v.level(PerturbKind::Texture) {
        0 => Texture::Plain,
        1 => Texture::Stripes {
            period: 0.1,
            contrast: 0.15,
        },
        2 => Texture::Checker {
            period: 0.08,
            contrast: 0.25,
            tint: [180, 175, 150],
        },
        _ => Texture::Checker {
            period: 0.05,
            contrast: 0.45,
            tint: [150, 170, 200],
        },
    };
    look.noise = [0.0, 6.0, 12.0, 24.0][usize::from(v.level(PerturbKind::Noise))];
    look
}

/// Extra offset range of the effectors' initial poses `(metres, radians)`.
pub fn robot_init_offset(v: &Variant) -> (f32, f32) {
    let l = f32::from(v.level(PerturbKind::RobotInit));
    (0.06 * l, 0.3 * l)
}

/// Rewrites an instruction for the language perturbation. Each task gives
/// its own paraphrases per level; level 0 is the instruction itself.
pub fn paraphrase(canonical: &str, paraphrases: &[&str; 3], v: &Variant) -> String {
    match v.level(PerturbKind::Language) {
        0 => canonical.to_string(),
        l => paraphrases[usize::from(l) - 1].to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for task in TaskKind::ALL {
            for v in Variant::all_of(task) {
                assert_eq!(v.to_string().parse::<Variant>().unwrap(), v);
            }
        }
        assert_eq!(
            "push_block/camera/2".parse::<Variant>().unwrap(),
            Variant::perturbed(TaskKind::PushBlock, PerturbKind::Camera, 2).unwrap()
        );
        for bad in [
            "nope",
            "push_block/camera",
            "push_block/camera/4",
            "push_block/wind/1",
            "push_block/camera/x",
        ] {
            assert!(bad.parse::<Variant>().is_err(), "{bad}");
        }
    }
}
