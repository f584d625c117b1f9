//! Closed-loop rollouts of a flow policy in the embedded benchmark, many
//! episodes in lockstep so that one batched policy call serves every
//! environment that needs a new action chunk.
//!
//! Each environment executes the first `replan` actions of every chunk it
//! receives (openpi's LIBERO client replans every 5 of 10). The noise of each
//! chunk comes from a stream seeded by the rollout seed and the episode's
//! own seed, so results do not depend on how episodes are batched.

use std::collections::VecDeque;

use anyhow::Result;
use candle_core::{Device, Tensor};
use distal_data::Frame;
use distal_nn::flow::SampleOpts;
use distal_nn::image::{self, rgb8_to_chw};
use distal_nn::mini_pi05::MiniPi05;
use distal_nn::obs::ObsBatch;
use distal_nn::tokenizer::{AdvantageLabel, PromptTooLong, WordTokenizer, prompt};
use distal_sim::record::{self, EpisodeSummary};
use distal_sim::{ACTION_DIM, Env, EnvConfig, Observation, TaskKind, Variant};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// How to run a policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RolloutConfig {
    /// Environments stepped in lockstep (the policy's batch).
    pub parallel: usize,
    /// Actions executed from each chunk before asking for a new one.
    pub replan: usize,
    /// Euler steps per chunk.
    pub euler_steps: usize,
    /// Classifier-free guidance weight (1 = conditional only).
    pub guidance: f64,
    /// Advantage label appended to the prompt (None: the plain instruction).
    pub label: Option<AdvantageLabel>,
    /// Seed of the sampling noise.
    pub seed: u64,
    /// Append the ground-truth scene layout to the state (the benchmark's
    /// privileged observation mode; see `ExperimentConfig::privileged_layout`).
    pub privileged_layout: bool,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        Self {
            parallel: 32,
            // Executing 2 of each 8-step chunk beat 4 and 8 for the
            // benchmark's BC policies (15/30 vs 6/30 on training seeds of
            // pick_place; docs/EXPERIMENT.md).
            replan: 2,
            euler_steps: 10,
            guidance: 1.0,
            label: None,
            seed: 0,
            privileged_layout: false,
        }
    }
}

/// A record of something that ran on one benchmark variant, named
/// `task` (clean) or `task/kind/level` (perturbed), e.g. `push_block/camera/2`.
pub trait VariantRecord {
    /// The variant's name.
    fn variant_name(&self) -> &str;

    /// Whether the variant is perturbed (not a clean task).
    fn is_perturbed(&self) -> bool {
        self.variant_name().contains('/')
    }

    /// Whether the variant is perturbed with the perturbation kind `kind`.
    fn is_perturbed_with(&self, kind: &str) -> bool {
        self.variant_name().contains(&format!("/{kind}/"))
    }
}

impl VariantRecord for EpisodeSummary {
    fn variant_name(&self) -> &str {
        &self.variant
    }
}

/// The variants named by task or variant names (`push_block`,
/// `push_block/camera/2`), `all` standing for every clean task.
pub fn variants_named(names: &[String]) -> Result<Vec<Variant>, String> {
    let mut variants = Vec::new();
    for t in names {
        if t == "all" {
            variants.extend(TaskKind::ALL.iter().map(|&k| Variant::clean(k)));
        } else {
            variants.push(t.parse::<Variant>()?);
        }
    }
    Ok(variants)
}

/// Which episodes to run: `(variant index, episode index within the
/// variant)`, `per_variant` of every variant, or, when `per_task` > 0,
/// `per_task` per task dealt round-robin over the task's variants (clean
/// first, in `vars` order).
pub fn episode_plan(vars: &[Variant], per_variant: usize, per_task: usize) -> Vec<(usize, usize)> {
    if per_task == 0 {
        return (0..vars.len())
            .flat_map(|vi| (0..per_variant).map(move |i| (vi, i)))
            .collect();
    }
    let mut out = Vec::new();
    let mut seen: Vec<TaskKind> = Vec::new();
    for v in vars {
        if seen.contains(&v.task) {
            continue;
        }
        seen.push(v.task);
        let of: Vec<usize> = (0..vars.len())
            .filter(|&i| vars[i].task == v.task)
            .collect();
        for j in 0..per_task {
            out.push((of[j % of.len()], j / of.len()));
        }
    }
    out
}

/// A finished episode: its summary and, when recording, its frames.
pub struct Rollout {
    /// What happened.
    pub summary: EpisodeSummary,
    /// The frames (observation before each action, the action, the outcome).
    pub frames: Vec<Frame>,
}

struct Slot {
    env: Env,
    queue: VecDeque<[f32; ACTION_DIM]>,
    frames: Vec<Frame>,
    rng: ChaCha8Rng,
}

/// Observations → the policy's batch, for the given prompts, with the first
/// `cams` cameras (scene, left wrist, right wrist).
pub fn obs_batch(
    obs: &[&Observation],
    cams: usize,
    prompts: &[String],
    tok: &WordTokenizer,
    device: &Device,
) -> Result<ObsBatch> {
    let b = obs.len();
    let size = obs[0].scene.width as usize;
    if cams == 0 || cams > 1 + obs[0].wrists.len() {
        anyhow::bail!(
            "{cams} cameras requested, the environment renders {}",
            1 + obs[0].wrists.len()
        );
    }
    let mut images = Vec::with_capacity(b * cams * 3 * size * size);
    let mut state = Vec::with_capacity(b * obs[0].state.len());
    for o in obs {
        let mut bytes = Vec::with_capacity(cams * size * size * 3);
        bytes.extend_from_slice(&o.scene.rgb);
        for w in o.wrists.iter().take(cams - 1) {
            bytes.extend_from_slice(&w.rgb);
        }
        images.extend(rgb8_to_chw(&bytes, cams, size));
        state.extend_from_slice(&o.state);
    }
    let sd = obs[0].state.len();
    let (ids, mask) = tokens(prompts, tok)?;
    let l = tok.max_len;
    Ok(ObsBatch {
        images: Some(image::to_tensor(images, b, cams, size, device)?),
        image_tokens: None,
        state: Tensor::from_vec(state, (b, sd), device)?,
        tokens: Tensor::from_vec(ids, (b, l), device)?,
        token_mask: Tensor::from_vec(mask, (b, l), device)?,
    })
}

/// Token ids and masks of prompts, concatenated; a prompt longer than the
/// tokenizer's length is an error that names it.
pub fn tokens(
    prompts: &[String],
    tok: &WordTokenizer,
) -> Result<(Vec<u32>, Vec<u8>), PromptTooLong> {
    let (mut ids, mut mask) = (Vec::new(), Vec::new());
    for p in prompts {
        let (i, m) = tok.encode(p)?;
        ids.extend(i);
        mask.extend(m);
    }
    Ok((ids, mask))
}

fn episode_rng(seed: u64, variant: &Variant, episode_seed: u64) -> ChaCha8Rng {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in variant
        .to_string()
        .bytes()
        .chain(episode_seed.to_le_bytes())
        .chain(seed.to_le_bytes())
    {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x1000_0000_01b3);
    }
    ChaCha8Rng::seed_from_u64(h)
}

/// The most environments per policy call within one lockstep step: the
/// requests are cut into the fewest near-equal pieces of at most this size,
/// which run in parallel. The cut depends on the request count only (not
/// the thread count), so results do not depend on `--threads`.
const POLICY_CHUNK: usize = 16;

/// One environment that needs a new action chunk.
pub struct ChunkRequest<'a> {
    /// What it sees now.
    pub obs: &'a Observation,
    /// Its instruction (without an advantage label).
    pub instruction: &'a str,
    /// The ground-truth scene layout (only with `privileged_layout`).
    pub layout: Option<[f32; distal_sim::LAYOUT_DIM]>,
    /// The episode's noise stream.
    pub rng: &'a mut ChaCha8Rng,
}

/// Where a rollout's action chunks come from: a local policy
/// ([`run_episodes`]) or a policy server (`distal sim eval --server`).
pub trait ChunkSource {
    /// One chunk (rows of actions) per request, in order.
    fn chunks(&mut self, reqs: &mut [ChunkRequest<'_>]) -> Result<Vec<Vec<Vec<f32>>>>;
}

/// A local flow policy, sampled in near-equal pieces of at most
/// [`POLICY_CHUNK`] requests that run in parallel on the current rayon pool.
struct LocalPolicy<'a> {
    policy: &'a MiniPi05,
    tok: &'a WordTokenizer,
    cfg: &'a RolloutConfig,
}

impl ChunkSource for LocalPolicy<'_> {
    fn chunks(&mut self, reqs: &mut [ChunkRequest<'_>]) -> Result<Vec<Vec<Vec<f32>>>> {
        let (policy, cfg, device) = (self.policy, self.cfg, Device::Cpu);
        let h = policy.config().action_horizon;
        let a = policy.config().action_dim;
        // The noise first, in request order, from each episode's stream.
        let mut noise = Vec::with_capacity(reqs.len() * h * a);
        for r in reqs.iter_mut() {
            let n = distal_nn::flow::sample_noise(r.rng, 1, h, a, &device)?;
            noise.extend(n.flatten_all()?.to_vec1::<f32>()?);
        }
        let sel: Vec<&Observation> = reqs.iter().map(|r| r.obs).collect();
        let instr: Vec<String> = reqs.iter().map(|r| r.instruction.to_string()).collect();
        let layouts: Vec<f32> = if cfg.privileged_layout {
            reqs.iter()
                .flat_map(|r| r.layout.unwrap_or_default())
                .collect()
        } else {
            Vec::new()
        };
        let d = distal_sim::LAYOUT_DIM;
        let pieces = super::par::map_even_chunks(reqs.len(), POLICY_CHUNK, |r| {
            let noise = Tensor::from_slice(
                &noise[r.start * h * a..r.end * h * a],
                (r.len(), h, a),
                &device,
            )?;
            let lay = cfg
                .privileged_layout
                .then(|| &layouts[r.start * d..r.end * d]);
            sample_chunks(
                policy,
                self.tok,
                cfg,
                &sel[r.clone()],
                &instr[r],
                lay,
                &noise,
            )
        })?;
        Ok(pieces.into_iter().flatten().collect())
    }
}

/// Chunks `(B, H, A)` for the observations `sel`, their instructions and,
/// in the privileged mode, their scene layouts (`B × LAYOUT_DIM`).
fn sample_chunks(
    policy: &MiniPi05,
    tok: &WordTokenizer,
    cfg: &RolloutConfig,
    sel: &[&Observation],
    instr: &[String],
    layouts: Option<&[f32]>,
    noise: &Tensor,
) -> Result<Vec<Vec<Vec<f32>>>> {
    let device = Device::Cpu;
    let cond_prompts: Vec<String> = instr.iter().map(|t| prompt(t, cfg.label)).collect();
    let cams = policy.config().cameras;
    let mut cond = obs_batch(sel, cams, &cond_prompts, tok, &device)?;
    if let Some(lay) = layouts {
        let lay = Tensor::from_slice(lay, (sel.len(), distal_sim::LAYOUT_DIM), &device)?;
        cond.state = Tensor::cat(&[&cond.state, &lay], 1)?;
    }
    // The unconditional branch differs only in its prompt (the policy reads
    // the images once, from `cond`).
    let uncond = if cfg.label.is_some() && cfg.guidance != 1.0 {
        let (ids, mask) = tokens(instr, tok)?;
        let l = tok.max_len;
        Some(ObsBatch {
            images: None,
            image_tokens: None,
            state: cond.state.clone(),
            tokens: Tensor::from_vec(ids, (sel.len(), l), &device)?,
            token_mask: Tensor::from_vec(mask, (sel.len(), l), &device)?,
        })
    } else {
        None
    };
    let opts = SampleOpts {
        uncond: uncond.as_ref(),
        guidance: cfg.guidance,
        steps: cfg.euler_steps,
        times: 1,
    };
    let chunks = policy.sample(&cond, noise, &opts)?;
    Ok(chunks.to_vec3::<f32>()?)
}

/// Runs every `(variant, seed)` episode to its end with `policy`, calling
/// `on_done` for each finished one (in completion order) and `progress` with
/// the number finished so far. With `record`, each rollout carries its frames.
#[allow(clippy::too_many_arguments)]
pub fn run_episodes(
    policy: &MiniPi05,
    tok: &WordTokenizer,
    episodes: &[(Variant, u64)],
    env_cfg: EnvConfig,
    cfg: &RolloutConfig,
    record: bool,
    on_done: impl FnMut(Rollout) -> Result<()>,
    progress: &dyn Fn(usize),
) -> Result<Vec<EpisodeSummary>> {
    let replan = cfg.replan.clamp(1, policy.config().action_horizon);
    let mut source = LocalPolicy { policy, tok, cfg };
    let cfg = RolloutConfig {
        replan,
        ..cfg.clone()
    };
    run_episodes_with(
        &mut source,
        episodes,
        env_cfg,
        &cfg,
        record,
        on_done,
        progress,
    )
}

/// [`run_episodes`] with chunks from any [`ChunkSource`]; of `cfg` it uses
/// `parallel`, `replan` (cut to each chunk's length), `seed` and
/// `privileged_layout`.
#[allow(clippy::too_many_arguments)]
pub fn run_episodes_with(
    source: &mut dyn ChunkSource,
    episodes: &[(Variant, u64)],
    env_cfg: EnvConfig,
    cfg: &RolloutConfig,
    record: bool,
    mut on_done: impl FnMut(Rollout) -> Result<()>,
    progress: &dyn Fn(usize),
) -> Result<Vec<EpisodeSummary>> {
    let replan = cfg.replan.max(1);
    let mut pending = episodes.iter().rev().copied().collect::<Vec<_>>();
    let mut slots: Vec<Slot> = Vec::new();
    let mut summaries = Vec::with_capacity(episodes.len());
    let mut finished = 0;
    loop {
        while slots.len() < cfg.parallel.max(1) {
            let Some((v, seed)) = pending.pop() else {
                break;
            };
            slots.push(Slot {
                env: Env::new(v, seed, env_cfg),
                queue: VecDeque::new(),
                frames: Vec::new(),
                rng: episode_rng(cfg.seed, &v, seed),
            });
        }
        if slots.is_empty() {
            break;
        }
        // Rendering, policy calls and physics run in parallel over the
        // current rayon pool; each piece is computed as it would be alone.
        let obs: Vec<Observation> = slots.par_iter_mut().map(|s| s.env.observe()).collect();
        let need: Vec<usize> = (0..slots.len())
            .filter(|&i| slots[i].queue.is_empty())
            .collect();
        if !need.is_empty() {
            let privileged = cfg.privileged_layout;
            let mut reqs: Vec<ChunkRequest<'_>> = slots
                .iter_mut()
                .zip(&obs)
                .filter(|(s, _)| s.queue.is_empty())
                .map(|(s, o)| ChunkRequest {
                    obs: o,
                    instruction: s.env.instruction(),
                    layout: privileged.then(|| s.env.scene_layout()),
                    rng: &mut s.rng,
                })
                .collect();
            let chunks = source.chunks(&mut reqs)?;
            drop(reqs);
            if chunks.len() != need.len() {
                anyhow::bail!("{} chunks for {} requests", chunks.len(), need.len());
            }
            for (chunk, &i) in chunks.iter().zip(&need) {
                if chunk.is_empty() {
                    anyhow::bail!("the policy returned an empty action chunk");
                }
                for step in chunk.iter().take(replan) {
                    let mut act = [0f32; ACTION_DIM];
                    for (d, v) in act.iter_mut().zip(step) {
                        *d = *v;
                    }
                    slots[i].queue.push_back(act);
                }
            }
        }
        let stepped: Vec<Result<bool>> = slots
            .par_iter_mut()
            .zip(obs)
            .map(|(slot, o)| {
                let act = slot.queue.pop_front().expect("every slot has a chunk");
                let info = slot.env.step(&act);
                if record {
                    slot.frames.push(record::frame(o, &act, &info)?);
                }
                Ok(info.done)
            })
            .collect();
        let mut done = Vec::new();
        for (i, d) in stepped.into_iter().enumerate() {
            if d? {
                done.push(i);
            }
        }
        for &i in done.iter().rev() {
            let slot = slots.swap_remove(i);
            let summary = record::summary(&slot.env);
            summaries.push(summary.clone());
            on_done(Rollout {
                summary,
                frames: slot.frames,
            })?;
            finished += 1;
            progress(finished);
        }
    }
    Ok(summaries)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;
    use distal_nn::mini_pi05::PolicyConfig;
    use distal_sim::TaskKind;

    /// Recorded rollouts of a random tiny policy on a pool of `threads`.
    fn rollouts(threads: usize, cfg: &RolloutConfig) -> Vec<(EpisodeSummary, Vec<Frame>)> {
        let episodes: Vec<(Variant, u64)> = [TaskKind::PushBlock, TaskKind::PickPlace]
            .iter()
            .flat_map(|&t| (0..10).map(move |s| (Variant::clean(t), s)))
            .collect();
        let env_cfg = EnvConfig {
            image_size: 32,
            ..EnvConfig::default()
        };
        let instructions: Vec<String> = episodes
            .iter()
            .map(|(v, s)| Env::new(*v, *s, env_cfg).instruction().to_string())
            .collect();
        let tok = WordTokenizer::build(instructions.iter().map(String::as_str), 16);
        let mut pcfg = PolicyConfig {
            vocab_size: tok.len(),
            layers: 1,
            ..PolicyConfig::default()
        };
        pcfg.vision.image_size = 32;
        pcfg.vision.patch_size = 16;
        pcfg.vision.num_hidden_layers = 1;
        if cfg.privileged_layout {
            pcfg.state_dim = distal_sim::STATE_DIM + distal_sim::LAYOUT_DIM;
        }
        let policy = MiniPi05::new(&VarMap::new(), &pcfg, 3, &Device::Cpu).unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let mut out = Vec::new();
        pool.install(|| {
            run_episodes(
                &policy,
                &tok,
                &episodes,
                env_cfg,
                cfg,
                true,
                |r| {
                    out.push((r.summary, r.frames));
                    Ok(())
                },
                &|_| {},
            )
        })
        .unwrap();
        // Completion order may tie-break differently; compare by episode.
        out.sort_by(|a, b| (&a.0.variant, a.0.seed).cmp(&(&b.0.variant, b.0.seed)));
        out
    }

    #[test]
    fn rollouts_do_not_depend_on_the_thread_count() {
        // 20 environments in lockstep: policy calls in near-equal pieces of
        // at most POLICY_CHUNK = 16 side by side, rendering and physics in
        // parallel.
        for cfg in [
            RolloutConfig {
                parallel: 20,
                euler_steps: 2,
                ..RolloutConfig::default()
            },
            RolloutConfig {
                parallel: 4,
                euler_steps: 2,
                guidance: 2.0,
                label: Some(AdvantageLabel::Positive),
                privileged_layout: true,
                ..RolloutConfig::default()
            },
        ] {
            let one = rollouts(1, &cfg);
            assert_eq!(one.len(), 20);
            assert!(one.iter().all(|(s, f)| s.steps == f.len() && s.steps > 0));
            assert!(one == rollouts(3, &cfg), "{cfg:?}");
        }
    }
}
