//! pi0.5 against LeRobot's own `PI05Policy` / `PI05Pytorch` at a tiny random
//! config (fixtures from `tools/fixtures/gen_pi05.py`: lerobot 0.4.4,
//! transformers-openpi 4.53.3, torch 2.10.0).
//!
//! Tolerance: every compared value has `max|rust − torch| ≤ 1e-4 ·
//! max|torch|` (f32 on both sides).

mod common;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use distal_nn::flow::SampleOpts;
use distal_nn::hf_tokenizer::HfTokenizer;
use distal_nn::pi05::normalize::Normalizer;
use distal_nn::pi05::prompt::{PromptBuilder, PromptFormat};
use distal_nn::pi05::{self, Pi05, Pi05Config, Pi05Obs, Weights, load};

const TOL: f32 = 1e-4;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pi05")
}

fn tensors(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixtures().join(name), &Device::Cpu).unwrap()
}

fn config() -> Pi05Config {
    let sizes = pi05::read_sizes(&fixtures()).unwrap().expect("sizes.json");
    Pi05Config::from_lerobot_json(&fixtures().join("lerobot/config.json"), Some(&sizes)).unwrap()
}

fn model_from(file: &str) -> Pi05 {
    let w = Weights::read(&fixtures().join(file), &Device::Cpu).unwrap();
    load::build(&w, &config(), DType::F32, &Device::Cpu).unwrap()
}

fn lerobot() -> Pi05 {
    model_from("lerobot/model.safetensors")
}

/// Relative error `max|a − b| / max|b|`.
fn rel(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    let a = a.to_dtype(DType::F32).unwrap();
    let b = b.to_dtype(DType::F32).unwrap();
    let d = (&a - &b).unwrap().abs().unwrap().max_all().unwrap();
    let s = b.abs().unwrap().max_all().unwrap();
    d.to_scalar::<f32>().unwrap() / s.to_scalar::<f32>().unwrap().max(1e-12)
}

fn assert_close(name: &str, a: &Tensor, b: &Tensor) {
    let r = rel(a, b);
    eprintln!("{name}: relative error {r:.2e}");
    assert!(r <= TOL, "{name}: relative error {r:e} > {TOL:e}");
    common::assert_close(a, b, TOL, name);
}

struct Inputs {
    t: HashMap<String, Tensor>,
}

impl Inputs {
    fn load() -> Self {
        Self {
            t: tensors("inputs.safetensors"),
        }
    }

    fn get(&self, k: &str) -> Tensor {
        self.t.get(k).unwrap_or_else(|| panic!("input {k}")).clone()
    }

    fn obs(&self, branch: &str) -> Pi05Obs {
        let images: Vec<Tensor> = (0..3).map(|i| self.get(&format!("image_{i}"))).collect();
        let masks: Vec<Tensor> = (0..3)
            .map(|i| self.get(&format!("image_mask_{i}")))
            .collect();
        Pi05Obs {
            images: Tensor::stack(&images, 1).unwrap(),
            image_masks: Tensor::stack(&masks, 1).unwrap(),
            tokens: self
                .get(&format!("tokens_{branch}"))
                .to_dtype(DType::U32)
                .unwrap(),
            token_mask: self.get(&format!("mask_{branch}")),
        }
    }
}

fn outputs() -> HashMap<String, Tensor> {
    tensors("outputs.safetensors")
}

#[test]
fn siglip_tokens_and_pooled_features_match() {
    let m = lerobot();
    let inp = Inputs::load();
    let out = outputs();
    for i in 0..3 {
        let got = m.siglip_tokens(&inp.get(&format!("image_{i}"))).unwrap();
        assert_close(
            &format!("siglip_tokens_{i}"),
            &got,
            &out[&format!("siglip_tokens_{i}")],
        );
    }
    let obs = inp.obs("uncond");
    let pooled = m
        .siglip_features(&obs.images, Some(&obs.image_masks))
        .unwrap();
    assert_close("siglip_pooled", &pooled, &out["siglip_pooled"]);
}

#[test]
fn prefix_embeddings_and_post_lm_features_match() {
    let m = lerobot();
    let inp = Inputs::load();
    let out = outputs();
    let obs = inp.obs("uncond");
    let pe = m.embed_prefix(&obs).unwrap();
    assert_close("prefix_embs", &pe.embs, &out["prefix_embs"]);
    let want_pad = out["prefix_pad_masks"].to_dtype(DType::F32).unwrap();
    assert_eq!(
        pe.pad.to_vec2::<f32>().unwrap(),
        want_pad.to_vec2::<f32>().unwrap()
    );
    let cache = m.prefix_from_embeddings(&pe).unwrap();
    // Compare the LM output at the valid prefix tokens only (padded queries
    // see nothing in the reference; their rows are arbitrary).
    let pad = want_pad.unsqueeze(2).unwrap();
    let got = cache.hidden.broadcast_mul(&pad).unwrap();
    let want = out["post_lm_hidden"].broadcast_mul(&pad).unwrap();
    assert_close("post_lm_hidden", &got, &want);
    assert_close(
        "post_lm_pooled",
        &cache.pooled().unwrap(),
        &out["post_lm_pooled"],
    );
    assert_close(
        "post_lm_features",
        &m.post_lm_features(&obs).unwrap(),
        &out["post_lm_pooled"],
    );
}

#[test]
fn velocity_and_sampled_actions_match() {
    let m = lerobot();
    let inp = Inputs::load();
    let out = outputs();
    let (u, c) = (inp.obs("uncond"), inp.obs("cond"));
    let cache = m.prefix(&u).unwrap();
    let v = m.velocity(&cache, &inp.get("x_t"), &inp.get("t")).unwrap();
    assert_close("velocity", &v, &out["velocity"]);
    let noise = inp.get("noise");
    let steps = config().num_inference_steps;
    assert_eq!(steps, 10);
    let au = m
        .sample_actions(&u, &noise, &SampleOpts::conditional(steps))
        .unwrap();
    assert_close("actions_uncond", &au, &out["actions_uncond"]);
    let ac = m
        .sample_actions(&c, &noise, &SampleOpts::conditional(steps))
        .unwrap();
    assert_close("actions_cond", &ac, &out["actions_cond"]);
    // w = 1 with an unconditional branch is the conditional sample exactly.
    let guided = |w| SampleOpts {
        uncond: Some(&u),
        guidance: w,
        ..SampleOpts::conditional(steps)
    };
    let a1 = m.sample_actions(&c, &noise, &guided(1.0)).unwrap();
    assert_eq!(rel(&a1, &ac), 0.0);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("meta.json")).unwrap())
            .unwrap();
    let w = meta["cfg_w"].as_f64().unwrap();
    let acfg = m.sample_actions(&c, &noise, &guided(w)).unwrap();
    assert_close("actions_cfg", &acfg, &out["actions_cfg"]);
    // The advantage suffix matters: the branches differ well beyond the
    // tolerance, so the comparisons above can tell them apart.
    assert!(rel(&out["actions_cond"], &out["actions_uncond"]) > 100.0 * TOL);
}

#[test]
fn batch_rows_are_independent() {
    let m = lerobot();
    let inp = Inputs::load();
    let c = inp.obs("cond");
    let noise = inp.get("noise");
    let both = m
        .sample_actions(&c, &noise, &SampleOpts::conditional(4))
        .unwrap();
    for i in 0..2 {
        let one = Pi05Obs {
            images: c.images.narrow(0, i, 1).unwrap(),
            image_masks: c.image_masks.narrow(0, i, 1).unwrap(),
            tokens: c.tokens.narrow(0, i, 1).unwrap(),
            token_mask: c.token_mask.narrow(0, i, 1).unwrap(),
        };
        let a = m
            .sample_actions(
                &one,
                &noise.narrow(0, i, 1).unwrap(),
                &SampleOpts::conditional(4),
            )
            .unwrap();
        assert_close("batch row", &a, &both.narrow(0, i, 1).unwrap());
    }
}

#[test]
fn repeated_sampling_reuses_the_prefix_and_equals_repeated_observations() {
    let m = lerobot();
    let inp = Inputs::load();
    let (u, c) = (inp.obs("uncond"), inp.obs("cond"));
    let times = 3;
    let rep = |o: &Pi05Obs| {
        let r = |t: &Tensor| Tensor::cat(&vec![t; times], 0).unwrap();
        Pi05Obs {
            images: r(&o.images),
            image_masks: r(&o.image_masks),
            tokens: r(&o.tokens),
            token_mask: r(&o.token_mask),
        }
    };
    let one = inp.get("noise");
    let (b, h, a) = one.dims3().unwrap();
    let noise = Tensor::randn(0f32, 1.0, (times * b, h, a), &Device::Cpu).unwrap();
    for (w, branch) in [(1.0, None), (1.5, Some(&u))] {
        let opts = SampleOpts {
            uncond: branch,
            guidance: w,
            steps: 4,
            times,
        };
        let once = m.sample_actions(&c, &noise, &opts).unwrap();
        let ur = branch.map(rep);
        let each = m
            .sample_actions(
                &rep(&c),
                &noise,
                &SampleOpts {
                    times: 1,
                    ..opts.with_uncond(ur.as_ref())
                },
            )
            .unwrap();
        assert_close("repeated samples", &once, &each);
        // Samples of one observation differ (different noise).
        assert!(
            rel(
                &once.narrow(0, 0, 1).unwrap(),
                &once.narrow(0, b, 1).unwrap()
            ) > 1e-3
        );
    }
}

#[test]
fn training_loss_matches() {
    let m = lerobot();
    let inp = Inputs::load();
    let out = outputs();
    let c = inp.obs("cond");
    let (a, n, t) = (
        inp.get("actions"),
        inp.get("train_noise"),
        inp.get("train_time"),
    );
    let full = m.loss(&c, &a, &n, &t, None).unwrap().reshape(1).unwrap();
    assert_close("loss_full", &full, &out["loss_full"]);
    let dim = config().action_dim;
    assert_eq!(dim, 6);
    let l = m
        .loss(&c, &a, &n, &t, Some(dim))
        .unwrap()
        .reshape(1)
        .unwrap();
    assert_close("loss", &l, &out["loss"]);
}

#[test]
fn openpi_naming_loads_the_same_model() {
    let m = model_from("openpi/model.safetensors");
    let inp = Inputs::load();
    let out = outputs();
    let c = inp.obs("cond");
    let a = m
        .sample_actions(&c, &inp.get("noise"), &SampleOpts::conditional(10))
        .unwrap();
    assert_close("openpi actions_cond", &a, &out["actions_cond"]);
    let w = Weights::read(&fixtures().join("openpi/model.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(w.naming, pi05::Naming::Openpi);
    let w = Weights::read(&fixtures().join("lerobot/model.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(w.naming, pi05::Naming::LeRobot);
}

#[test]
fn bf16_checkpoint_loads_and_matches_its_rounded_weights() {
    let w = Weights::read(&fixtures().join("bf16/model.safetensors"), &Device::Cpu).unwrap();
    assert!(
        w.dtypes.contains_key("BF16") && w.dtypes.contains_key("F32"),
        "{:?}",
        w.dtypes
    );
    let m = load::build(&w, &config(), DType::F32, &Device::Cpu).unwrap();
    let inp = Inputs::load();
    let out = outputs();
    let cache = m.prefix(&inp.obs("uncond")).unwrap();
    let v = m.velocity(&cache, &inp.get("x_t"), &inp.get("t")).unwrap();
    assert_close("velocity_bf16", &v, &out["velocity_bf16"]);
    let a = m
        .sample_actions(
            &inp.obs("cond"),
            &inp.get("noise"),
            &SampleOpts::conditional(10),
        )
        .unwrap();
    assert_close("actions_cond_bf16", &a, &out["actions_cond_bf16"]);
    // …and differs from the f32 model by more than the tolerance.
    assert!(rel(&v, &out["velocity"]) > TOL);
}

#[test]
fn embed_tokens_may_replace_lm_head() {
    let mut raw = tensors("openpi/model.safetensors");
    let head = raw
        .remove("paligemma_with_expert.paligemma.lm_head.weight")
        .unwrap();
    raw.insert(
        "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight".into(),
        head,
    );
    raw.remove("paligemma_with_expert.gemma_expert.lm_head.weight");
    let w = Weights::from_tensors(raw, Path::new("renamed.safetensors")).unwrap();
    let m = load::build(&w, &config(), DType::F32, &Device::Cpu).unwrap();
    let inp = Inputs::load();
    let pe = m.embed_prefix(&inp.obs("uncond")).unwrap();
    assert_close("prefix_embs", &pe.embs, &outputs()["prefix_embs"]);
}

#[test]
fn missing_unexpected_and_misshapen_tensors_are_listed() {
    let mut raw = tensors("lerobot/model.safetensors");
    let gone = "model.paligemma_with_expert.gemma_expert.model.layers.1.mlp.up_proj.weight";
    raw.remove(gone).unwrap();
    raw.insert(
        "model.state_proj.weight".into(),
        Tensor::zeros((2, 2), DType::F32, &Device::Cpu).unwrap(),
    );
    raw.insert(
        "model.time_mlp_in.bias".into(),
        Tensor::zeros(7, DType::F32, &Device::Cpu).unwrap(),
    );
    let w = Weights::from_tensors(raw, Path::new("broken.safetensors")).unwrap();
    let err = load::build(&w, &config(), DType::F32, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("broken.safetensors"), "{err}");
    assert!(err.contains("1 missing"), "{err}");
    assert!(
        err.contains("paligemma_with_expert.gemma_expert.model.layers.1.mlp.up_proj.weight"),
        "{err}"
    );
    assert!(
        err.contains("unexpected") && err.contains("state_proj.weight"),
        "{err}"
    );
    assert!(err.contains("time_mlp_in.bias: [7]"), "{err}");
    // A file that is not there.
    let err = Weights::read(Path::new("/nonexistent/model.safetensors"), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("/nonexistent/model.safetensors"), "{err}");
}

#[test]
fn config_errors_name_the_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(fixtures().join("lerobot/config.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["paligemma_variant"] = "gemma_9b".into();
    let p = dir.path().join("config.json");
    std::fs::write(&p, v.to_string()).unwrap();
    let err = Pi05Config::from_lerobot_json(&p, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("config.json") && err.contains("paligemma_variant"),
        "{err}"
    );
    v["paligemma_variant"] = "gemma_2b".into();
    v.as_object_mut().unwrap().remove("chunk_size");
    std::fs::write(&p, v.to_string()).unwrap();
    let err = Pi05Config::from_lerobot_json(&p, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("chunk_size") && err.contains("missing"),
        "{err}"
    );
    // The full-size variants.
    v["chunk_size"] = 10.into();
    std::fs::write(&p, v.to_string()).unwrap();
    let full = Pi05Config::from_lerobot_json(&p, None).unwrap();
    assert_eq!(full.paligemma.width, 2048);
    assert_eq!(full.action_expert.width, 1024);
    assert_eq!(full.vision.hidden_size, 1152);
    let err = pi05::load_dir(dir.path(), DType::F32, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("model.safetensors") && err.contains("not found"),
        "{err}"
    );
}

#[test]
fn load_dir_reads_config_sizes_and_weights() {
    // A checkpoint directory with sizes.json beside config.json.
    let dir = tempfile::tempdir().unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(fixtures().join("lerobot").join(f), dir.path().join(f)).unwrap();
    }
    std::fs::copy(fixtures().join("sizes.json"), dir.path().join("sizes.json")).unwrap();
    let m = pi05::load_dir(dir.path(), DType::F32, &Device::Cpu).unwrap();
    let inp = Inputs::load();
    let cache = m.prefix(&inp.obs("uncond")).unwrap();
    let v = m.velocity(&cache, &inp.get("x_t"), &inp.get("t")).unwrap();
    assert_close("velocity", &v, &outputs()["velocity"]);
}

#[derive(serde::Deserialize)]
struct PromptCase {
    task: String,
    advantage: Option<String>,
    normalized_state: Option<Vec<f32>>,
    ids: Vec<u32>,
    mask: Vec<u8>,
}

#[derive(serde::Deserialize)]
struct Prompts {
    max_len: usize,
    lerobot: Vec<PromptCase>,
    openpi: Vec<PromptCase>,
    raw_state: Vec<Vec<f32>>,
    normalized_state: Vec<Vec<f32>>,
    action_normalized: Vec<Vec<Vec<f32>>>,
    action_unnormalized: Vec<Vec<Vec<f32>>>,
}

fn prompts() -> Prompts {
    serde_json::from_str(&std::fs::read_to_string(fixtures().join("prompts.json")).unwrap())
        .unwrap()
}

fn adv(s: &Option<String>) -> Option<bool> {
    s.as_deref().map(|s| s == "positive")
}

#[test]
fn prompts_match_lerobot_and_openpi_ids() {
    let p = prompts();
    let cfg = config();
    for (format, cases) in [
        (PromptFormat::LeRobotState, &p.lerobot),
        (PromptFormat::OpenpiNoState, &p.openpi),
    ] {
        let tok = HfTokenizer::from_file(&fixtures().join("tokenizer.json")).unwrap();
        let b = PromptBuilder::new(tok, format, p.max_len, cfg.max_state_dim);
        for case in cases {
            let got = b
                .build(
                    &case.task,
                    case.normalized_state.as_deref(),
                    adv(&case.advantage),
                )
                .unwrap();
            assert_eq!(
                got.ids, case.ids,
                "{format:?} {:?} {:?}",
                case.task, case.advantage
            );
            assert_eq!(got.mask, case.mask, "{format:?} {:?}", case.task);
        }
    }
    // The fixture's model inputs are these prompts.
    let inp = Inputs::load();
    let tok = inp.get("tokens_cond").to_dtype(DType::U32).unwrap();
    assert_eq!(tok.to_vec2::<u32>().unwrap()[1], p.lerobot[3].ids);
    // The truncation case is really longer than max_len.
    assert!(p.lerobot.last().unwrap().mask.iter().all(|&m| m == 1));
    let err = HfTokenizer::from_file(Path::new("/nonexistent/tokenizer.json")).unwrap_err();
    assert!(err.to_string().contains("/nonexistent/tokenizer.json"));
}

#[test]
fn normalisation_matches_lerobot_processors() {
    let p = prompts();
    let n = Normalizer::from_lerobot_dir(&fixtures().join("lerobot")).unwrap();
    for (raw, want) in p.raw_state.iter().zip(&p.normalized_state) {
        let got = n.normalize_state(raw);
        for (g, w) in got.iter().zip(want) {
            assert!(
                (g - w).abs() <= 1e-5 * (1.0 + w.abs()),
                "{got:?} vs {want:?}"
            );
        }
    }
    for (norm, want) in p.action_normalized.iter().zip(&p.action_unnormalized) {
        let mut flat: Vec<f32> = norm.iter().flatten().copied().collect();
        n.unnormalize_actions(&mut flat, norm[0].len());
        let want: Vec<f32> = want.iter().flatten().copied().collect();
        for (g, w) in flat.iter().zip(&want) {
            assert!((g - w).abs() <= 1e-5 * (1.0 + w.abs()), "{g} vs {w}");
        }
    }
    let err = Normalizer::from_lerobot_dir(Path::new("/nonexistent"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("policy_preprocessor.json") && err.contains("not found"),
        "{err}"
    );
}

/// The flow-matching loss of the fixture's training batch.
fn training_loss(m: &Pi05, cfg: &Pi05Config, inp: &Inputs) -> Tensor {
    m.loss(
        &inp.obs("cond"),
        &inp.get("actions"),
        &inp.get("train_noise"),
        &inp.get("train_time"),
        Some(cfg.action_dim),
    )
    .unwrap()
}

fn trainable(expert_only: bool) -> (Pi05, candle_nn::VarMap, Pi05Config) {
    let mut cfg = config();
    cfg.train_expert_only = expert_only;
    let w = Weights::read(&fixtures().join("lerobot/model.safetensors"), &Device::Cpu).unwrap();
    let (m, vm) = load::build_trainable(&w, &cfg, &Device::Cpu).unwrap();
    (m, vm, cfg)
}

#[test]
fn expert_only_gradients_reach_every_expert_parameter_and_no_frozen_one() {
    let (m, vm, cfg) = trainable(true);
    let inp = Inputs::load();
    let loss = training_loss(&m, &cfg, &inp);
    // The trainable model computes the same loss as the reference.
    assert_close(
        "trainable loss",
        &loss.reshape(1).unwrap(),
        &outputs()["loss"],
    );
    let freeze = pi05::train::freeze_prefixes(&cfg);
    assert_eq!(freeze, vec![pi05::model::BACKBONE_PREFIX]);
    let report = distal_nn::train::gradient_report(&vm, &freeze, &loss).unwrap();
    assert!(report.is_ok(), "{report:?}");
    // 2 layers × 11 expert tensors (2 adaRMS denses with bias, q/k/v/o, 3
    // MLP) + the final adaRMS dense (2) + action in/out and the time MLPs (8).
    assert_eq!(
        report.trainable_ok.len(),
        2 * 11 + 2 + 8,
        "{:?}",
        report.trainable_ok
    );
    assert!(
        report
            .trainable_ok
            .iter()
            .all(|n| !n.starts_with("paligemma_with_expert.paligemma."))
    );
    assert!(report.frozen_ok.iter().any(|n| n.contains("vision_tower")));
    assert!(
        report
            .frozen_ok
            .iter()
            .any(|n| n.contains("language_model.layers.0"))
    );
}

#[test]
fn full_fine_tuning_reaches_the_vision_tower_and_the_lm() {
    let (m, vm, cfg) = trainable(false);
    let inp = Inputs::load();
    let loss = training_loss(&m, &cfg, &inp);
    let report = distal_nn::train::gradient_report(&vm, &[], &loss).unwrap();
    assert!(report.non_finite.is_empty(), "{report:?}");
    let ok = |s: &str| report.trainable_ok.iter().any(|n| n.contains(s));
    assert!(ok("vision_model.embeddings.patch_embedding.weight"));
    assert!(ok("multi_modal_projector.linear.weight"));
    assert!(ok("language_model.embed_tokens.weight"));
    assert!(ok("language_model.layers.1.self_attn.k_proj.weight"));
    // As in the reference, the expert reads each LM layer's keys and values
    // only: the last LM layer's queries, output path and final norm cannot
    // reach the action loss.
    let unreached: Vec<&String> = report.missing.iter().chain(&report.zero).collect();
    for n in &unreached {
        assert!(
            n.contains("language_model.layers.1.self_attn.o_proj")
                || n.contains("language_model.layers.1.self_attn.q_proj")
                || n.contains("language_model.layers.1.mlp")
                || n.contains("language_model.layers.1.post_attention_layernorm")
                || n.contains("language_model.norm"),
            "unexpectedly without gradient: {n}"
        );
    }
    assert_eq!(unreached.len(), 7, "{unreached:?}");
}

#[test]
fn expert_fine_tuning_runs_through_the_trainer() {
    use distal_nn::pi05::train::{TrainSample, batch_loss, freeze_prefixes};
    use distal_nn::train::{TrainConfig, Trainer};
    let (m, vm, cfg) = trainable(true);
    let inp = Inputs::load();
    let p = prompts();
    let obs = inp.obs("uncond");
    let actions = inp.get("actions").narrow(2, 0, cfg.action_dim).unwrap();
    let samples: Vec<TrainSample> = (0..2)
        .map(|i| TrainSample {
            images: obs.images.get(i).unwrap(),
            image_mask: obs.image_masks.get(i).unwrap().to_vec1::<u8>().unwrap(),
            task: p.lerobot[2 * i].task.clone(),
            state: Some(p.normalized_state[i].clone()),
            advantage: Some(i == 0),
            actions: actions.get(i).unwrap(),
        })
        .collect();
    let tok = HfTokenizer::from_file(&fixtures().join("tokenizer.json")).unwrap();
    let prompts = PromptBuilder::new(
        tok,
        PromptFormat::LeRobotState,
        p.max_len,
        cfg.max_state_dim,
    );
    let frozen_before = vm
        .data()
        .lock()
        .unwrap()
        .get("paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.up_proj.weight")
        .unwrap()
        .as_tensor()
        .copy()
        .unwrap();
    let tc = TrainConfig {
        steps: 20,
        lr: 3e-3,
        warmup_steps: 0,
        batch_size: 2,
        ema_decay: Some(0.9),
        ..Default::default()
    };
    let mut trainer = Trainer::new(&vm, tc, &freeze_prefixes(&cfg), samples.len()).unwrap();
    let mut losses = Vec::new();
    trainer
        .run(
            20,
            |idx, rng| {
                let batch: Vec<&TrainSample> = idx.iter().map(|&i| &samples[i]).collect();
                batch_loss(&m, &prompts, &batch, 0.3, rng)
            },
            &mut |s| losses.push(s.loss),
        )
        .unwrap();
    assert_eq!(losses.len(), 20);
    assert!(losses.iter().all(|l| l.is_finite()));
    let head: f64 = losses[..5].iter().sum::<f64>() / 5.0;
    let tail: f64 = losses[15..].iter().sum::<f64>() / 5.0;
    assert!(tail < head, "the loss should fall: {losses:?}");
    let frozen_after = vm
        .data()
        .lock()
        .unwrap()
        .get("paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.up_proj.weight")
        .unwrap()
        .as_tensor()
        .copy()
        .unwrap();
    assert_eq!(rel(&frozen_after, &frozen_before), 0.0);
}

/// `--dtype bf16` (issue 19), on the CPU: the bf16 model (weights and
/// compute, norms and softmax in f32) follows the f32 one to bf16's
/// precision; the errors are printed (docs/PERFORMANCE.md states them).
#[test]
fn bf16_compute_follows_f32_to_bf16_precision() {
    let w = Weights::read(&fixtures().join("lerobot/model.safetensors"), &Device::Cpu).unwrap();
    let f = load::build(&w, &config(), DType::F32, &Device::Cpu).unwrap();
    let h = load::build(&w, &config(), DType::BF16, &Device::Cpu).unwrap();
    assert_eq!(h.dtype(), DType::BF16);
    let inp = Inputs::load();
    let obs = inp.obs("uncond");
    for (name, a, b) in [
        (
            "post_lm_pooled",
            h.post_lm_features(&obs).unwrap(),
            f.post_lm_features(&obs).unwrap(),
        ),
        (
            "velocity",
            h.velocity(&h.prefix(&obs).unwrap(), &inp.get("x_t"), &inp.get("t"))
                .unwrap(),
            f.velocity(&f.prefix(&obs).unwrap(), &inp.get("x_t"), &inp.get("t"))
                .unwrap(),
        ),
        (
            "actions_cond",
            h.sample_actions(
                &inp.obs("cond"),
                &inp.get("noise"),
                &SampleOpts::conditional(10),
            )
            .unwrap(),
            f.sample_actions(
                &inp.obs("cond"),
                &inp.get("noise"),
                &SampleOpts::conditional(10),
            )
            .unwrap(),
        ),
    ] {
        assert_eq!(a.dtype(), DType::F32, "{name}: the outputs are f32");
        let r = rel(&a, &b);
        eprintln!("{name}: bf16 against f32, relative error {r:.2e}");
        assert!(r < 5e-2, "{name}: bf16 is off by {r:e}");
        assert!(r > 1e-6, "{name}: no bf16 rounding at all ({r:e})");
    }
}

/// Mixed precision for fine-tuning: f32 parameters (and AdamW state), bf16
/// compute. The loss follows the f32 loss, every expert parameter gets an
/// f32 gradient through the casts, and the frozen backbone none.
#[test]
fn mixed_precision_fine_tuning_trains_the_f32_expert() {
    let (m, vm, cfg) = trainable(true);
    let m = m.with_dtype(DType::BF16);
    let inp = Inputs::load();
    let loss = training_loss(&m, &cfg, &inp);
    let r = rel(&loss.reshape(1).unwrap(), &outputs()["loss"]);
    eprintln!("loss: bf16 compute against LeRobot's f32, relative error {r:.2e}");
    assert!(r < 5e-2, "bf16 loss off by {r:e}");
    let freeze = pi05::train::freeze_prefixes(&cfg);
    let report = distal_nn::train::gradient_report(&vm, &freeze, &loss).unwrap();
    assert!(report.is_ok(), "{report:?}");
    assert_eq!(report.trainable_ok.len(), 2 * 11 + 2 + 8);
    for (name, var) in vm.data().lock().unwrap().iter() {
        assert_eq!(var.dtype(), DType::F32, "{name} stays an f32 parameter");
    }
}
