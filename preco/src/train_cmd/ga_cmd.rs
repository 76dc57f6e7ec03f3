//! `preco train --algo ga`: Evolution Gym's GA baseline (decisions D29).

use super::progress_bar;
use super::{split_tasks, train_settings_given, TrainArgs, PRETRAIN_TASKS};
use anyhow::{bail, Result};
use clap::Args;
use preco_ga::{GaConfig, GaRun, CHECKPOINT_FILE};
use std::process::ExitCode;

/// Settings of `--algo ga`.
#[derive(Args, Debug, Clone, Default)]
pub struct GaFlags {
    /// GA: population size (default 12, the PreCo paper's).
    #[arg(long)]
    population: Option<usize>,
    /// GA: unique robots to train in all (default 200).
    #[arg(long)]
    max_evaluations: Option<usize>,
    /// GA: episode length limit of each robot's environments (default: the
    /// task's own); for quick trials.
    #[arg(long)]
    episode_steps: Option<usize>,
}

impl GaFlags {
    fn given(&self) -> Vec<&'static str> {
        [
            ("--population", self.population.is_some()),
            ("--max-evaluations", self.max_evaluations.is_some()),
            ("--episode-steps", self.episode_steps.is_some()),
        ]
        .into_iter()
        .filter_map(|(f, g)| g.then_some(f))
        .collect()
    }
}

/// The GA's flags belong to `--algo ga` only.
pub fn refuse_ga_flags(a: &TrainArgs) -> Result<()> {
    let given = a.ga.given();
    if !given.is_empty() {
        bail!("{} apply only to --algo ga", given.join(", "));
    }
    Ok(())
}

/// Flags of the PreCo trainer that mean nothing to the GA: every run setting
/// `preco train` knows ([`train_settings_given`]) except the task, the seed
/// and the evaluation interval, which the GA has too, and the PreCo-only ones
/// besides.
fn refuse_preco_flags(a: &TrainArgs) -> Result<()> {
    const GA_SETTINGS: [&str; 3] = ["--tasks", "--seed", "--eval-interval"];
    let mut set = train_settings_given(a);
    set.retain(|f| !GA_SETTINGS.contains(f));
    set.extend(
        [
            ("--iterations", a.run.iterations.is_some()),
            ("--device", a.device != "cpu"),
            ("--meta-lr", a.meta_lr.is_some()),
            ("--stage-iterations", a.stage_iterations.is_some()),
        ]
        .into_iter()
        .filter_map(|(f, g)| g.then_some(f)),
    );
    if !set.is_empty() {
        bail!(
            "--algo ga has its own settings (--population, --max-evaluations, --inner-iterations, --eval-interval, --episode-steps, --seed) and runs on the CPU; {} do not apply",
            set.join(", ")
        );
    }
    Ok(())
}

/// The new GA run the flags describe, the PreCo flags refused.
pub fn new_run_config(a: &TrainArgs) -> Result<GaConfig> {
    refuse_preco_flags(a)?;
    ga_config(a)
}

/// The GA configuration the flags describe.
pub fn ga_config(a: &TrainArgs) -> Result<GaConfig> {
    let tasks = split_tasks(&a.run.tasks);
    let [task] = tasks.as_slice() else {
        bail!(
            "--algo ga evolves robots for one task; --tasks names {} ({})",
            tasks.len(),
            a.run.tasks
        );
    };
    preco_envs::TaskId::from_name(task)?;
    let mut c = GaConfig::new(task);
    let g = &a.ga;
    if let Some(v) = g.population {
        c.population = v;
    }
    if let Some(v) = g.max_evaluations {
        c.max_evaluations = v;
    }
    if let Some(v) = a.inner_iterations {
        c.inner.iterations = v;
    }
    if let Some(v) = a.run.eval_interval {
        c.inner.eval_interval = v;
    }
    c.inner.episode_steps = g.episode_steps;
    if let Some(s) = a.run.seed {
        c.seed = s;
    }
    // Name the flag behind a bad value.
    if let Err(e) = c.validate() {
        let flag = match &e {
            preco_ga::GaError::Config { field, .. } => match *field {
                "population" => "--population",
                "max_evaluations" => "--max-evaluations",
                "inner_iterations" => "--inner-iterations",
                "eval_interval" => "--eval-interval",
                "episode_steps" => "--episode-steps",
                _ => "GA settings",
            },
            _ => "GA settings",
        };
        bail!("{flag}: {e}");
    }
    Ok(c)
}

/// `preco train --algo ga`.
pub fn train(a: &TrainArgs) -> Result<ExitCode> {
    refuse_preco_flags(a)?;
    let checkpoint = a.out.join(CHECKPOINT_FILE);
    let mut run = if a.resume {
        let mut set = a.ga.given();
        if a.inner_iterations.is_some() {
            set.push("--inner-iterations");
        }
        if a.run.seed.is_some() {
            set.push("--seed");
        }
        if a.run.eval_interval.is_some() {
            set.push("--eval-interval");
        }
        if a.run.tasks != PRETRAIN_TASKS {
            set.push("--tasks");
        }
        if !set.is_empty() {
            bail!(
                "--resume continues the GA run saved in {} with its own settings; {} cannot change them",
                a.out.display(),
                set.join(", ")
            );
        }
        if !checkpoint.exists() {
            bail!("{}: no GA checkpoint to resume from", checkpoint.display());
        }
        GaRun::resume(a.out.clone())?
    } else {
        if checkpoint.exists() {
            bail!(
                "{} already holds a GA run (checkpoint {}); pass --resume to continue it or choose another --out",
                a.out.display(),
                checkpoint.display()
            );
        }
        GaRun::create(ga_config(a)?, a.out.clone())?
    };
    let c = run.config().clone();
    tracing::info!(
        task = %c.inner.task,
        population = c.population,
        max_evaluations = c.max_evaluations,
        inner_iterations = c.inner.iterations,
        steps = c.max_evaluations as u64 * c.inner.steps_per_robot(),
        out = %a.out.display(),
        "GA training"
    );
    let bar = progress_bar(
        a.quiet,
        c.max_evaluations as u64,
        run.state().trained as u64,
        "robots",
    );
    run.run_to_end(|r| {
        bar.set_position(r.robot as u64 + 1);
        bar.set_message(format!(
            "generation {}  fitness {:.3}  best {:.3}  steps {}",
            r.generation, r.fitness, r.eval_score, r.timesteps
        ));
    })?;
    bar.finish();
    let best = run.state().best.as_ref().map_or(f64::NAN, |b| b.fitness);
    println!(
        "done: {} robots in {} generations, best fitness {best:.3}; outputs in {} (metrics.csv, best_design.json/png, policy.safetensors, {CHECKPOINT_FILE})",
        run.state().trained,
        run.state().generation + 1,
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cmd {
        #[command(flatten)]
        train: TrainArgs,
    }

    fn parse(args: &[&str]) -> TrainArgs {
        let mut v = vec!["train"];
        v.extend_from_slice(args);
        Cmd::parse_from(v).train
    }

    #[test]
    fn ga_flags_build_the_ga_config_and_bad_values_name_their_flag() {
        let a = parse(&[
            "--algo",
            "ga",
            "--tasks",
            "Walker-v0",
            "--population",
            "4",
            "--max-evaluations",
            "6",
            "--inner-iterations",
            "3",
            "--eval-interval",
            "2",
            "--seed",
            "9",
        ]);
        let c = ga_config(&a).unwrap();
        assert_eq!(
            (c.population, c.max_evaluations, c.inner.iterations),
            (4, 6, 3)
        );
        assert_eq!((c.inner.eval_interval, c.seed), (2, 9));
        let e = ga_config(&parse(&["--algo", "ga"]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("one task") && e.contains("names 4"), "{e}");
        let e = ga_config(&parse(&[
            "--algo",
            "ga",
            "--tasks",
            "Walker-v0",
            "--max-evaluations",
            "3",
        ]))
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("--max-evaluations") && e.contains('3'), "{e}");
        let e = refuse_preco_flags(&parse(&["--algo", "ga", "--layers", "2"]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("--layers"), "{e}");
        let e = refuse_ga_flags(&parse(&["--population", "5"]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("--population"), "{e}");
    }
}
