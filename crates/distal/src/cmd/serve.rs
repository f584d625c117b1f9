//! `distal serve`: a policy behind openpi's websocket protocol.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use distal::pipeline::pi05_inputs::Pi05Checkpoint;
use distal::pipeline::policy_train::PolicyFiles;
use distal_nn::device::DeviceSpec;
use distal_serve::mapping::InputSpec;
use distal_serve::policy::{ConstantPolicy, FlowServePolicy, Pi05ServePolicy, ServePolicy};
use distal_serve::{ServeConfig, run_until_signal};

/// Serve a policy over openpi's websocket protocol.
///
/// Any openpi client (LIBERO's main.py, `openpi_client.WebsocketClientPolicy`,
/// a robot) connects unchanged: a metadata frame on connect, msgpack-numpy
/// observations in, `actions` (float32, (H, D)) with `server_timing` and
/// `policy_timing` out; errors come back as a text frame and close 1011.
/// `GET /healthz` answers 200. Concurrent requests are batched into one
/// policy call. Stops gracefully on Ctrl-C or SIGTERM. See docs/SERVING.md.
#[derive(Args, Debug)]
#[command(after_help = "Examples:\n  \
    distal serve --policy constant:10,7\n  \
    distal serve --policy runs/experiment/base --port 8000\n  \
    distal serve --policy runs/experiment/finetune_distal --label positive --cfg-weight 1.5\n  \
    distal serve --policy runs/x/base --config libero.toml --host 0.0.0.0 --api-key $KEY")]
pub struct ServeArgs {
    /// A checkpoint directory (policy.safetensors, policy.json and
    /// tokenizer.json, e.g. runs/NAME/base), `pi05:DIR` (a LeRobot pi0.5
    /// checkpoint: config.json, model.safetensors, the policy_*processor
    /// files), or `constant:H,D` (zeros of shape (H, D), for wiring checks
    /// and protocol benchmarks).
    #[arg(long)]
    pub policy: String,
    /// pi0.5: the PaliGemma tokenizer.json [default: DIR/tokenizer.json].
    #[arg(long, value_name = "FILE")]
    pub tokenizer: Option<PathBuf>,
    /// pi0.5: the prompt the checkpoint was trained with.
    #[arg(long, value_enum, default_value = "lerobot")]
    pub prompt_format: super::policy::FormatArg,
    /// pi0.5: how non-square camera images are padded to the model's
    /// square resolution: `auto` pads as the checkpoint's own stack did in
    /// training (LeRobot's -3 for a checkpoint in LeRobot's naming,
    /// openpi's -1 for openpi's naming).
    #[arg(long, value_enum, default_value = "auto")]
    pub image_padding: super::policy::PaddingArg,
    /// pi0.5: where the model runs: cpu, cuda (GPU 0) or cuda:N (a build
    /// with the `cuda` feature). The benchmark's policies run on the CPU.
    #[arg(long, default_value = "cpu", value_name = "cpu|cuda[:N]")]
    pub device: DeviceSpec,
    /// pi0.5: compute dtype, f32 or bf16 (norms and softmax in f32).
    #[arg(long, default_value = "f32", value_parser = distal_nn::device::parse_dtype)]
    pub dtype: candle_core::DType,
    /// Address to bind [default: 127.0.0.1; 0.0.0.0 exposes the server].
    #[arg(long)]
    pub host: Option<String>,
    /// Port (0: any free port; the address is printed) [default: 8000].
    #[arg(long)]
    pub port: Option<u16>,
    /// A TOML file with every setting (flags given here override it): the
    /// observation mapping, metadata, limits, batching. See docs/SERVING.md.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Require `Authorization: Api-Key <KEY>` on the websocket upgrade.
    #[arg(long, env = "DISTAL_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Classifier-free guidance weight (1 = conditional only) [default: 1].
    #[arg(long)]
    pub cfg_weight: Option<f64>,
    /// Advantage label appended to prompts: positive, negative or none
    /// [default: none].
    #[arg(long)]
    pub label: Option<String>,
    /// Most requests batched into one policy call [default: 16].
    #[arg(long)]
    pub max_batch: Option<usize>,
    /// How long a batch waits for more requests, ms (the wait ends early
    /// once every open connection has one queued) [default: 2].
    #[arg(long)]
    pub max_wait_ms: Option<f64>,
    /// Largest message accepted, MiB [default: 64].
    #[arg(long)]
    pub max_message_mib: Option<usize>,
    /// Largest single array accepted, MiB [default: 32].
    #[arg(long)]
    pub max_array_mib: Option<usize>,
    /// Euler steps per action chunk [default: 10].
    #[arg(long)]
    pub euler_steps: Option<usize>,
    /// Seed of the sampling noise [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// The constant policy sleeps this long per call (a stand-in for a GPU
    /// policy in throughput benchmarks).
    #[arg(long, default_value_t = 0.0)]
    pub constant_cost_ms: f64,
    /// ... plus this long per batched item beyond the first.
    #[arg(long, default_value_t = 0.0)]
    pub constant_cost_per_item_ms: f64,
    /// Threads of the network runtime (inference has its own thread).
    #[arg(long, default_value_t = 2)]
    pub io_threads: usize,
}

fn millis(ms: f64, flag: &str) -> Result<Duration> {
    if !(ms.is_finite() && ms >= 0.0) {
        bail!("{flag} must be a non-negative number of milliseconds");
    }
    Ok(Duration::from_secs_f64(ms / 1e3))
}

/// The settings: the config file, then the flags.
pub fn config(a: &ServeArgs) -> Result<ServeConfig> {
    let mut c = match &a.config {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            ServeConfig::from_toml(&text).with_context(|| format!("in {}", p.display()))?
        }
        None => ServeConfig::default(),
    };
    if let Some(h) = &a.host {
        c.host = h.clone();
    }
    if let Some(p) = a.port {
        c.port = p;
    }
    if a.api_key.is_some() {
        c.api_key = a.api_key.clone();
    }
    if let Some(w) = a.cfg_weight {
        c.cfg_weight = w;
    }
    if let Some(l) = &a.label {
        c.label = l.clone();
    }
    if let Some(n) = a.max_batch {
        c.max_batch = n;
    }
    if let Some(w) = a.max_wait_ms {
        c.max_wait_ms = w;
    }
    if let Some(m) = a.max_message_mib {
        c.max_message_bytes = m << 20;
    }
    if let Some(m) = a.max_array_mib {
        c.max_array_bytes = m << 20;
    }
    if let Some(s) = a.euler_steps {
        c.euler_steps = s;
    }
    if let Some(s) = a.seed {
        c.seed = s;
    }
    Ok(c)
}

/// The policy named by `--policy`.
pub fn load_policy(a: &ServeArgs, c: &ServeConfig) -> Result<Box<dyn ServePolicy>> {
    if !a.policy.starts_with("pi05:") && (a.device.is_gpu() || a.dtype != candle_core::DType::F32) {
        bail!(
            "--device {} --dtype {:?}: only pi05:DIR policies run on a GPU or in bf16; \
             the benchmark's policies and constant:H,D run in f32 on the CPU",
            a.device,
            a.dtype
        );
    }
    if a.policy.starts_with("constant:") {
        let mut p = ConstantPolicy::parse(&a.policy).map_err(anyhow::Error::msg)?;
        p.cost = millis(a.constant_cost_ms, "--constant-cost-ms")?;
        p.cost_per_item = millis(a.constant_cost_per_item_ms, "--constant-cost-per-item-ms")?;
        return Ok(Box::new(p));
    }
    if let Some(dir) = a.policy.strip_prefix("pi05:") {
        return load_pi05(a, c, Path::new(dir));
    }
    let dir = Path::new(&a.policy);
    if !dir.join("policy.json").is_file() {
        bail!(
            "--policy {}: not constant:H,D and not a checkpoint directory \
             (policy.json, policy.safetensors, tokenizer.json)",
            a.policy
        );
    }
    let (_vm, policy, tok) = PolicyFiles::load(dir)
        .with_context(|| format!("loading the policy in {}", dir.display()))?;
    let pc = policy.config();
    let spec = InputSpec {
        cameras: pc.cameras,
        image_size: pc.image_size(),
        // The benchmark's policies see square images; a client's other
        // shapes get openpi's padding.
        padding: distal_nn::image::Padding::Openpi,
        state_dim: pc.state_dim,
    };
    tracing::info!(
        ?spec,
        horizon = pc.action_horizon,
        dim = pc.action_dim,
        "policy loaded"
    );
    Ok(Box::new(FlowServePolicy::new(
        policy,
        tok,
        spec,
        c.euler_steps,
        c.seed,
    )))
}

/// A pi0.5 checkpoint: the mapping's cameras (`[mapping] images`) fill its
/// first image slots.
fn load_pi05(a: &ServeArgs, c: &ServeConfig, dir: &Path) -> Result<Box<dyn ServePolicy>> {
    let m = Pi05Checkpoint {
        model: dir.to_path_buf(),
        tokenizer: a.tokenizer.clone(),
        prompt_format: a.prompt_format.into(),
        dtype: a.dtype,
        cameras: Vec::new(),
        padding: a.image_padding.padding(),
    };
    let loaded = m.load(&a.device.open()?)?;
    let (model, padding) = (loaded.model, loaded.padding);
    let cfg = model.config().clone();
    let prompts = m.prompts(&cfg)?;
    let norm = distal_nn::pi05::normalize::Normalizer::from_lerobot_dir(dir)?;
    let cameras = c.mapping.images.len().min(cfg.image_keys.len());
    let p = Pi05ServePolicy::new(
        model,
        prompts,
        norm,
        cameras,
        padding,
        c.euler_steps,
        c.seed,
    )
    .map_err(anyhow::Error::msg)
    .with_context(|| format!("serving the pi0.5 checkpoint {}", dir.display()))?;
    tracing::info!(
        spec = ?p.input_spec(),
        shape = ?p.action_shape(),
        slots = ?cfg.image_keys,
        padding = padding.name(),
        "pi0.5 loaded"
    );
    Ok(Box::new(p))
}

pub fn run(a: &ServeArgs) -> Result<()> {
    let c = config(a)?;
    let policy = load_policy(a, &c)?;
    if c.host != "127.0.0.1" && c.host != "localhost" && c.host != "::1" && c.api_key.is_none() {
        tracing::warn!(host = %c.host, "serving beyond this machine without --api-key");
    }
    run_until_signal(c, policy, a.io_threads, |addr| {
        use std::io::Write;
        println!("distal serve: listening on ws://{addr} (health: http://{addr}/healthz)");
        let _ = std::io::stdout().flush();
    })?;
    println!("distal serve: stopped");
    Ok(())
}
