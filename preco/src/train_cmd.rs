//! `preco train` and `preco eval`: co-design training (one task from scratch,
//! or multi-task pre-training) and zero-shot evaluation of a checkpoint.

use crate::evaluated::EvaluatedPolicy;
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use preco_coordinator::cuco::{CucoConfig, CucoRun, CUCO_FILE};
use preco_coordinator::{
    fmt_lr, Preset, RunSpec, StatsSource, TrainConfig, TrainError, TrainedPolicy, Trainer,
    CHECKPOINT_FILE,
};
use preco_envs::{InvalidDesign, TaskId};
use preco_learner::{ActionRatio, DesignBaseline, ValueClip};
use preco_policy::{PolicyError, Variant};
use preco_sim::Robot;
use std::path::PathBuf;
use std::process::ExitCode;

mod ga_cmd;
mod meco;

/// PreCo's pre-training tasks (the paper's K = 4).
pub const PRETRAIN_TASKS: &str = "Walker-v0,PlatformJumper-v0,UpStepper-v0,ObstacleTraverser-v0";

/// Budget presets.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum PresetArg {
    /// 1 layer, d = 64, 2048 steps per task per iteration, 60 iterations,
    /// the learning rate decaying over 150 unless --iterations is given
    /// (decisions D34): half an hour on 2 cores.
    Small,
    /// The paper: 3 layers, d = 128, 5120 steps per task, 2000 iterations.
    Paper,
}

/// Network variant.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum VariantArg {
    /// PreCo: one encoder for design and control.
    Shared,
    /// PreCo-Sep: separate design and control networks.
    Separate,
}

/// The co-design algorithm (PreCo and its baselines share `preco train`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum)]
pub enum AlgoArg {
    /// PreCo: one universal design-and-control policy (`--variant` applies).
    #[default]
    Preco,
    /// PreCo-Sep: `--variant separate`.
    PrecoSep,
    /// CuCo: NCA designer, transformer controller, curriculum 3×3 → 5×5
    /// (decisions D30).
    Cuco,
    /// MeCo: Reptile over per-task PPO inner loops (decisions D31).
    Meco,
    /// Evolution Gym's GA baseline: evolved bodies, one MLP PPO each
    /// (decisions D29).
    Ga,
}

/// How a step's PPO ratio is formed.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum RatioArg {
    /// The reference: one ratio of the joint probability of all cells.
    Joint,
    /// One clipped ratio per cell (ours, decisions D20; the small preset's
    /// default, D28).
    PerCell,
}

impl From<RatioArg> for ActionRatio {
    fn from(r: RatioArg) -> ActionRatio {
        match r {
            RatioArg::Joint => ActionRatio::Joint,
            RatioArg::PerCell => ActionRatio::PerCell,
        }
    }
}

/// The settings of a run, shared by `preco train` and `preco submit`.
#[derive(Args, Debug, Clone)]
pub struct RunFlags {
    /// Comma-separated task names; one task trains from scratch, several
    /// pre-train on all at once.
    #[arg(long, default_value = PRETRAIN_TASKS)]
    pub tasks: String,
    /// Budget preset; the options below override it.
    #[arg(long, value_enum, default_value_t = PresetArg::Small)]
    preset: PresetArg,
    /// PPO iterations.
    #[arg(long)]
    iterations: Option<usize>,
    /// Transitions per task per iteration.
    #[arg(long)]
    steps_per_task: Option<usize>,
    /// Parallel environments per task.
    #[arg(long)]
    envs_per_task: Option<usize>,
    /// Split each task's environments into this many shards, each with its
    /// own random stream (a distributed job with the same shards gives the
    /// same bytes).
    #[arg(long)]
    shards_per_task: Option<usize>,
    /// Seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Encoder layers.
    #[arg(long)]
    layers: Option<usize>,
    /// Embedding width.
    #[arg(long)]
    d_model: Option<usize>,
    /// Feed-forward width.
    #[arg(long)]
    d_ff: Option<usize>,
    /// PreCo (shared) or PreCo-Sep (separate).
    #[arg(long, value_enum)]
    variant: Option<VariantArg>,
    /// Iterations between evaluations.
    #[arg(long)]
    eval_interval: Option<usize>,
    /// Iterations between checkpoints.
    #[arg(long)]
    checkpoint_interval: Option<usize>,
    /// PPO epochs per iteration.
    #[arg(long)]
    epochs: Option<usize>,
    /// Minibatches per epoch.
    #[arg(long)]
    minibatches: Option<usize>,
    /// Learning rate.
    #[arg(long)]
    lr: Option<f64>,
    /// Iterations over which the learning rate decays linearly to 0
    /// (default: `--iterations`, also the new one of `--resume
    /// --iterations N`; an explicit horizon is kept on resume; decisions
    /// D27; the small preset's run without `--iterations` decays over 150,
    /// D34). Give the planned length of a longer run to reproduce its first
    /// iterations, e.g. 2000 for the first 1M steps of the paper's
    /// from-scratch run.
    #[arg(long)]
    lr_horizon: Option<usize>,
    /// PPO ratio of design steps: `per-cell` (each cell's ratio clipped on
    /// its own; the small preset's default, decisions D20, D28) or `joint`
    /// (the reference; the paper preset's default).
    #[arg(long, value_enum)]
    design_ratio: Option<RatioArg>,
    /// PPO ratio of control steps: `per-cell` (each actuator's ratio clipped
    /// on its own; the small preset's default, decisions D20, D28) or
    /// `joint` (the reference; the paper preset's default).
    #[arg(long, value_enum)]
    control_ratio: Option<RatioArg>,
    /// Weight of a design row's surrogate and entropy terms against a
    /// control row's in the PPO loss: 1 is the reference (decisions D33);
    /// the small preset's default is 32 on several tasks, 1 on one (D37).
    #[arg(long)]
    design_weight: Option<f64>,
    /// Iterations the design weight holds for; later iterations weight
    /// design rows 1 (default: the whole run; decisions D36).
    #[arg(long)]
    design_weight_iterations: Option<usize>,
    /// The entropy coefficient of design rows (default: the entropy
    /// coefficient of every row, 0.01, as the reference; decisions D38).
    #[arg(long)]
    design_entropy_coef: Option<f64>,
    /// Range of the clipped value loss: `surrogate` (the surrogate's clip,
    /// 0.1, the reference and the default), `off` (the plain squared
    /// error), or a number > 0 (decisions D39).
    #[arg(long)]
    value_clip: Option<ValueClip>,
    /// A factor on the learning rate of the parameters only design rows
    /// train: the design head, and PreCo-Sep's design encoder (default 1,
    /// the reference; decisions D43).
    #[arg(long)]
    design_lr_scale: Option<f64>,
    /// Iterations whose design rows make one design update: the design
    /// rows of K iterations are held and train the body distribution
    /// together in the K-th update, while control trains every iteration
    /// (default 1, the reference; decisions D46).
    #[arg(long)]
    design_batch_iterations: Option<usize>,
    /// What a design row's advantage is measured against: `critic` (the
    /// critic's value of the design state, normalised with every row; the
    /// reference and the default), `population` (each body against the
    /// mean and std of the bodies in its update; decisions D47) or
    /// `episode` (each body's whole-episode return against the bodies whose
    /// episodes ended in its update; decisions D51).
    #[arg(long)]
    design_baseline: Option<DesignBaseline>,
    /// Episodes each sampled body lives: the N − 1 episodes after a valid
    /// design start with the same body, and its design row is judged by
    /// the last one's return (default 1, the reference; needs
    /// `--design-baseline episode`; decisions D55).
    #[arg(long)]
    body_episodes: Option<usize>,
    /// A floor on each cell's probability of the empty material in sampled
    /// designs, falling linearly to 0 over `--empty-floor-iterations`: a
    /// number in (0, 1) (default: none, the reference; decisions D60).
    #[arg(long)]
    empty_floor: Option<f64>,
    /// Iterations the empty-material floor falls to 0 over (default: half
    /// the run).
    #[arg(long, requires = "empty_floor")]
    empty_floor_iterations: Option<usize>,
    /// What a sampled design that breaks EvoGym's validity rule (one
    /// 4-connected piece with an actuator) becomes: `end` (its episode ends
    /// with return 0, the reference and the default) or `keep-largest-part`
    /// (the body keeps its largest part that holds an actuator; decisions
    /// D44).
    #[arg(long)]
    invalid_design: Option<InvalidDesign>,
    /// 1: collect iteration j with the weights of iteration j − 1, so that
    /// actors collect while the learner updates (decisions D25); 0, the
    /// default: synchronous.
    #[arg(long)]
    max_policy_lag: Option<usize>,
}

/// `preco train` options.
#[derive(Args, Debug)]
pub struct TrainArgs {
    #[command(flatten)]
    run: RunFlags,
    /// MeCo: PPO iterations of each task's inner loop per outer step
    /// (default 20, the paper's). GA: PPO iterations (4 envs × 128 steps
    /// each) per robot (default 100).
    #[arg(long)]
    inner_iterations: Option<usize>,
    /// MeCo: Reptile's meta learning rate (default 0.25, the paper's).
    #[arg(long)]
    meta_lr: Option<f64>,
    /// Co-design algorithm: PreCo or one of the paper's baselines;
    /// `--iterations`, `--eval-interval`, `--checkpoint-interval` and
    /// `--lr-horizon` count outer steps for `meco`.
    #[arg(long, value_enum, default_value_t = AlgoArg::Preco)]
    pub algo: AlgoArg,
    /// CuCo: iterations of each curriculum stage, one value for all or a
    /// comma-separated list, one per stage (default: `--iterations` split
    /// evenly over the stages).
    #[arg(long, value_delimiter = ',')]
    stage_iterations: Option<Vec<usize>>,
    #[command(flatten)]
    ga: ga_cmd::GaFlags,
    /// Run directory (metrics, checkpoints, best design, final weights).
    #[arg(long, default_value = "runs/pretrain")]
    out: PathBuf,
    /// Continue the run in `--out` from its checkpoint.
    #[arg(long)]
    resume: bool,
    /// Control only: train a controller for this fixed robot file
    /// (`{"body": [[...]], "connections": null | [[a, b], ...]}`) instead of
    /// co-designing.
    #[arg(long)]
    robot: Option<PathBuf>,
    /// A JSON training config (as saved in checkpoints) instead of a preset.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Print the settings a new run with these flags would have (the
    /// algorithm and its resolved configuration, as JSON) and stop; nothing
    /// is written. `preco experiment` records them to notice a build whose
    /// defaults changed.
    #[arg(long)]
    print_config: bool,
    /// No progress bar (log lines only).
    #[arg(long)]
    quiet: bool,
    /// Where the network runs: cpu, or cuda / cuda:N (built with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: String,
}

/// The run the flags describe, as the service's job specs describe runs.
pub fn run_spec(a: &RunFlags, robot: Option<&PathBuf>) -> Result<RunSpec> {
    let robot = robot.map(|path| Robot::read(path)).transpose()?;
    let (fixed_robot, fixed_connections) = match robot {
        Some(r) => (Some(r.body.to_codes()), r.connections),
        None => (None, None),
    };
    Ok(RunSpec {
        tasks: split_tasks(&a.tasks),
        preset: match a.preset {
            PresetArg::Small => Preset::Small,
            PresetArg::Paper => Preset::Paper,
        },
        iterations: a.iterations,
        steps_per_task: a.steps_per_task,
        envs_per_task: a.envs_per_task,
        shards_per_task: a.shards_per_task,
        seed: a.seed,
        layers: a.layers,
        d_model: a.d_model,
        d_ff: a.d_ff,
        variant: a.variant.map(|v| match v {
            VariantArg::Shared => Variant::Shared,
            VariantArg::Separate => Variant::Separate,
        }),
        eval_interval: a.eval_interval,
        checkpoint_interval: a.checkpoint_interval,
        epochs: a.epochs,
        minibatches: a.minibatches,
        lr: a.lr,
        lr_horizon: a.lr_horizon,
        design_ratio: a.design_ratio.map(ActionRatio::from),
        control_ratio: a.control_ratio.map(ActionRatio::from),
        design_weight: a.design_weight,
        design_weight_iterations: a.design_weight_iterations,
        design_entropy_coef: a.design_entropy_coef,
        value_clip: a.value_clip,
        design_lr_scale: a.design_lr_scale,
        design_batch_iterations: a.design_batch_iterations,
        design_baseline: a.design_baseline,
        body_episodes: a.body_episodes,
        empty_floor: a.empty_floor,
        empty_floor_iterations: a.empty_floor_iterations,
        invalid_design: a.invalid_design,
        max_policy_lag: a.max_policy_lag,
        stage_iterations: None,
        fixed_robot,
        fixed_connections,
    })
}

/// Comma-separated task names, trimmed.
pub fn split_tasks(s: &str) -> Vec<String> {
    s.split(',')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect()
}

fn build_config(a: &TrainArgs) -> Result<TrainConfig> {
    let mut spec = run_spec(&a.run, a.robot.as_ref())?;
    let base = match &a.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("{}: cannot read", path.display()))?;
            let c: TrainConfig = serde_json::from_str(&text)
                .with_context(|| format!("{}: not a training config", path.display()))?;
            // A config file keeps its own tasks unless --tasks names others.
            if a.run.tasks == PRETRAIN_TASKS {
                spec.tasks.clear();
            }
            Some(c)
        }
        None => None,
    };
    let mut config = spec.to_config(base);
    if a.algo == AlgoArg::PrecoSep {
        config.policy.variant = Variant::Separate;
    }
    // The network settings are checked (as the run will check them) here so
    // that the error names where a bad value came from: the flag, or the
    // config file.
    if let Err(TrainError::Policy(PolicyError::InvalidConfig(e))) = config.clone().resolved() {
        let flag = match e.field {
            "layers" => a.run.layers.map(|v| ("--layers", v)),
            "d_model" => a.run.d_model.map(|v| ("--d-model", v)),
            "d_ff" => a.run.d_ff.map(|v| ("--d-ff", v)),
            _ => None,
        };
        match (flag, &a.config) {
            (Some((flag, v)), _) => bail!("{flag} {v}: {e}"),
            (None, Some(path)) => bail!("{}: policy.{e}", path.display()),
            (None, None) => bail!("policy config: {e}"),
        }
    }
    Ok(config)
}

/// The run flags given on the command line (those that change a run's
/// settings), by flag name; `--iterations` is not among them.
fn settings_given(r: &RunFlags) -> Vec<&'static str> {
    [
        ("--tasks", r.tasks != PRETRAIN_TASKS),
        ("--preset", !matches!(r.preset, PresetArg::Small)),
        ("--steps-per-task", r.steps_per_task.is_some()),
        ("--envs-per-task", r.envs_per_task.is_some()),
        ("--shards-per-task", r.shards_per_task.is_some()),
        ("--seed", r.seed.is_some()),
        ("--layers", r.layers.is_some()),
        ("--d-model", r.d_model.is_some()),
        ("--d-ff", r.d_ff.is_some()),
        ("--variant", r.variant.is_some()),
        ("--eval-interval", r.eval_interval.is_some()),
        ("--checkpoint-interval", r.checkpoint_interval.is_some()),
        ("--epochs", r.epochs.is_some()),
        ("--minibatches", r.minibatches.is_some()),
        ("--lr", r.lr.is_some()),
        ("--lr-horizon", r.lr_horizon.is_some()),
        ("--design-ratio", r.design_ratio.is_some()),
        ("--control-ratio", r.control_ratio.is_some()),
        ("--design-weight", r.design_weight.is_some()),
        (
            "--design-weight-iterations",
            r.design_weight_iterations.is_some(),
        ),
        ("--design-entropy-coef", r.design_entropy_coef.is_some()),
        ("--value-clip", r.value_clip.is_some()),
        ("--design-lr-scale", r.design_lr_scale.is_some()),
        (
            "--design-batch-iterations",
            r.design_batch_iterations.is_some(),
        ),
        ("--design-baseline", r.design_baseline.is_some()),
        ("--body-episodes", r.body_episodes.is_some()),
        ("--empty-floor", r.empty_floor.is_some()),
        (
            "--empty-floor-iterations",
            r.empty_floor_iterations.is_some(),
        ),
        ("--invalid-design", r.invalid_design.is_some()),
        ("--max-policy-lag", r.max_policy_lag.is_some()),
    ]
    .into_iter()
    .filter_map(|(flag, given)| given.then_some(flag))
    .collect()
}

/// The settings `preco train` was given besides `--iterations`.
fn train_settings_given(a: &TrainArgs) -> Vec<&'static str> {
    let mut set = settings_given(&a.run);
    set.extend(
        [
            ("--robot", a.robot.is_some()),
            ("--config", a.config.is_some()),
        ]
        .into_iter()
        .filter_map(|(flag, given)| given.then_some(flag)),
    );
    set
}

/// `--resume` continues the saved run in `out` as it was configured: only
/// `--iterations` (a new total), `--out` and the run-time flags may be
/// given; `set` lists the settings given besides.
fn refuse_settings_on_resume(out: &std::path::Path, set: Vec<&str>) -> Result<()> {
    if !set.is_empty() {
        bail!(
            "--resume continues the run saved in {} with its own settings; {} cannot change them (only --iterations can extend the run)",
            out.display(),
            set.join(", ")
        );
    }
    Ok(())
}

fn fmt_score(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.3}")
    } else {
        "-".into()
    }
}

pub fn train(a: TrainArgs) -> Result<ExitCode> {
    if a.print_config {
        return print_settings(new_run_settings(&a)?);
    }
    if a.algo == AlgoArg::Cuco || (a.resume && CucoRun::exists(&a.out)) {
        return train_cuco(a);
    }
    if a.algo == AlgoArg::Ga {
        return ga_cmd::train(&a);
    }
    refuse_cuco_and_ga_flags(&a)?;
    let checkpoint = a.out.join(CHECKPOINT_FILE);
    // A MeCo run resumes as one whatever --algo says (decisions D31).
    if a.algo == AlgoArg::Meco
        || (a.resume && preco_coordinator::meco::is_meco_checkpoint(&checkpoint))
    {
        return meco::train(a);
    }
    refuse_meco_flags(&a)?;
    let device = preco_policy::device(&a.device)?;
    let trainer = if a.resume {
        refuse_settings_on_resume(&a.out, train_settings_given(&a))?;
        if !checkpoint.exists() {
            bail!("{}: no checkpoint to resume from", checkpoint.display());
        }
        Trainer::resume_on(&checkpoint, a.out.clone(), a.run.iterations, &device)?
    } else {
        if checkpoint.exists() {
            bail!(
                "{} already holds a run (checkpoint {}); pass --resume to continue it or choose another --out",
                a.out.display(),
                checkpoint.display()
            );
        }
        Trainer::new_on(build_config(&a)?, a.out.clone(), &device)?
    };
    run_with_progress(trainer, a.quiet)
}

/// PreCo and MeCo runs refuse the flags of CuCo and the GA.
fn refuse_cuco_and_ga_flags(a: &TrainArgs) -> Result<()> {
    if a.stage_iterations.is_some() {
        bail!("--stage-iterations applies to --algo cuco only");
    }
    ga_cmd::refuse_ga_flags(a)
}

/// A PreCo run refuses MeCo's flags.
fn refuse_meco_flags(a: &TrainArgs) -> Result<()> {
    if a.inner_iterations.is_some() || a.meta_lr.is_some() {
        bail!("--inner-iterations and --meta-lr are MeCo (or, --inner-iterations, GA) settings: add --algo meco");
    }
    Ok(())
}

const PRINT_CONFIG_ON_RESUME: &str = "--print-config shows the settings of a new run; --resume continues one with the settings saved in its checkpoint";

/// The settings of the new run the flags describe, as `--print-config`
/// shows them: the algorithm and its resolved configuration, refused as the
/// run itself would refuse them. Nothing is read from or written to `--out`.
fn new_run_settings(a: &TrainArgs) -> Result<serde_json::Value> {
    if a.resume {
        bail!(PRINT_CONFIG_ON_RESUME);
    }
    let algo = a
        .algo
        .to_possible_value()
        .map_or_else(String::new, |v| v.get_name().to_string());
    Ok(match a.algo {
        AlgoArg::Cuco => serde_json::json!({ "algo": algo, "cuco": cuco_config(a)? }),
        AlgoArg::Ga => serde_json::json!({ "algo": algo, "ga": ga_cmd::new_run_config(a)? }),
        AlgoArg::Meco => {
            refuse_cuco_and_ga_flags(a)?;
            let (config, settings) = meco::new_run_config(a)?;
            serde_json::json!({ "algo": algo, "train": config.resolved()?, "meco": settings })
        }
        AlgoArg::Preco | AlgoArg::PrecoSep => {
            refuse_cuco_and_ga_flags(a)?;
            refuse_meco_flags(a)?;
            serde_json::json!({ "algo": algo, "train": build_config(a)?.resolved()? })
        }
    })
}

fn print_settings(settings: serde_json::Value) -> Result<ExitCode> {
    println!("{}", serde_json::to_string_pretty(&settings)?);
    Ok(ExitCode::SUCCESS)
}

/// Runs `trainer` to its planned end, with a progress bar unless `quiet`
/// and a log line per evaluation.
fn run_with_progress(mut trainer: Trainer, quiet: bool) -> Result<ExitCode> {
    let c = trainer.config().clone();
    let out = trainer.out_dir().to_path_buf();
    tracing::info!(
        tasks = %c.tasks.join(","),
        iterations = c.iterations,
        steps_per_task = c.steps_per_task,
        params = trainer.policy().n_params(),
        out = %out.display(),
        "training"
    );
    let bar = progress_bar(quiet, c.iterations as u64, trainer.iteration() as u64, "it");
    let mut last_eval = f64::NAN;
    trainer.run(|r| {
        if let Some(e) = r.eval_score {
            last_eval = e;
            tracing::info!(
                iteration = r.iteration,
                timesteps = r.timesteps,
                eval = %fmt_score(e),
                train = %fmt_score(r.train_score),
                design = ?r.eval_design,
                "evaluation"
            );
        }
        bar.set_position(r.iteration as u64 + 1);
        bar.set_message(format!(
            "steps {}  eval {}  train {}  lr {}  {:.0} steps/s",
            r.timesteps,
            fmt_score(last_eval),
            fmt_score(r.train_score),
            fmt_lr(r.update.lr),
            (c.steps_per_task * c.tasks.len()) as f64
                / (r.rollout_seconds + r.update_seconds).max(1e-9)
        ));
    })?;
    bar.finish();
    println!(
        "done: {} iterations, last evaluation {}; outputs in {} (metrics.csv, TensorBoard events, best_design.json/png, policy.safetensors, {CHECKPOINT_FILE})",
        trainer.iteration(),
        fmt_score(last_eval),
        out.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// A progress bar of `len` units (`it`, `robots`, ...) at `pos`, hidden
/// when `quiet`.
pub(crate) fn progress_bar(quiet: bool, len: u64, pos: u64, unit: &str) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(len);
    let template = format!("{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {unit}  {{msg}}");
    b.set_style(
        ProgressStyle::with_template(&template)
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    b.set_position(pos);
    b
}

/// `preco finetune` options: the run flags give the budget (preset,
/// iterations, steps, PPO settings); the network and design space are the
/// source's (decisions D21).
#[derive(Args, Debug)]
pub struct FinetuneArgs {
    /// The pre-trained run: its directory or its checkpoint file
    /// (`checkpoint.safetensors`, which holds the observation statistics
    /// fine-tuning starts from).
    #[arg(long)]
    from: PathBuf,
    /// Comma-separated target task(s), usually one unseen task.
    #[arg(long)]
    task: String,
    #[command(flatten)]
    run: RunFlags,
    /// Run directory (default: runs/finetune-TASK).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue the fine-tune run in `--out` from its checkpoint.
    #[arg(long)]
    resume: bool,
    /// Print the settings a new fine-tune run with these flags would have
    /// (resolved, as JSON) and stop; nothing is written.
    #[arg(long)]
    print_config: bool,
    /// No progress bar (log lines only).
    #[arg(long)]
    quiet: bool,
    /// Where the network runs: cpu, or cuda / cuda:N (built with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: String,
}

/// Fine-tuning iterations when `--iterations` is not given: the paper's
/// protocol (PreCo-FT, 300 iterations).
pub const FINETUNE_ITERATIONS: usize = 300;

/// The checkpoint a `--from` path names: the file itself, or a run
/// directory's checkpoint.
pub fn source_checkpoint(from: &std::path::Path) -> Result<PathBuf> {
    let path = if from.is_dir() {
        from.join(CHECKPOINT_FILE)
    } else {
        from.to_path_buf()
    };
    if !path.exists() {
        bail!("--from {}: no such checkpoint", path.display());
    }
    Ok(path)
}

/// The spec of a fine-tune run: the run flags on `task`, the paper's 300
/// iterations unless given. Flags that would change the network are
/// refused: it is the source's.
fn finetune_spec(a: &FinetuneArgs) -> Result<RunSpec> {
    let r = &a.run;
    if r.tasks != PRETRAIN_TASKS {
        bail!("preco finetune takes its target tasks from --task, not --tasks");
    }
    let network: Vec<&str> = [
        ("--layers", r.layers.is_some()),
        ("--d-model", r.d_model.is_some()),
        ("--d-ff", r.d_ff.is_some()),
        ("--variant", r.variant.is_some()),
    ]
    .into_iter()
    .filter_map(|(flag, given)| given.then_some(flag))
    .collect();
    if !network.is_empty() {
        bail!(
            "{}: a fine-tune run keeps the network of --from {}",
            network.join(", "),
            a.from.display()
        );
    }
    let mut spec = run_spec(r, None)?;
    spec.tasks = split_tasks(&a.task);
    if spec.tasks.is_empty() {
        bail!("--task {:?}: no task named", a.task);
    }
    spec.iterations = Some(r.iterations.unwrap_or(FINETUNE_ITERATIONS));
    Ok(spec)
}

/// A fine-tune run's spec and the pre-trained policy it starts from.
fn finetune_source(a: &FinetuneArgs) -> Result<(RunSpec, TrainedPolicy)> {
    let spec = finetune_spec(a)?;
    let from = source_checkpoint(&a.from)?;
    let source =
        TrainedPolicy::load(&from).with_context(|| format!("--from {}", from.display()))?;
    tracing::info!(
        from = %from.display(),
        trained_on = %source.config.tasks.join(","),
        iteration = source.iteration,
        "fine-tuning"
    );
    Ok((spec, source))
}

pub fn finetune(a: FinetuneArgs) -> Result<ExitCode> {
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/finetune-{}", a.task.replace(',', "+"))));
    if a.print_config {
        if a.resume {
            bail!(PRINT_CONFIG_ON_RESUME);
        }
        let (spec, source) = finetune_source(&a)?;
        let config = preco_coordinator::finetune_config(spec.to_config(None), &source)?;
        return print_settings(serde_json::json!({ "algo": "finetune", "train": config }));
    }
    let checkpoint = out.join(CHECKPOINT_FILE);
    let device = preco_policy::device(&a.device)?;
    let trainer = if a.resume {
        refuse_settings_on_resume(&out, settings_given(&a.run))?;
        if !checkpoint.exists() {
            bail!("{}: no checkpoint to resume from", checkpoint.display());
        }
        Trainer::resume_on(&checkpoint, out, a.run.iterations, &device)?
    } else {
        if checkpoint.exists() {
            bail!(
                "{} already holds a run (checkpoint {}); pass --resume to continue it or choose another --out",
                out.display(),
                checkpoint.display()
            );
        }
        let (spec, source) = finetune_source(&a)?;
        Trainer::finetune_on(spec.to_config(None), out, &source, &device)?
    };
    run_with_progress(trainer, a.quiet)
}

/// The CuCo run the flags describe.
fn cuco_config(a: &TrainArgs) -> Result<CucoConfig> {
    let mut spec = run_spec(&a.run, a.robot.as_ref())?;
    match spec.cuco_refuses() {
        None => {}
        Some("variant") => bail!(
            "--variant does not apply to --algo cuco (its network is the NCA and a controller)"
        ),
        Some("empty_floor" | "empty_floor_iterations") => bail!(
            "--empty-floor does not apply to --algo cuco (its NCA grows each body from a seed under its own gate, decisions D30, D60)"
        ),
        Some(_) => bail!(
            "--design-weight, --design-weight-iterations, --design-entropy-coef, --design-lr-scale, \
             --design-batch-iterations and --design-baseline do not apply to --algo cuco (its loss and optimiser \
             are the reference's, decisions D33, D38, D43, D46, D47)"
        ),
    }
    spec.stage_iterations = a.stage_iterations.clone();
    CucoConfig::from_spec(build_config(a)?, &spec, a.config.is_some()).context("--algo cuco")
}

/// `preco train --algo cuco`: the CuCo baseline (decisions D30).
fn train_cuco(a: TrainArgs) -> Result<ExitCode> {
    let device = preco_policy::device(&a.device)?;
    let mut run = if a.resume {
        refuse_settings_on_resume(&a.out, train_settings_given(&a))?;
        if a.stage_iterations.is_some() || a.run.iterations.is_some() {
            bail!(
                "--resume continues the cuco run in {} with its planned stages; --iterations and --stage-iterations cannot change them",
                a.out.display()
            );
        }
        if !CucoRun::exists(&a.out) {
            bail!(
                "{}: no cuco run to resume ({CUCO_FILE} is missing)",
                a.out.display()
            );
        }
        CucoRun::resume_on(a.out.clone(), &device)?
    } else {
        if CucoRun::exists(&a.out) || a.out.join(CHECKPOINT_FILE).exists() {
            bail!(
                "{} already holds a run; pass --resume to continue it or choose another --out",
                a.out.display()
            );
        }
        CucoRun::new_on(cuco_config(&a)?, a.out.clone(), &device)?
    };
    let c = run.config().clone();
    tracing::info!(
        tasks = %c.train.tasks.join(","),
        stages = ?c.stages,
        stage_iterations = ?c.stage_iterations,
        steps_per_task = c.train.steps_per_task,
        out = %a.out.display(),
        "training cuco"
    );
    let bar = progress_bar(
        a.quiet,
        c.train.iterations as u64,
        run.iteration() as u64,
        "it",
    );
    let mut last_eval = f64::NAN;
    run.run(|r| {
        if let Some(e) = r.report.eval_score {
            last_eval = e;
            tracing::info!(
                stage = r.stage,
                iteration = r.iteration,
                timesteps = r.timesteps,
                eval = %fmt_score(e),
                train = %fmt_score(r.report.train_score),
                design = ?r.report.eval_design,
                "evaluation"
            );
        }
        bar.set_position(r.iteration as u64 + 1);
        bar.set_message(format!(
            "stage {}x{}  steps {}  eval {}  train {}  lr {}",
            r.size,
            r.size,
            r.timesteps,
            fmt_score(last_eval),
            fmt_score(r.report.train_score),
            fmt_lr(r.report.update.lr),
        ));
    })?;
    bar.finish();
    println!(
        "done: {} iterations over stages {:?}, last evaluation {}; outputs in {} (metrics.csv, best_design.json, policy.safetensors, {CHECKPOINT_FILE}; each stage in stage-NxN/)",
        run.iteration(),
        c.stages,
        fmt_score(last_eval),
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// `preco eval` options.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Checkpoint of a training run, or a GA run's `policy.safetensors`
    /// (its best robot, on the task it was evolved on).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Comma-separated tasks (trained or unseen).
    #[arg(long)]
    task: String,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

pub fn eval(a: EvalArgs) -> Result<ExitCode> {
    let trained = EvaluatedPolicy::load(&a.checkpoint)?;
    let mut out = Vec::new();
    for name in a.task.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let task = TaskId::from_name(name)?;
        let (r, source) = trained.evaluate(task)?;
        let source = match source {
            StatsSource::Own => "own".to_string(),
            StatsSource::Pooled(from) => {
                format!("zero-shot (statistics pooled from {})", from.join(", "))
            }
        };
        if !a.json {
            println!(
                "{}: return {:.4} in {} steps ({source}){}",
                r.task,
                r.total_return,
                r.steps,
                if r.design_success {
                    ""
                } else {
                    "; the design is invalid"
                }
            );
            for row in r.design.to_codes() {
                println!(
                    "    {}",
                    row.iter()
                        .map(|m| m.to_string())
                        .collect::<Vec<_>>()
                        .join(" ")
                );
            }
        }
        out.push(serde_json::json!({
            "task": r.task, "return": r.total_return, "steps": r.steps,
            "design_success": r.design_success, "body": r.design.to_codes(), "statistics": source,
        }));
    }
    if a.json {
        println!(
            "{}",
            serde_json::json!({ "iteration": trained.iteration(), "results": out })
        );
    }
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

    /// The config `preco train --tasks Walker-v0 --robot FILE` builds, FILE
    /// holding `robot`.
    fn config_with_robot(name: &str, robot: &str) -> Result<TrainConfig> {
        let dir = std::env::temp_dir().join(format!("preco-train-cmd-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(name);
        std::fs::write(&path, robot).unwrap();
        let cmd = Cmd::parse_from([
            "train",
            "--tasks",
            "Walker-v0",
            "--robot",
            path.to_str().unwrap(),
        ]);
        let config = build_config(&cmd.train);
        std::fs::remove_file(&path).unwrap();
        config
    }

    #[test]
    fn a_robot_file_is_trained_with_its_connections() {
        // Full connectivity of this body but for the link (0, 1).
        let robot = r#"{"body": [[3, 3, 3], [3, 1, 3], [3, 0, 3]],
            "connections": [[1, 2], [0, 3], [1, 4], [2, 5], [3, 4], [4, 5], [3, 6], [5, 8]]}"#;
        let pairs = vec![
            (1, 2),
            (0, 3),
            (1, 4),
            (2, 5),
            (3, 4),
            (4, 5),
            (3, 6),
            (5, 8),
        ];
        let c = config_with_robot("connected.json", robot).unwrap();
        assert_eq!(
            c.fixed_robot,
            Some(vec![vec![3, 3, 3], vec![3, 1, 3], vec![3, 0, 3]])
        );
        assert_eq!(c.fixed_connections, Some(pairs.clone()));
        let mut cut = c.clone();
        let c = c.resolved().unwrap();
        let w = c.worker_config(TaskId::Walker);
        assert_eq!(w.fixed_connections, Some(pairs));
        // A config whose connections do not hold the body together is refused.
        cut.fixed_connections = Some(vec![(0, 1)]);
        let e = cut.resolved().unwrap_err().to_string();
        assert!(e.contains("fixed_connections"), "{e}");
        // Without connections: full connectivity, as before.
        let c = config_with_robot("plain.json", r#"{"body": [[3, 3], [3, 1]]}"#).unwrap();
        assert_eq!(c.fixed_connections, None);
    }

    #[test]
    fn algo_preco_sep_is_the_separate_variant_and_cuco_flags_parse() {
        let cmd = Cmd::parse_from(["train", "--algo", "preco-sep"]);
        assert_eq!(cmd.train.algo, AlgoArg::PrecoSep);
        assert_eq!(
            build_config(&cmd.train).unwrap().policy.variant,
            Variant::Separate
        );
        let cmd = Cmd::parse_from(["train", "--algo", "cuco", "--stage-iterations", "3,4"]);
        assert_eq!(cmd.train.algo, AlgoArg::Cuco);
        assert_eq!(cmd.train.stage_iterations, Some(vec![3, 4]));
        let cmd = Cmd::parse_from(["train"]);
        assert_eq!(cmd.train.algo, AlgoArg::Preco);
        assert_eq!(
            build_config(&cmd.train).unwrap().policy.variant,
            Variant::Shared
        );
    }

    #[test]
    fn a_malformed_robot_file_names_the_file_and_the_field() {
        for (name, robot, field) in [
            (
                "not_adjacent.json",
                r#"{"body": [[3, 3], [3, 1]], "connections": [[0, 3]]}"#,
                "field connections:",
            ),
            (
                "not_pairs.json",
                r#"{"body": [[3, 3], [3, 1]], "connections": [[0, 1, 2]]}"#,
                "field connections[0]:",
            ),
            ("bad_body.json", r#"{"body": [[3, 7]]}"#, "field body:"),
        ] {
            let e = format!("{:#}", config_with_robot(name, robot).unwrap_err());
            assert!(e.contains(name) && e.contains(field), "{name}: {e}");
        }
    }
}
