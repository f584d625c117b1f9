//! The `distal` command line.

mod cmd;
mod npy;

use distal::progress;

use clap::{Parser, Subcommand};

/// DistAL: make robot VLA policies better from their own deployment data.
///
/// distal scores deployment frames by their kNN distance to the base policy's
/// training embeddings, turns the distance into a dense reward, fits a
/// distributional value function, labels advantages and fine-tunes an
/// advantage-conditioned flow policy (O'Mahoney & Havoutis, DistAL).
#[derive(Parser, Debug)]
#[command(name = "distal", version, propagate_version = true)]
struct Cli {
    /// Log level (off, error, warn, info, debug, trace); RUST_LOG, when set,
    /// takes precedence and also takes per-module filters.
    #[arg(long, global = true, default_value = "warn",
          value_parser = ["off", "error", "warn", "info", "debug", "trace"])]
    log: String,
    /// Worker threads of distal's own parallel work (kNN, rendering; default:
    /// all cores; at most 4 × the cores, minimum cap 16). candle's tensor ops
    /// follow RAYON_NUM_THREADS (default 1).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the paper's whole protocol on the embedded benchmark.
    ///
    /// Stages, each sealed in its own directory under --out with a manifest:
    ///
    ///   demos      scripted expert demonstrations per task (LeRobot dataset)
    ///
    ///   base       behaviour cloning of the base flow policy; its vision tower
    ///              then plays "the VLA's SigLIP" and stays frozen
    ///
    ///   deploy     rollouts of the base policy on every clean and perturbed
    ///              variant, with success labels (LeRobot dataset)
    ///
    ///   detect     five OOD detectors as failure predictors (kNN on encoder and
    ///              on trunk features, Mahalanobis, VAE, action-chunk variance),
    ///              AUROC per trajectory and per timestep (Tables I, II)
    ///
    ///   labels_*   DistAL (kNN reward) and RECAP (binary reward): returns, a
    ///              201-bin value net, MC advantages, 30%-positive labels
    ///
    ///   finetune_* SFT (success-filtered), RECAP and DistAL fine-tunes of the
    ///              action expert from the base policy
    ///
    ///   eval_*     success per task and perturbation over test seeds; the CFG
    ///              weight is picked on a held-out seed (Table III)
    ///
    /// Studies beyond the paper, each off unless asked for (flags below or
    /// [studies] in the config), each adding stages and a report section:
    ///
    ///   --ablations     one DistAL arm per reward change (labels_abl_*,
    ///                   finetune_abl_*, eval_abl_*): terminal penalty off,
    ///                   min-max normalisation, no rescale, other detectors as
    ///                   the reward, k in {1, 5, 50}
    ///
    ///   --rounds N      rounds 2..N of advantage conditioning (deploy_rN,
    ///                   labels_rN, finetune_rN, eval_rN)
    ///
    ///   --sweep-demos   the whole protocol per demonstration count, under
    ///                   sweep/demos_<n>/, to relate base success to the gain
    ///
    /// The report goes to <out>/report.md and <out>/report.json, with PNG
    /// figures. See docs/EXPERIMENT.md.
    #[command(verbatim_doc_comment)]
    Experiment(cmd::experiment::ExperimentArgs),
    /// kNN distance scores of query embeddings against an index (.npy in, .npy out).
    Knn(cmd::knn::KnnArgs),
    /// AUROC of per-frame scores as failure predictors (JSON out).
    Auroc(cmd::auroc::AurocArgs),
    /// Per-frame rewards and returns of a deployment dataset (DistAL or RECAP).
    Reward(cmd::reward::RewardArgs),
    /// Advantages and per-task positive/negative labels from returns and values.
    Advantage(cmd::advantage::AdvantageArgs),
    /// The embedded tabletop benchmark: list, render, bench, eval.
    #[command(subcommand)]
    Sim(cmd::sim::SimCommand),
    /// Benchmarks against the reference implementations.
    #[command(subcommand)]
    Bench(cmd::bench::BenchCommand),
    /// Serve a policy over openpi's websocket protocol (LIBERO, robots).
    Serve(cmd::serve::ServeArgs),
    /// LeRobot datasets (v3.0, v2.1): info, frames.
    #[command(subcommand)]
    Dataset(cmd::dataset::DatasetCommand),
    /// pi0.5 features (SigLIP or post-LM) of every frame of a dataset.
    Embed(cmd::embed::EmbedArgs),
    /// pi0.5 checkpoints: sample one frame, benchmark sampling.
    #[command(subcommand)]
    Policy(cmd::policy::PolicyCommand),
    /// The paper's value net (SigLIP + Gemma3 + MLP head over return bins):
    /// train on per-frame returns, predict values. See docs/VALUE.md.
    #[command(subcommand)]
    Value(cmd::value::ValueCommand),
}

/// candle sizes its matmul parallelism from `RAYON_NUM_THREADS` (falling
/// back to counting physical cores through /proc/cpuinfo on every matmul).
/// The benchmark tier's models are small enough that one thread per op is
/// fastest (docs/PERFORMANCE.md), so unless the user chose, candle gets one
/// thread; distal's own rayon work (kNN, rendering) still uses every core
/// through the global pool built below.
fn default_candle_threads() {
    for var in ["RAYON_NUM_THREADS", "CANDLE_NUM_THREADS"] {
        if std::env::var_os(var).is_none() {
            // SAFETY: this runs first thing in `main`, before any other thread
            // exists (no pool, logger or runtime has started yet), so no
            // concurrent reader or writer of the environment can exist.
            unsafe { std::env::set_var(var, "1") };
        }
    }
}

fn main() -> std::process::ExitCode {
    default_candle_threads();
    let cli = Cli::parse();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(&cli.log));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let max_threads = (4 * cores).max(16);
    let threads = cli.threads.unwrap_or(cores);
    if !(1..=max_threads).contains(&threads) {
        // More threads than this only adds scheduling overhead (5000 threads
        // made a 100-row kNN take 27 s).
        eprintln!(
            "error: --threads {threads} is out of range: it must be in 1..={max_threads} \
             (4 × the {cores} cores available, at least 16)"
        );
        return std::process::ExitCode::FAILURE;
    }
    if let Err(e) = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
    {
        eprintln!("error: cannot start {threads} threads: {e}");
        return std::process::ExitCode::FAILURE;
    }
    let result = match &cli.command {
        Command::Experiment(a) => cmd::experiment::run(a),
        Command::Knn(a) => cmd::knn::run(a),
        Command::Auroc(a) => cmd::auroc::run(a),
        Command::Reward(a) => cmd::reward::run(a),
        Command::Advantage(a) => cmd::advantage::run(a),
        Command::Sim(c) => cmd::sim::run(c),
        Command::Bench(c) => cmd::bench::run(c),
        Command::Serve(a) => cmd::serve::run(a),
        Command::Dataset(c) => cmd::dataset::run(c),
        Command::Embed(a) => cmd::embed::run(a),
        Command::Policy(c) => cmd::policy::run(c),
        Command::Value(c) => cmd::value::run(c),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_text(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// The error and its causes, joined by ": " as anyhow's `{:#}` joins them,
/// but without a cause whose text an outer message already contains (many
/// error types print their source in their own message, which `{:#}` then
/// repeats: "X: the directory D does not exist: the directory D does not
/// exist").
fn error_text(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let msg = cause.to_string();
        if msg.is_empty() || out.contains(&msg) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&msg);
    }
    out
}
