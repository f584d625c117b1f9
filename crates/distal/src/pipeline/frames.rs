//! A recorded dataset held in memory for training and scoring: camera images,
//! states and actions per frame, and the episodes' tasks and outcomes.

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use distal_core::EpisodeLayout;
use distal_data::Dataset;
use distal_nn::image::{self, rgb8_to_chw};
use distal_sim::record::{EpisodeSummary, SCENE_KEY, WRIST_KEYS};

/// Frames of a dataset, episode after episode.
pub struct FrameStore {
    /// `frames × cameras × size × size × 3` bytes (HWC per camera).
    pub images: Vec<u8>,
    /// Cameras per frame (scene, left wrist, right wrist).
    pub cameras: usize,
    /// Image side, pixels.
    pub size: usize,
    /// `frames × state_dim`.
    pub state: Vec<f32>,
    /// `frames × action_dim`.
    pub action: Vec<f32>,
    /// State dimension.
    pub state_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// Episode boundaries.
    pub layout: EpisodeLayout,
    /// Per episode: what the recorder knew (task, variant, success, hidden).
    pub episodes: Vec<EpisodeSummary>,
    /// Ground-truth scene layouts `frames × LAYOUT_DIM` (see
    /// [`distal_sim::Env::scene_layout`]) for the policy's perception loss,
    /// when [`FrameStore::replay_layouts`] has added them.
    pub layouts: Option<Vec<f32>>,
    /// Whether the policy's state input carries the scene layout after the
    /// proprioception (the benchmark's privileged observation mode; needs
    /// `layouts`).
    pub privileged: bool,
}

impl FrameStore {
    /// Reads every frame of a dataset recorded by `distal sim` (its episode
    /// sidecar gives task, variant and success).
    pub fn load(ds: &Dataset) -> Result<Self> {
        Self::load_cameras(ds, 3)
    }

    /// [`FrameStore::load`] keeping only the first `cams` cameras (scene,
    /// left wrist, right wrist), which is all a policy with `cams` cameras
    /// reads and a third of the memory per camera left out.
    pub fn load_cameras(ds: &Dataset, cams: usize) -> Result<Self> {
        let all = [SCENE_KEY, WRIST_KEYS[0], WRIST_KEYS[1]];
        if cams == 0 || cams > all.len() {
            bail!(
                "{cams} cameras requested, a benchmark dataset has {}",
                all.len()
            );
        }
        let keys = &all[..cams];
        let mut images = Vec::new();
        let (mut state, mut action) = (Vec::new(), Vec::new());
        let mut lengths = Vec::new();
        let mut episodes = Vec::new();
        let mut size = 0usize;
        let (mut sd, mut ad) = (0, 0);
        for e in 0..ds.num_episodes() {
            let extra = ds.episode_extra(e).with_context(|| {
                format!(
                    "{}: episode {e} has no distal sidecar entry",
                    ds.root().display()
                )
            })?;
            let summary: EpisodeSummary =
                serde_json::from_value(extra.clone()).with_context(|| {
                    format!(
                        "{}: episode {e}: unreadable sidecar entry",
                        ds.root().display()
                    )
                })?;
            let mut wanted: Vec<&str> = keys.to_vec();
            wanted.extend(["observation.state", "action"]);
            let frames = ds.read_episode(e, Some(&wanted))?;
            let n = frames.index.len();
            let cams: Vec<&[distal_data::RgbImage]> = keys
                .iter()
                .map(|k| {
                    frames
                        .columns
                        .get(*k)
                        .and_then(|c| c.as_images())
                        .with_context(|| {
                            format!(
                                "{}: feature `{k}` is missing or not an image",
                                ds.root().display()
                            )
                        })
                })
                .collect::<Result<_>>()?;
            let st = frames
                .columns
                .get("observation.state")
                .and_then(|c| c.as_f32());
            let ac = frames.columns.get("action").and_then(|c| c.as_f32());
            let (Some(st), Some(ac)) = (st, ac) else {
                bail!(
                    "{}: `observation.state` and `action` must be float32 features",
                    ds.root().display()
                );
            };
            if n == 0 {
                bail!("{}: episode {e} has no frames", ds.root().display());
            }
            sd = st.len() / n;
            ad = ac.len() / n;
            for t in 0..n {
                for cam in &cams {
                    let img = &cam[t];
                    if size == 0 {
                        size = img.width() as usize;
                    }
                    if img.width() as usize != size || img.height() as usize != size {
                        bail!(
                            "{}: every camera image must be {size}×{size}",
                            ds.root().display()
                        );
                    }
                    images.extend_from_slice(img.as_bytes());
                }
            }
            state.extend_from_slice(st);
            action.extend_from_slice(ac);
            lengths.push(n);
            episodes.push(summary);
        }
        if lengths.is_empty() {
            bail!("{}: the dataset has no episodes", ds.root().display());
        }
        Ok(Self {
            images,
            cameras: keys.len(),
            size,
            state,
            action,
            state_dim: sd,
            action_dim: ad,
            layout: EpisodeLayout::from_lengths(&lengths)?,
            episodes,
            layouts: None,
            privileged: false,
        })
    }

    /// The episodes of `parts`, one store after the other (e.g. the
    /// deployment sets of several rounds). Every part must have the same
    /// cameras, image size, state and action dimensions, and either all or
    /// none carry scene layouts.
    pub fn concat(parts: &[&FrameStore]) -> Result<Self> {
        let Some(first) = parts.first() else {
            bail!("no frame stores to concatenate");
        };
        let mut lengths = Vec::new();
        let mut out = Self {
            images: Vec::new(),
            cameras: first.cameras,
            size: first.size,
            state: Vec::new(),
            action: Vec::new(),
            state_dim: first.state_dim,
            action_dim: first.action_dim,
            layout: first.layout.clone(),
            episodes: Vec::new(),
            layouts: first.layouts.as_ref().map(|_| Vec::new()),
            privileged: first.privileged,
        };
        for (i, p) in parts.iter().enumerate() {
            if (p.cameras, p.size, p.state_dim, p.action_dim)
                != (first.cameras, first.size, first.state_dim, first.action_dim)
                || p.layouts.is_some() != first.layouts.is_some()
                || p.privileged != first.privileged
            {
                bail!("frame store {i} differs from the first in cameras, sizes or layouts");
            }
            out.images.extend_from_slice(&p.images);
            out.state.extend_from_slice(&p.state);
            out.action.extend_from_slice(&p.action);
            if let (Some(dst), Some(src)) = (out.layouts.as_mut(), p.layouts.as_ref()) {
                dst.extend_from_slice(src);
            }
            out.episodes.extend(p.episodes.iter().cloned());
            lengths.extend(p.layout.lengths());
        }
        out.layout = EpisodeLayout::from_lengths(&lengths)?;
        Ok(out)
    }

    /// Replays every episode in the simulator (same variant and seed, the
    /// recorded actions) and records the ground-truth scene layout before
    /// each action. Errors if a replayed state differs from the recorded one
    /// (the dataset is then not a benchmark recording of this build).
    pub fn replay_layouts(&mut self) -> Result<()> {
        let d = distal_sim::LAYOUT_DIM;
        let sd = self.state_dim;
        let mut out = Vec::with_capacity(self.len() * d);
        let cfg = distal_sim::EnvConfig {
            image_size: self.size as u32,
            wrist_size: self.size as u32,
            wrist_cameras: 0,
        };
        for (e, ep) in self.episodes.iter().enumerate() {
            let variant: distal_sim::Variant = ep
                .variant
                .parse()
                .map_err(|m: String| anyhow::anyhow!("episode {e}: variant: {m}"))?;
            let mut env = distal_sim::Env::new(variant, ep.seed, cfg);
            for t in self.layout.range(e) {
                let s = env.state();
                if s[..] != self.state[t * sd..(t + 1) * sd] {
                    bail!(
                        "episode {e} ({} seed {}): replayed state at step {} differs from the recording",
                        ep.variant,
                        ep.seed,
                        t - self.layout.range(e).start
                    );
                }
                out.extend(env.scene_layout());
                let mut act = [0f32; distal_sim::ACTION_DIM];
                act.copy_from_slice(&self.action[t * self.action_dim..(t + 1) * self.action_dim]);
                env.step(&act);
            }
        }
        self.layouts = Some(out);
        Ok(())
    }

    /// Scene layouts of `frames`, `(B, LAYOUT_DIM)`.
    pub fn layout_tensor(&self, frames: &[usize], device: &Device) -> Result<Tensor> {
        let Some(l) = &self.layouts else {
            bail!("the frames have no scene layouts (FrameStore::replay_layouts)");
        };
        let d = distal_sim::LAYOUT_DIM;
        let v: Vec<f32> = frames
            .iter()
            .flat_map(|&f| l[f * d..(f + 1) * d].iter().copied())
            .collect();
        Ok(Tensor::from_vec(v, (frames.len(), d), device)?)
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.layout.n_frames()
    }

    /// Whether there are no frames (never for a loaded store).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The instruction of every frame (its episode's).
    pub fn frame_prompts(&self) -> Vec<String> {
        self.layout
            .episode_of_frames()
            .iter()
            .map(|&e| self.episodes[e].instruction.clone())
            .collect()
    }

    /// Images of `frames` as `(B, cams, 3, size, size)` in [-1, 1], for the
    /// first `cams` cameras (scene, left wrist, right wrist).
    pub fn images_tensor(&self, frames: &[usize], cams: usize, device: &Device) -> Result<Tensor> {
        if cams == 0 || cams > self.cameras {
            bail!("{cams} cameras requested, the dataset has {}", self.cameras);
        }
        let per = self.cameras * self.size * self.size * 3;
        let used = cams * self.size * self.size * 3;
        let mut out = Vec::with_capacity(frames.len() * used);
        for &f in frames {
            out.extend(rgb8_to_chw(
                &self.images[f * per..f * per + used],
                cams,
                self.size,
            ));
        }
        Ok(image::to_tensor(
            out,
            frames.len(),
            cams,
            self.size,
            device,
        )?)
    }

    /// States of `frames`, `(B, state_dim)`.
    /// The policy's state input, `(B, state_dim)`, or with
    /// [`FrameStore::privileged`] `(B, state_dim + LAYOUT_DIM)`.
    pub fn state_tensor(&self, frames: &[usize], device: &Device) -> Result<Tensor> {
        let d = self.state_dim;
        let v: Vec<f32> = frames
            .iter()
            .flat_map(|&f| self.state[f * d..(f + 1) * d].iter().copied())
            .collect();
        let state = Tensor::from_vec(v, (frames.len(), d), device)?;
        if !self.privileged {
            return Ok(state);
        }
        Ok(Tensor::cat(
            &[&state, &self.layout_tensor(frames, device)?],
            1,
        )?)
    }

    /// Action chunks of length `h` starting at each of `frames`, `(B, h, A)`;
    /// past its episode's end a chunk repeats the episode's last action.
    pub fn chunk_tensor(&self, frames: &[usize], h: usize, device: &Device) -> Result<Tensor> {
        let a = self.action_dim;
        let ep = self.layout.episode_of_frames();
        let mut v = Vec::with_capacity(frames.len() * h * a);
        for &f in frames {
            let end = self.layout.range(ep[f]).end;
            for k in 0..h {
                let t = (f + k).min(end - 1);
                v.extend_from_slice(&self.action[t * a..(t + 1) * a]);
            }
        }
        Ok(Tensor::from_vec(v, (frames.len(), h, a), device)?)
    }
}
