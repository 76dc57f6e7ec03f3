//! `preco train --algo meco`: the MeCo baseline, Reptile over per-task PPO
//! inner loops (decisions D31).

use super::progress_bar;
use super::{build_config, fmt_score, refuse_settings_on_resume, train_settings_given, TrainArgs};
use anyhow::{bail, Result};
use preco_coordinator::meco::{MecoSettings, MecoTrainer};
use preco_coordinator::{fmt_lr, TrainConfig, CHECKPOINT_FILE};
use preco_learner::DesignBaseline;
use std::process::ExitCode;

/// Starts the MeCo run in `--out`, or resumes it.
fn start(a: &TrainArgs) -> Result<MecoTrainer> {
    let device = preco_policy::device(&a.device)?;
    let checkpoint = a.out.join(CHECKPOINT_FILE);
    if a.resume {
        refuse_settings_on_resume(&a.out, train_settings_given(a))?;
        let set: Vec<&str> = [
            ("--inner-iterations", a.inner_iterations.is_some()),
            ("--meta-lr", a.meta_lr.is_some()),
        ]
        .into_iter()
        .filter_map(|(flag, given)| given.then_some(flag))
        .collect();
        if !set.is_empty() {
            bail!(
                "--resume continues the MeCo run saved in {} with its own settings; {} cannot change them",
                a.out.display(),
                set.join(", ")
            );
        }
        if !checkpoint.exists() {
            bail!("{}: no checkpoint to resume from", checkpoint.display());
        }
        return Ok(MecoTrainer::resume_on(
            &checkpoint,
            a.out.clone(),
            a.run.iterations,
            &device,
        )?);
    }
    if checkpoint.exists() {
        bail!(
            "{} already holds a run (checkpoint {}); pass --resume to continue it or choose another --out",
            a.out.display(),
            checkpoint.display()
        );
    }
    let (config, settings) = new_run_config(a)?;
    Ok(MecoTrainer::new_on(
        config,
        settings,
        a.out.clone(),
        &device,
    )?)
}

/// The configuration and MeCo settings of the new run the flags describe.
/// Without `--iterations` (and without `--config`), the outer steps match
/// the preset's PreCo budget in policy iterations (`⌈iterations /
/// (inner·K)⌉`), and evaluations and checkpoints come every outer step
/// unless `--eval-interval`/`--checkpoint-interval` say otherwise.
pub(super) fn new_run_config(a: &TrainArgs) -> Result<(TrainConfig, MecoSettings)> {
    let defaults = MecoSettings::default();
    let settings = MecoSettings {
        inner_iterations: a.inner_iterations.unwrap_or(defaults.inner_iterations),
        meta_lr: a.meta_lr.unwrap_or(defaults.meta_lr),
    };
    if let Err(e) = settings.validate() {
        let flag = if settings.inner_iterations == 0 {
            "--inner-iterations"
        } else {
            "--meta-lr"
        };
        bail!("{flag}: {e}");
    }
    if a.run.design_batch_iterations.is_some() {
        bail!(
            "--design-batch-iterations does not apply to --algo meco (an inner loop's learner lives one outer step, decisions D46)"
        );
    }
    if a.run.design_baseline == Some(DesignBaseline::Episode) {
        bail!(
            "--design-baseline episode does not apply to --algo meco (an inner loop's learner lives one outer step, decisions D51)"
        );
    }
    if a.run.empty_floor.is_some() {
        bail!(
            "--empty-floor does not apply to --algo meco (an inner loop's iterations are not the run's, decisions D60)"
        );
    }
    let mut config = build_config(a)?;
    if a.config.is_none() {
        if a.run.iterations.is_none() {
            config.iterations = settings.outer_steps_for(config.iterations, config.tasks.len());
            // D34: the preset's horizon counts PreCo iterations; MeCo's
            // decays over its own outer steps unless --lr-horizon says.
            config.lr_horizon = a.run.lr_horizon;
        }
        if a.run.eval_interval.is_none() {
            config.eval_interval = 1;
        }
        if a.run.checkpoint_interval.is_none() {
            config.checkpoint_interval = 1;
        }
    }
    Ok((config, settings))
}

/// Runs (or resumes) a MeCo run with a progress bar over outer steps.
pub fn train(a: TrainArgs) -> Result<ExitCode> {
    let mut t = start(&a)?;
    let c = t.config().clone();
    let s = t.settings().clone();
    tracing::info!(
        algo = "meco",
        tasks = %c.tasks.join(","),
        outer_steps = c.iterations,
        inner_iterations = s.inner_iterations,
        meta_lr = s.meta_lr,
        steps_per_task = c.steps_per_task,
        params = t.policy().n_params(),
        out = %a.out.display(),
        "training"
    );
    let bar = progress_bar(a.quiet, c.iterations as u64, t.iteration() as u64, "outer");
    let mut last_eval = f64::NAN;
    t.run(|r| {
        let it = &r.report;
        if let Some(e) = it.eval_score {
            last_eval = e;
            tracing::info!(
                iteration = it.iteration,
                timesteps = it.timesteps,
                policy_iterations = r.policy_iterations,
                eval = %fmt_score(e),
                train = %fmt_score(it.train_score),
                design = ?it.eval_design,
                "evaluation"
            );
        }
        bar.set_position(it.iteration as u64 + 1);
        bar.set_message(format!(
            "steps {}  eval {}  train {}  lr {}  meta step {:.3}",
            it.timesteps,
            fmt_score(last_eval),
            fmt_score(it.train_score),
            fmt_lr(it.update.lr),
            r.meta_step_norm
        ));
    })?;
    bar.finish();
    println!(
        "done: {} MeCo outer steps ({} policy iterations), last evaluation {}; outputs in {} (metrics.csv, TensorBoard events, best_design.json/png, policy.safetensors, {CHECKPOINT_FILE})",
        t.iteration(),
        t.iteration() * c.tasks.len() * s.inner_iterations,
        fmt_score(last_eval),
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}
