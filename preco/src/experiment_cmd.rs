//! `preco experiment`: one command per table of the PreCo paper (decisions
//! D32). The plan, its execution and the results live in preco-experiment;
//! this is the command line and the progress bar.

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use preco_experiment::exec::available_algos;
use preco_experiment::plan::parse_seeds;
use preco_experiment::{
    run_plan, write_results, Budget, Method, Plan, PlanOptions, StepOutcome, Table,
};
use std::path::PathBuf;
use std::process::ExitCode;

/// `preco experiment` options.
#[derive(Args, Debug)]
pub struct ExperimentArgs {
    /// Which table: `1` (FT against Scratch and the baselines on the 5
    /// targets), `3` (PreCo-Scratch against PreCo-Sep-Scratch on 10 tasks),
    /// `zero-shot` (against the random baseline) or `all`.
    #[arg(long, default_value = "all")]
    table: String,
    /// `tiny` (seconds per step), `reduced` (about 2 hours per seed of the
    /// PreCo part on 2 cores) or `paper`.
    #[arg(long, default_value = "reduced")]
    budget: String,
    /// Comma-separated seeds.
    #[arg(long, default_value = "1,2,3")]
    seeds: String,
    /// Output directory: one directory per step, OUT/seedS/METHOD/TASK, and
    /// results.md, results.csv, plots/, designs/.
    #[arg(long, default_value = "runs/experiment")]
    out: PathBuf,
    /// Comma-separated methods: preco, preco-sep, meco, cuco, ga, scratch.
    #[arg(long, default_value = "preco,preco-sep,meco,cuco,ga,scratch")]
    methods: String,
    /// Appendix G.2: Pusher-v0 and Carrier-v0 join pre-training, Thrower-v0
    /// the targets (use another --out than the plain experiment's).
    #[arg(long)]
    extended: bool,
    /// Print the plan (each step's command line and budget) and stop.
    #[arg(long)]
    dry_run: bool,
    /// Rewrite results.md, results.csv and the pictures from what is on
    /// disk; run nothing.
    #[arg(long)]
    report_only: bool,
    /// Only these targets and Table 3 tasks (tests).
    #[arg(long, hide = true)]
    targets: Option<String>,
    /// Steps run at once (each a `preco` process with the cores divided
    /// among them: one thread each on 2 cores); a fine-tune or zero-shot
    /// starts once its pre-training is done. Default: one per core. The
    /// results do not depend on it.
    #[arg(long)]
    jobs: Option<std::num::NonZeroUsize>,
    /// No progress bar (log lines only).
    #[arg(long)]
    quiet: bool,
}

pub fn experiment(a: ExperimentArgs) -> Result<ExitCode> {
    let options = PlanOptions {
        tables: Table::parse(&a.table)?,
        budget: Budget::parse(&a.budget)?.spec(),
        seeds: parse_seeds(&a.seeds)?,
        methods: Method::parse_list(&a.methods)?,
        extended: a.extended,
        targets: a.targets.as_ref().map(|t| {
            t.split(',')
                .map(|s| s.trim().to_string())
                .filter(|s| !s.is_empty())
                .collect()
        }),
    };
    let plan = Plan::new(options);
    let exe = std::env::current_exe().context("cannot find the preco executable")?;
    let algos = available_algos(&exe)?;
    if a.dry_run {
        print!("{}", plan.describe(&a.out));
        let missing: Vec<&str> = plan
            .steps
            .iter()
            .filter_map(|s| s.algo)
            .filter(|x| !algos.contains(*x))
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        if !missing.is_empty() {
            println!(
                "not available in this build (skipped): preco train --algo {}",
                missing.join(", --algo ")
            );
        }
        return Ok(ExitCode::SUCCESS);
    }
    let mut failure = None;
    if !a.report_only {
        let bar = if a.quiet {
            ProgressBar::hidden()
        } else {
            let b = ProgressBar::new(plan.steps.len() as u64);
            b.set_style(
                ProgressStyle::with_template(
                    "{elapsed_precise} [{bar:30}] step {pos}/{len}  {msg}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
            );
            b
        };
        let jobs = a
            .jobs
            .or_else(|| std::thread::available_parallelism().ok())
            .map_or(1, |j| j.get());
        let result = run_plan(
            &plan,
            &a.out,
            &exe,
            &algos,
            jobs,
            |k, n, step, outcome| match outcome {
                None => {
                    bar.set_message(step.id.clone());
                    tracing::info!(step = %step.id, k = k + 1, n, "step");
                }
                Some(o) => {
                    bar.inc(1);
                    if let StepOutcome::Ran { resumed, seconds } = o {
                        tracing::info!(step = %step.id, resumed, seconds, "step finished");
                    }
                }
            },
        );
        bar.finish_and_clear();
        if let Err(e) = result {
            failure = Some(e);
        }
    }
    let summary = write_results(&plan, &a.out, &algos)?;
    for (name, check) in [
        ("FT beats Scratch at equal steps", &summary.ft_beats_scratch),
        ("zero-shot beats random", &summary.zero_shot_beats_random),
    ] {
        if let Some(c) = check {
            println!(
                "{name} on ≥ {} of 5: {} ({} of {} compared)",
                c.needed,
                c.verdict(),
                c.wins,
                c.compared
            );
        }
    }
    println!(
        "results: {} and {}",
        summary.markdown.display(),
        summary.csv.display()
    );
    match failure {
        Some(e) => Err(e.into()),
        None => Ok(ExitCode::SUCCESS),
    }
}
