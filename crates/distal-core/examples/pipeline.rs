//! The DistAL scoring chain on synthetic data, end to end:
//! kNN distance → reward → returns → value targets → advantages → labels.
//!
//! Run: `cargo run --release -p distal-core --example pipeline`

use distal_core::EpisodeLayout;
use distal_core::advantage::{AdvantageKind, advantages, label_advantages};
use distal_core::auroc::auroc_per_trajectory;
use distal_core::bins::{TargetKind, ValueBins};
use distal_core::knn::{BuildOptions, KnnIndex, Reduce};
use distal_core::returns::{ReturnConfig, normalised_returns};
use distal_core::reward::{DistalRewardConfig, distal_rewards};
use rand::{RngExt, SeedableRng};

fn main() -> Result<(), distal_core::Error> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let dim = 16;
    // "Training" embeddings around the origin.
    let n_train = 2000;
    let train: Vec<f32> = (0..n_train * dim)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    // 20 deployment episodes of 30 frames over two tasks; failed episodes
    // drift away from the training distribution as they go.
    let episode_lengths = vec![30; 20];
    let success: Vec<bool> = (0..20).map(|e| e % 3 != 0).collect();
    let task: Vec<usize> = (0..20).map(|e| e % 2).collect();
    let mut deploy = Vec::new();
    for (e, &ok) in success.iter().enumerate() {
        for t in 0..episode_lengths[e] {
            let drift = if ok { 0.0 } else { 0.05 * t as f32 };
            deploy.extend((0..dim).map(|_| rng.random_range(-1.0f32..1.0) + drift));
        }
    }
    let n_frames = deploy.len() / dim;

    // Step 1: kNN distance of every deployment frame to the training frames.
    let index = KnnIndex::build(&train, n_train, dim, None, &BuildOptions::default())?;
    let distances = index
        .search(&deploy, n_frames, 10, None)?
        .score(Reduce::Mean);
    // Step 2: dense reward in [-1, 0] (mean -1) with the terminal failure penalty.
    let layout = EpisodeLayout::from_lengths(&episode_lengths)?;
    let rewards = distal_rewards(
        &distances,
        &layout,
        &success,
        &DistalRewardConfig::default(),
    )?;
    // Returns normalised per task, and the value net's one-hot targets over 201 bins.
    let returns = normalised_returns(&rewards.rewards, &layout, &task, &ReturnConfig::default())?;
    let bins = ValueBins::default();
    let targets = bins.targets(&returns.returns, TargetKind::OneHot)?;
    // A value net would be trained on `targets`; stand in with a constant prediction.
    let values = vec![-0.5; n_frames];
    // Step 4: advantages, 30% positive per task.
    let adv = advantages(AdvantageKind::MonteCarlo, &returns, &values, &layout)?;
    let labels = label_advantages(&adv, &layout, &task, 70.0)?;

    let failed: Vec<bool> = (0..n_frames).map(|i| !success[i / 30]).collect();
    let auroc = auroc_per_trajectory(&distances, &failed, &layout, Default::default())?;
    println!(
        "frames: {n_frames}, target rows: {}",
        targets.len() / bins.n_bins()
    );
    println!("kNN distance AUROC (per trajectory, mean): {auroc:.3}");
    println!(
        "positive labels: {:.1}% ({} of {})",
        100.0 * labels.summary.positive_fraction,
        labels.summary.n_positive,
        labels.summary.n_frames
    );
    Ok(())
}
