//! The report as text: `report.md` (the paper's tables with this run's
//! measurements, the claims, the studies, the timings) and the terminal
//! summary.

use std::fmt::Write as _;

use super::{Report, Status};
use crate::experiment::outputs::{AurocCell, LabelBrief, POLICIES, SuccessStat};
use crate::pipeline::detect::DetectorId;

const COLUMNS: [&str; 3] = ["visual", "hidden", "perturbed"];

/// `report.md` of the report `r`.
pub fn report_markdown(r: &Report) -> String {
    let cfg = &r.config;
    let mut md = String::new();
    let _ = writeln!(md, "# distal experiment — preset `{}`\n", cfg.preset);
    let _ = writeln!(
        md,
        "distal {} · commit {} · master seed {} · {:.0} s of stages run in this invocation\n",
        r.version,
        r.git_commit.as_deref().unwrap_or("unknown"),
        cfg.seed,
        r.seconds_run
    );
    let _ = writeln!(
        md,
        "Everything below was measured in this run; `report.json` holds every number and `config.toml` every setting.\n"
    );
    md.push_str(&premises_markdown(r));
    let _ = writeln!(md, "## Protocol and counts\n");
    let _ = writeln!(
        md,
        "* tasks: {}; perturbations (level {}): {}",
        cfg.tasks.join(", "),
        cfg.perturbation_level,
        cfg.perturbations.join(", ")
    );
    let _ = writeln!(
        md,
        "* demonstrations: {} successful expert episodes per task ({} frames)",
        cfg.demos.per_task, r.demo_frames
    );
    let b = &r.base_training;
    let origin = match &r.base_pretrained {
        Some(m) => format!(
            " (the pretrained base, loaded: trained on {}, commit {})",
            m.machine,
            m.git_commit
                .as_deref()
                .map_or("unknown", |c| &c[..c.len().min(7)])
        ),
        None => " (trained in this run)".to_string(),
    };
    let _ = writeln!(
        md,
        "* base policy: behaviour cloning, {} steps × batch {} in {:.0} s ({:.1} steps/s), loss {:.3} → {:.3}{origin}",
        b.steps, cfg.bc.train.batch_size, b.seconds, b.steps_per_second, b.loss_start, b.loss_end
    );
    let count = |per_variant: usize, per_task: usize, what: &str| {
        if per_task > 0 {
            format!("{per_task} {what} per task, spread over its variants")
        } else {
            format!("{per_variant} {what} per variant")
        }
    };
    let _ = writeln!(
        md,
        "* deployment: {} of the base policy ({} variants, {} episodes)",
        count(
            cfg.deploy.episodes_per_variant,
            cfg.deploy.episodes_per_task,
            "rollouts"
        ),
        r.deployment.len(),
        r.deployment.iter().map(|c| c.episodes).sum::<usize>()
    );
    let _ = writeln!(
        md,
        "* evaluation: {} test seeds × {}{}, played by each of the {} training run(s) of every fine-tune; the CFG weight of RECAP and DistAL is chosen from {:?} on a held-out seed ({} per weight, pooled over the training runs)",
        cfg.eval.seeds,
        count(
            cfg.eval.episodes_per_variant,
            cfg.eval.episodes_per_task,
            "episodes"
        ),
        if cfg.eval.perturbed {
            " (clean and perturbed)"
        } else {
            " (clean tasks)"
        },
        cfg.finetune.seeds,
        cfg.eval.guidance,
        if cfg.eval.sweep_episodes_per_task > 0 {
            count(0, cfg.eval.sweep_episodes_per_task, "episodes")
        } else {
            "as many episodes as a test seed".to_string()
        }
    );
    for p in POLICIES.iter().filter(|p| **p != "base") {
        let Some(t) = r.finetunes.get(*p) else {
            continue;
        };
        if t.steps == 0 {
            let _ = writeln!(
                md,
                "* fine-tune {p}: no training (nothing to train on): it is the base policy"
            );
            continue;
        }
        let _ = write!(
            md,
            "* fine-tune {p}: {} steps on {} frames in {:.0} s, loss {:.3} → {:.3}",
            t.steps, t.frames, t.seconds, t.loss_start, t.loss_end
        );
        for (j, other) in t.seeds.iter().enumerate() {
            let _ = write!(
                md,
                " (training run {}: loss → {:.3}{})",
                j + 1,
                other.loss_end,
                other
                    .validation
                    .as_ref()
                    .map(|v| format!(", held out {:.4}", v.loss))
                    .unwrap_or_default()
            );
        }
        match &t.validation {
            Some(v) => {
                let _ = writeln!(
                    md,
                    "; on {} held-out episode(s) ({} frames) its loss is {:.4} against the base's {:.4}",
                    v.episodes, v.frames, v.loss, v.base_loss
                );
            }
            None => md.push('\n'),
        }
    }
    let _ = writeln!(md, "\n## Base policy in deployment\n");
    let _ = writeln!(md, "| variant | success |\n|---|---|");
    for c in &r.deployment {
        let _ = writeln!(md, "| {} | {}/{} |", c.variant, c.successes, c.episodes);
    }
    let off: Vec<String> = r
        .base_success_clean
        .iter()
        .filter(|(_, (_, ok))| !ok)
        .map(|(t, (s, _))| format!("{t} ({:.0}%)", 100.0 * s))
        .collect();
    if off.is_empty() {
        let _ = writeln!(
            md,
            "\nThe base policy's clean success lies in the intended 40–80% on every task."
        );
    } else {
        let _ = writeln!(
            md,
            "\nOutside the intended 40–80% base success: {}.",
            off.join(", ")
        );
    }
    let _ = writeln!(md, "\n## Failure prediction (Tables I and II)\n");
    let _ = writeln!(
        md,
        "Detectors fitted on the base policy's training frames (the demonstrations) and scored on every deployment frame{}. Columns: clean episodes of visual-failure tasks, clean episodes of hidden-failure tasks, perturbed episodes. Balanced sampling of up to {} failed and {} successful episodes per variant.",
        if cfg.detect.variance_stride > 1 {
            format!(
                " (the variance detector on every {}-th frame)",
                cfg.detect.variance_stride
            )
        } else {
            String::new()
        },
        cfg.detect.per_class,
        cfg.detect.per_class
    );
    md.push_str(&auroc_markdown(r));
    let _ = writeln!(md, "\n![detector scores](detectors.png)\n");
    let _ = writeln!(md, "## Rewards, values and labels\n");
    let _ = writeln!(
        md,
        "| method | positive | positive in successes | positive in failures | mean reward (success / failure) | value loss | mean abs(V − G) |\n|---|---|---|---|---|---|---|"
    );
    for (m, l) in &r.labels {
        let _ = writeln!(
            md,
            "| {m} | {:.1}% | {:.1}% | {:.1}% | {:.3} / {:.3} | {:.3} → {:.3} | {:.3} |",
            100.0 * l.summary.positive_fraction,
            100.0 * l.positive_fraction[0],
            100.0 * l.positive_fraction[1],
            l.mean_reward[0],
            l.mean_reward[1],
            l.value_loss[0],
            l.value_loss[1],
            l.value_mae
        );
    }
    if r.labels.values().any(|l| l.validation.is_some()) {
        let _ = writeln!(
            md,
            "\nThe value nets ({}) on their training episodes and on the held-out episodes (stratified by outcome), with the weights kept by early stopping:\n\n| method | episodes train / held out | loss train / held out | MAE train / held out | MAE of the mean return (held out) | kept step |\n|---|---|---|---|---|---|",
            value_net_words(cfg)
        );
        for (m, l) in &r.labels {
            if let Some(v) = &l.validation {
                let _ = writeln!(
                    md,
                    "| {m} | {} / {} | {:.3} / {:.3} | {:.3} / {:.3} | {:.3} | {} |",
                    v.train_episodes,
                    v.val_episodes,
                    v.train_loss,
                    v.val_loss,
                    v.train_mae,
                    v.val_mae,
                    v.mean_baseline_mae,
                    v.best_step
                );
            }
        }
    }
    let _ = writeln!(md, "\n![value function](values.png)\n");
    let _ = writeln!(md, "## Success rates (Table III)\n");
    let _ = writeln!(
        md,
        "Success over the episodes of {} test seeds, in %, with a 95% two-way bootstrap CI that resamples the training runs and the episodes. {}. Fine-tunes train the action expert only, from the base policy, on the same deployment set; every training run of every policy plays the same episodes.\n",
        cfg.eval.seeds,
        if cfg.finetune.seeds > 1 {
            format!(
                "Each fine-tune has {} training runs and the base policy one, so the fine-tunes' CIs cover training seeds as well as episodes",
                cfg.finetune.seeds
            )
        } else {
            "Each policy has one training run (`finetune.seeds` = 1), so the CIs cover episode-to-episode variation only, not what another training run would do".to_string()
        }
    );
    md.push_str(&success_markdown(r));
    for p in ["recap", "distal"] {
        if let Some(res) = r.evaluation.get(p) {
            let sw: Vec<String> = res
                .sweep
                .iter()
                .map(|(w, s)| format!("w={w}: {:.0}%", 100.0 * s))
                .collect();
            let _ = writeln!(
                md,
                "\n{p}: held-out sweep {} → w = {}",
                sw.join(", "),
                res.guidance
            );
        }
    }
    let _ = writeln!(md, "\n![success](success.png)\n");
    md.push_str(&comparisons_markdown(r));
    let _ = writeln!(md, "## The paper's claims and this run\n");
    let _ = writeln!(
        md,
        "Each claim beside what this run measured, whichever way it goes. The benchmark and its hyperparameters were not tuned to favour any method. A success claim holds only where its paired 95% CI excludes 0.\n"
    );
    md.push_str(&claims_markdown(r));
    md.push('\n');
    md.push_str(&studies_markdown(r));
    let _ = writeln!(
        md,
        "## Timings\n\n| stage | seconds | reused |\n|---|---|---|"
    );
    for t in &r.timings {
        let _ = writeln!(
            md,
            "| {} | {:.1} | {} |",
            t.stage,
            t.seconds,
            if t.reused { "yes" } else { "" }
        );
    }
    md
}

/// "Can this run test the paper?": the premises as a markdown section.
pub fn premises_markdown(r: &Report) -> String {
    let mut md = String::from("## Can this run test the paper?\n\n");
    md.push_str("The claims below are conclusive only where the premises they rest on pass: the detector claims need the base band and the visual drop, the success claims every premise except the label agreement (which is for reading them) and the minimum detectable differences (which say how small a difference the run could have found).\n\n");
    md.push_str("| premise | requirement | this run | status |\n|---|---|---|---|\n");
    for p in &r.premises {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} |",
            p.name,
            p.requirement,
            p.measured,
            p.status.word()
        );
    }
    let conclusive = r.claims.iter().filter(|c| c.conclusive).count();
    let _ = writeln!(
        md,
        "\n{conclusive} of {} claims are conclusive in this run.\n",
        r.claims.len()
    );
    md
}

/// The paired comparisons as a markdown section (empty without any).
pub fn comparisons_markdown(r: &Report) -> String {
    if r.comparisons.is_empty() {
        return String::new();
    }
    let mut md = String::from("### Paired comparisons\n\n");
    let runs = if r.config.finetune.seeds > 1 {
        format!(
            "Each fine-tune has {} training runs, resampled in every replicate (each policy's independently), so their CIs cover training-seed variation too; the base policy has one",
            r.config.finetune.seeds
        )
    } else {
        "Each policy here has one training run, so the CI covers episode-to-episode variation, not what another training run would do".to_string()
    };
    let _ = writeln!(
        md,
        "Every policy runs the same test episodes (variant and environment seed), so differences are paired: the 95% CI resamples the shared episodes (one resample for both policies). {runs}. MDE: the smallest true difference these counts detect at α = 0.05 with 80% power. Points are percentage points.\n"
    );
    md.push_str("| A − B | episodes | A − B [95% CI] | p | MDE | shared episodes |\n|---|---|---|---|---|---|\n");
    for c in &r.comparisons {
        match (&c.difference, &c.error) {
            (Some(d), _) => {
                let _ = writeln!(
                    md,
                    "| {} − {} | {} | {:+.1} [{:+.1}, {:+.1}] | {:.3} | {} | {} |",
                    c.a,
                    c.b,
                    c.scope,
                    100.0 * d.difference,
                    100.0 * d.ci[0],
                    100.0 * d.ci[1],
                    d.p_value,
                    c.mde.map_or("n/a".into(), |m| format!("{:.1}", 100.0 * m)),
                    d.n_episodes
                );
            }
            (None, e) => {
                let _ = writeln!(
                    md,
                    "| {} − {} | {} | not computed: {} | | | |",
                    c.a,
                    c.b,
                    c.scope,
                    e.as_deref().unwrap_or("unknown")
                );
            }
        }
    }
    md.push('\n');
    md
}

/// The claims as a markdown table.
pub fn claims_markdown(r: &Report) -> String {
    let mut md =
        String::from("| the paper claims | paper | this run | verdict |\n|---|---|---|---|\n");
    for c in &r.claims {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} |",
            c.claim, c.paper, c.measured, c.verdict
        );
    }
    md
}

fn opt_pct(s: Option<&SuccessStat>) -> String {
    s.map_or("–".into(), pct)
}

/// The label and success cells of a study row: positive fractions in
/// successes / failures, w, clean and perturbed success.
fn arm_cells(
    labels: &LabelBrief,
    guidance: f64,
    clean: &SuccessStat,
    perturbed: Option<&SuccessStat>,
) -> String {
    format!(
        "{:.1}% / {:.1}% | {guidance} | {} | {}",
        100.0 * labels.positive_fraction[0],
        100.0 * labels.positive_fraction[1],
        pct(clean),
        opt_pct(perturbed)
    )
}

/// The studies beyond the paper, as markdown sections (empty when none ran).
pub fn studies_markdown(r: &Report) -> String {
    let mut md = String::new();
    if !r.ablations.is_empty() {
        let _ = writeln!(md, "## Beyond the paper: reward ablations\n");
        let _ = writeln!(
            md,
            "Each arm changes one thing in DistAL's reward; labels, value net, fine-tune and evaluation are as in the DistAL row (same deployment set, same seeds). Success on the test seeds, mean with a 95% CI, in %.\n"
        );
        let _ = writeln!(
            md,
            "| arm | change | positive in successes / failures | w | clean | perturbed |\n|---|---|---|---|---|---|"
        );
        for a in &r.ablations {
            let cells = arm_cells(&a.labels, a.guidance, &a.clean, a.perturbed.as_ref());
            let _ = writeln!(md, "| {} | {} | {cells} |", a.arm, a.change);
        }
        md.push('\n');
    }
    if !r.rounds.is_empty() {
        let _ = writeln!(
            md,
            "## Beyond the paper: rounds of advantage conditioning\n"
        );
        let _ = writeln!(
            md,
            "Round r ≥ 2 deploys round r − 1's DistAL policy (\"Advantage: positive\", its chosen w), scores the new frames against the demonstrations, relabels every deployment episode so far with one value net and fine-tunes the base policy's action expert on all of them.\n"
        );
        let _ = writeln!(
            md,
            "| round | deployment success | episodes labelled | positive in successes / failures | w | clean | perturbed |\n|---|---|---|---|---|---|---|"
        );
        for x in &r.rounds {
            let cells = arm_cells(&x.labels, x.guidance, &x.clean, x.perturbed.as_ref());
            let _ = writeln!(
                md,
                "| {} | {:.0}% | {} | {cells} |",
                x.round,
                100.0 * x.deploy_success,
                x.episodes
            );
        }
        md.push('\n');
    }
    if !r.sweep.is_empty() {
        let _ = writeln!(md, "## Beyond the paper: base success sweep\n");
        let _ = writeln!(
            md,
            "The whole protocol once per demonstration count (each run's own report is in its directory). Clean-task success on the test seeds, in %; the gain is DistAL's mean minus the base policy's.\n"
        );
        let _ = writeln!(
            md,
            "| demos per task | base in deployment | base | SFT | RECAP | DistAL | DistAL − base | run |\n|---|---|---|---|---|---|---|---|"
        );
        for p in &r.sweep {
            let g = |k: &str| p.clean.get(k);
            let gain = match (g("distal"), g("base")) {
                (Some(d), Some(b)) => format!("{:+.0} pts", 100.0 * (d.mean - b.mean)),
                _ => "–".into(),
            };
            let _ = writeln!(
                md,
                "| {} | {:.0}% | {} | {} | {} | {} | {} | `{}` |",
                p.demos,
                100.0 * p.base_deploy_clean,
                opt_pct(g("base")),
                opt_pct(g("sft")),
                opt_pct(g("recap")),
                opt_pct(g("distal")),
                gain,
                p.dir
            );
        }
        md.push('\n');
    }
    md
}

/// `mean% [lo, hi]` of a success rate.
pub fn pct(s: &SuccessStat) -> String {
    format!(
        "{:.0}% [{:.0}, {:.0}]",
        100.0 * s.mean,
        100.0 * s.ci95[0],
        100.0 * s.ci95[1]
    )
}

fn cell_text(c: Option<&AurocCell>) -> String {
    match c.map(|c| &c.report) {
        Some(Ok(r)) => format!(
            "{:.2} [{:.2}, {:.2}] ({}/{})",
            r.auroc, r.ci95[0], r.ci95[1], r.n_pos, r.n_neg
        ),
        Some(Err(e)) if e.contains("needs both") => "n/a (one class only)".into(),
        Some(Err(e)) => format!("n/a ({e})"),
        None => "n/a".into(),
    }
}

/// The AUROC tables as markdown.
pub fn auroc_markdown(r: &Report) -> String {
    let mut s = String::new();
    for (level, title) in [
        ("trajectory_mean", "per trajectory, mean over steps"),
        ("trajectory_max", "per trajectory, max over steps"),
        ("timestep", "per timestep"),
    ] {
        let _ = writeln!(
            s,
            "\n**AUROC {title}** (failure = positive; [95% bootstrap CI] (failed/successful items))\n"
        );
        let _ = writeln!(s, "| detector | visual | hidden | perturbed | mean |");
        let _ = writeln!(s, "|---|---|---|---|---|");
        for det in DetectorId::ALL {
            let det = det.to_string();
            let mut row = format!("| {det} |");
            for col in COLUMNS {
                let c = r
                    .failure_prediction
                    .iter()
                    .find(|c| c.detector == det && c.level == level && c.column == col);
                let _ = write!(row, " {} |", cell_text(c));
            }
            let m = r.failure_prediction_mean[&det][level];
            let _ = write!(row, " {} |", m.map_or("n/a".into(), |m| format!("{m:.2}")));
            let _ = writeln!(s, "{row}");
        }
    }
    s
}

/// Table III as markdown.
pub fn success_markdown(r: &Report) -> String {
    let cfg = &r.config;
    let mut s = String::new();
    let mut head = "| policy | w |".to_string();
    let mut rule = "|---|---|".to_string();
    for t in &cfg.tasks {
        let _ = write!(head, " {t} |");
        rule.push_str("---|");
    }
    if cfg.eval.perturbed {
        for k in &cfg.perturbations {
            let _ = write!(head, " {k} |");
            rule.push_str("---|");
        }
    }
    head.push_str(" clean | all |");
    rule.push_str("---|---|");
    let _ = writeln!(s, "{head}\n{rule}");
    for p in POLICIES {
        let Some(res) = r.evaluation.get(p) else {
            continue;
        };
        let w = if res.sweep.is_empty() {
            "–".to_string()
        } else {
            format!("{}", res.guidance)
        };
        let mut row = format!("| {p} | {w} |");
        for t in &cfg.tasks {
            let _ = write!(row, " {} |", pct(&res.per_task[t]));
        }
        if cfg.eval.perturbed {
            for k in &cfg.perturbations {
                let _ = write!(row, " {} |", pct(&res.per_perturbation[k]));
            }
        }
        let _ = write!(row, " {} | {} |", pct(&res.clean), pct(&res.all));
        let _ = writeln!(s, "{row}");
    }
    s
}

/// The terminal summary: Table III and the mean AUROCs.
pub fn terminal_summary(r: &Report) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "failure prediction, mean AUROC over columns (trajectory mean / max / timestep):"
    );
    for det in DetectorId::ALL {
        let det = det.to_string();
        let m = &r.failure_prediction_mean[&det];
        let f = |l: &str| m[l].map_or("  n/a".to_string(), |v| format!("{v:.2}"));
        let _ = writeln!(
            s,
            "  {det:<12} {} / {} / {}",
            f("trajectory_mean"),
            f("trajectory_max"),
            f("timestep")
        );
    }
    let _ = writeln!(
        s,
        "success rate over {} test seeds × {} training run(s) of each fine-tune (mean [95% CI]):",
        r.config.eval.seeds, r.config.finetune.seeds
    );
    for p in POLICIES {
        if let Some(res) = r.evaluation.get(p) {
            let _ = writeln!(
                s,
                "  {p:<7} clean {:<18} all {}",
                pct(&res.clean),
                pct(&res.all)
            );
        }
    }
    let failed: Vec<&str> = r
        .premises
        .iter()
        .filter(|p| matches!(p.status, Status::Fail | Status::NotMeasured))
        .map(|p| p.name.as_str())
        .collect();
    if failed.is_empty() {
        let _ = writeln!(s, "can this run test the paper? every premise passes");
    } else {
        let _ = writeln!(
            s,
            "can this run test the paper? not fully: {} fail or are not measured",
            failed.join(", ")
        );
    }
    let held = r.claims.iter().filter(|c| c.holds == Some(true)).count();
    let measurable = r.claims.iter().filter(|c| c.holds.is_some()).count();
    let conclusive = r.claims.iter().filter(|c| c.conclusive).count();
    let _ = writeln!(
        s,
        "the paper's claims: {held} of {measurable} measurable ones hold in this run, {conclusive} conclusive (report.md lists each)"
    );
    s
}

/// What the value nets read, in words.
fn value_net_words(cfg: &crate::experiment::ExperimentConfig) -> &'static str {
    use crate::pipeline::labels::ValueEncoder;
    if cfg.value.vlm.is_some() {
        return "the paper's SigLIP → Gemma3 value net, its own tower on the images";
    }
    match cfg.value.encoder {
        ValueEncoder::OwnFromPolicy => {
            "their own vision tower on the images, trainable, initialised from the base policy's"
        }
        ValueEncoder::OwnFresh => {
            "their own vision tower on the images, trainable, freshly initialised"
        }
        ValueEncoder::PolicyTokens => {
            "the base policy's frozen tower tokens, the DistAL reward's own input: a diagnostic"
        }
    }
}
