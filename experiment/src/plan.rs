//! The plan of an experiment: its steps, in order, each with its directory
//! and command line (decisions D32).

use crate::budget::BudgetSpec;
use crate::paper::{
    EXTENDED_PRETRAIN_TASKS, EXTENDED_TARGET, PRETRAIN_TASKS, TABLE3_TASKS, TARGETS,
};
use crate::{ExperimentError, Result};
use std::path::{Path, PathBuf};

/// Which table(s) an experiment runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Table {
    /// Table 1: fine-tuning against scratch and the baselines on the targets.
    One,
    /// Table 3: PreCo-Scratch against PreCo-Sep-Scratch on 10 tasks.
    Three,
    /// Zero-shot on the targets against the random baseline.
    ZeroShot,
}

impl Table {
    /// `1`, `3`, `zero-shot` or `all`.
    pub fn parse(s: &str) -> Result<Vec<Table>> {
        match s {
            "1" => Ok(vec![Table::One]),
            "3" => Ok(vec![Table::Three]),
            "zero-shot" => Ok(vec![Table::ZeroShot]),
            "all" => Ok(vec![Table::ZeroShot, Table::One, Table::Three]),
            _ => Err(ExperimentError::Option {
                option: "--table",
                value: s.into(),
                message: "expected 1, 3, zero-shot or all".into(),
            }),
        }
    }

    /// Its heading.
    pub fn title(self) -> &'static str {
        match self {
            Table::One => "Table 1",
            Table::Three => "Table 3",
            Table::ZeroShot => "Zero-shot",
        }
    }
}

/// A method of `--methods`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Method {
    /// PreCo: pre-training, zero-shot, fine-tuning.
    Preco,
    /// PreCo-Sep (`--variant separate`): the same, and Table 3's
    /// PreCo-Sep-Scratch.
    PrecoSep,
    /// MeCo (`--algo meco`) pre-training, then fine-tuning.
    Meco,
    /// CuCo (`--algo cuco`) pre-training, then fine-tuning.
    Cuco,
    /// GA (`--algo ga`) on each target from scratch.
    Ga,
    /// PreCo-Scratch on each target (and Table 3's tasks).
    Scratch,
}

impl Method {
    /// All methods, in `--methods` order.
    pub const ALL: [Method; 6] = [
        Method::Preco,
        Method::PrecoSep,
        Method::Meco,
        Method::Cuco,
        Method::Ga,
        Method::Scratch,
    ];

    /// Its `--methods` name (also its directory).
    pub fn name(self) -> &'static str {
        match self {
            Method::Preco => "preco",
            Method::PrecoSep => "preco-sep",
            Method::Meco => "meco",
            Method::Cuco => "cuco",
            Method::Ga => "ga",
            Method::Scratch => "scratch",
        }
    }

    /// A comma-separated list.
    pub fn parse_list(s: &str) -> Result<Vec<Method>> {
        let mut out = Vec::new();
        for name in s.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let m = Method::ALL
                .into_iter()
                .find(|m| m.name() == name)
                .ok_or_else(|| ExperimentError::Option {
                    option: "--methods",
                    value: name.into(),
                    message: "expected preco, preco-sep, meco, cuco, ga or scratch".into(),
                })?;
            if !out.contains(&m) {
                out.push(m);
            }
        }
        if out.is_empty() {
            return Err(ExperimentError::Option {
                option: "--methods",
                value: s.into(),
                message: "no method named".into(),
            });
        }
        out.sort();
        Ok(out)
    }

    /// The `preco train --algo` value a baseline needs (detected in the
    /// binary before running; D32).
    pub fn algo(self) -> Option<&'static str> {
        match self {
            Method::Meco => Some("meco"),
            Method::Cuco => Some("cuco"),
            Method::Ga => Some("ga"),
            _ => None,
        }
    }

    /// Its Table 1 column (methods that fine-tune: the FT column).
    pub fn table1_column(self) -> &'static str {
        match self {
            Method::Preco => "PreCo-FT",
            Method::PrecoSep => "PreCo-Sep-FT",
            Method::Meco => "MeCo-FT",
            Method::Cuco => "CuCo-FT",
            Method::Ga => "GA",
            Method::Scratch => "PreCo-Scratch",
        }
    }
}

/// MeCo's inner PPO iterations per task and outer step (the paper's 20).
pub const MECO_INNER_ITERATIONS: usize = 20;
/// Environment steps of one GA PPO update (4 environments × 128 steps).
pub const GA_STEPS_PER_UPDATE: usize = 512;
/// GA population (the PreCo paper's).
pub const GA_POPULATION: usize = 12;
/// GA PPO updates per robot at most (the GA's default, 100).
pub const GA_MAX_UPDATES: usize = 100;

/// The GA's (population, robots, updates per robot) for `env_steps`
/// environment steps: at least two populations' worth of robots, each
/// with at most 100 updates, and at least 3 robots (the GA's smallest
/// population that breeds children, D29).
pub fn ga_budget(env_steps: usize) -> (usize, usize, usize) {
    let total = (env_steps / GA_STEPS_PER_UPDATE).max(1);
    let updates = (total / (2 * GA_POPULATION)).clamp(1, GA_MAX_UPDATES);
    let robots = (total / updates).max(3);
    (GA_POPULATION.min(robots), robots, updates)
}

/// What a step runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepKind {
    /// `preco train`: pre-training or from scratch.
    Train,
    /// `preco finetune --from PRETRAIN`.
    Finetune,
    /// `preco eval --json` of a pre-trained checkpoint; its stdout is the
    /// step's `eval.json`.
    ZeroShot,
    /// The random-design, random-action baseline, in process.
    Random,
}

/// One argument of a step's command line: literal, or a path under the
/// experiment's output directory.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Arg {
    /// As is.
    Lit(String),
    /// `OUT/<this>`.
    Out(PathBuf),
}

/// One step of a plan.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    /// `seedS/<method>/<task-or-pretrain>`, also its directory under OUT.
    pub id: String,
    /// What it runs.
    pub kind: StepKind,
    /// The seed.
    pub seed: u64,
    /// Its method directory (`preco`, `scratch`, `random`, ...).
    pub method: String,
    /// The task it is scored on, or `pretrain`.
    pub task: String,
    /// Tasks it trains on.
    pub tasks: Vec<String>,
    /// Iterations in the method's own count (MeCo: outer steps, GA:
    /// robots; 0 for evaluations).
    pub iterations: usize,
    /// Environment steps it trains for (0 for evaluations).
    pub env_steps: usize,
    /// Where it is reported: (table, column), e.g. (One, "PreCo-FT").
    pub columns: Vec<(Table, String)>,
    /// `preco train --algo` value it needs.
    pub algo: Option<&'static str>,
    /// A new run's arguments (after the executable).
    pub args: Vec<Arg>,
    /// An interrupted run's arguments (`--resume`).
    pub resume_args: Vec<Arg>,
    /// Episodes (the random baseline).
    pub episodes: usize,
}

impl Step {
    /// Its directory.
    pub fn dir(&self, out: &Path) -> PathBuf {
        out.join(&self.id)
    }

    /// Arguments with paths under `out`.
    pub fn render(args: &[Arg], out: &Path) -> Vec<String> {
        args.iter()
            .map(|a| match a {
                Arg::Lit(s) => s.clone(),
                Arg::Out(p) => out.join(p).display().to_string(),
            })
            .collect()
    }

    /// The command line as `done.json` records it: `preco ARGS` with OUT
    /// for the output directory, so that a resumed experiment compares equal
    /// whatever path it was given.
    pub fn signature(&self) -> String {
        match self.kind {
            StepKind::Random => format!(
                "random-baseline --task {} --seed {} --episodes {}",
                self.task, self.seed, self.episodes
            ),
            _ => format!(
                "preco {}",
                Step::render(&self.args, Path::new("OUT")).join(" ")
            ),
        }
    }
}

/// What to plan.
#[derive(Clone, Debug)]
pub struct PlanOptions {
    /// Tables.
    pub tables: Vec<Table>,
    /// Budget.
    pub budget: BudgetSpec,
    /// Seeds.
    pub seeds: Vec<u64>,
    /// Methods.
    pub methods: Vec<Method>,
    /// Appendix G.2: Pusher-v0 and Carrier-v0 join pre-training, Thrower-v0
    /// the targets.
    pub extended: bool,
    /// Only these targets (and Table 3 tasks); tests.
    pub targets: Option<Vec<String>>,
}

impl PlanOptions {
    /// The pre-training tasks.
    pub fn pretrain_tasks(&self) -> Vec<String> {
        let mut t: Vec<String> = PRETRAIN_TASKS.iter().map(|s| s.to_string()).collect();
        if self.extended {
            t.extend(EXTENDED_PRETRAIN_TASKS.iter().map(|s| s.to_string()));
        }
        t
    }

    fn keep(&self, task: &str) -> bool {
        self.targets
            .as_ref()
            .is_none_or(|ts| ts.iter().any(|t| t == task))
    }

    /// The targets (Table 1, zero-shot).
    pub fn targets(&self) -> Vec<String> {
        let mut t: Vec<String> = TARGETS.iter().map(|s| s.to_string()).collect();
        if self.extended {
            t.push(EXTENDED_TARGET.into());
        }
        t.retain(|x| self.keep(x));
        t
    }

    /// Table 3's tasks.
    pub fn table3_tasks(&self) -> Vec<String> {
        TABLE3_TASKS
            .iter()
            .map(|s| s.to_string())
            .filter(|x| self.keep(x))
            .collect()
    }
}

/// A `--seeds` list: comma-separated integers.
pub fn parse_seeds(s: &str) -> Result<Vec<u64>> {
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let v = part.parse::<u64>().map_err(|e| ExperimentError::Option {
            option: "--seeds",
            value: part.into(),
            message: e.to_string(),
        })?;
        if !out.contains(&v) {
            out.push(v);
        }
    }
    if out.is_empty() {
        return Err(ExperimentError::Option {
            option: "--seeds",
            value: s.into(),
            message: "no seed given".into(),
        });
    }
    Ok(out)
}

/// The plan: steps in order (per seed: pre-training, zero-shot, random
/// baseline, fine-tuning, from scratch, GA, Table 3).
#[derive(Clone, Debug)]
pub struct Plan {
    /// What was planned.
    pub options: PlanOptions,
    /// The steps.
    pub steps: Vec<Step>,
}

fn lit<I: IntoIterator<Item = S>, S: ToString>(items: I) -> Vec<Arg> {
    items.into_iter().map(|s| Arg::Lit(s.to_string())).collect()
}

impl Plan {
    /// Plans `options`.
    pub fn new(options: PlanOptions) -> Plan {
        let mut plan = Plan {
            options: options.clone(),
            steps: Vec::new(),
        };
        let o = &options;
        let b = &o.budget;
        let has = |m: Method| o.methods.contains(&m);
        let t1 = o.tables.contains(&Table::One);
        let t3 = o.tables.contains(&Table::Three);
        let zs = o.tables.contains(&Table::ZeroShot);
        let pretrain = o.pretrain_tasks().join(",");
        for &seed in &o.seeds {
            // Pre-training: the FT methods of Table 1, and the zero-shot
            // policies (PreCo, PreCo-Sep).
            for m in [Method::Preco, Method::PrecoSep, Method::Meco, Method::Cuco] {
                let zero_shot = zs && matches!(m, Method::Preco | Method::PrecoSep);
                if !has(m) || !(t1 || zero_shot) {
                    continue;
                }
                let mut extra = Vec::new();
                if m == Method::PrecoSep {
                    extra.extend(lit(["--variant", "separate"]));
                }
                plan.push_train(
                    seed,
                    m.name(),
                    "pretrain",
                    &pretrain,
                    b.pretrain_iterations,
                    m.algo(),
                    extra,
                    vec![],
                );
            }
            if zs {
                for m in [Method::Preco, Method::PrecoSep] {
                    if !has(m) {
                        continue;
                    }
                    let column = match m {
                        Method::Preco => "PreCo zero-shot",
                        _ => "PreCo-Sep zero-shot",
                    };
                    for t in o.targets() {
                        let id = format!("seed{seed}/{}/zeroshot-{t}", m.name());
                        let ckpt = PathBuf::from(format!(
                            "seed{seed}/{}/pretrain/checkpoint.safetensors",
                            m.name()
                        ));
                        let mut args = lit(["eval", "--checkpoint"]);
                        args.push(Arg::Out(ckpt));
                        args.extend(lit(["--task", &t, "--json"]));
                        plan.push(Step {
                            id,
                            kind: StepKind::ZeroShot,
                            seed,
                            method: m.name().into(),
                            task: t.clone(),
                            tasks: vec![t.clone()],
                            iterations: 0,
                            env_steps: 0,
                            columns: vec![(Table::ZeroShot, column.into())],
                            algo: None,
                            resume_args: args.clone(),
                            args,
                            episodes: 0,
                        });
                    }
                }
                for t in o.targets() {
                    plan.push(Step {
                        id: format!("seed{seed}/random/{t}"),
                        kind: StepKind::Random,
                        seed,
                        method: "random".into(),
                        task: t.clone(),
                        tasks: vec![t.clone()],
                        iterations: 0,
                        env_steps: 0,
                        columns: vec![(Table::ZeroShot, "Random".into())],
                        algo: None,
                        args: vec![],
                        resume_args: vec![],
                        episodes: b.random_episodes,
                    });
                }
            }
            if t1 {
                for m in [Method::Preco, Method::PrecoSep, Method::Meco, Method::Cuco] {
                    if !has(m) {
                        continue;
                    }
                    for t in o.targets() {
                        plan.push_finetune(seed, m, &t);
                    }
                }
                if has(Method::Scratch) {
                    for t in o.targets() {
                        let cols = vec![(Table::One, "PreCo-Scratch".to_string())];
                        plan.push_train(
                            seed,
                            "scratch",
                            &t,
                            &t,
                            b.finetune_iterations,
                            None,
                            vec![],
                            cols,
                        );
                    }
                    if let Some(n) = b.scratch_long_iterations {
                        for t in o.targets() {
                            let cols = vec![(Table::One, format!("PreCo-Scratch ({n} it)"))];
                            plan.push_train(seed, "scratch-long", &t, &t, n, None, vec![], cols);
                        }
                    }
                }
                if has(Method::Ga) {
                    for t in o.targets() {
                        let cols = vec![(Table::One, "GA".to_string())];
                        plan.push_train(
                            seed,
                            "ga",
                            &t,
                            &t,
                            b.scratch_long_iterations.unwrap_or(b.finetune_iterations),
                            Some("ga"),
                            vec![],
                            cols,
                        );
                    }
                }
            }
            if t3 {
                let n = b.table3_iterations;
                // The same directory as Table 1's run when the iterations
                // agree (one run serves both tables).
                let (scratch, sep) = if n == b.finetune_iterations {
                    ("scratch", "sep-scratch")
                } else if Some(n) == b.scratch_long_iterations {
                    ("scratch-long", "sep-scratch-long")
                } else {
                    ("scratch-table3", "sep-scratch-table3")
                };
                for t in o.table3_tasks() {
                    if has(Method::Scratch) {
                        let cols = vec![(Table::Three, "PreCo-Scratch".to_string())];
                        plan.push_train(seed, scratch, &t, &t, n, None, vec![], cols);
                    }
                    if has(Method::PrecoSep) {
                        let cols = vec![(Table::Three, "PreCo-Sep-Scratch".to_string())];
                        plan.push_train(
                            seed,
                            sep,
                            &t,
                            &t,
                            n,
                            None,
                            lit(["--variant", "separate"]),
                            cols,
                        );
                    }
                }
            }
        }
        plan
    }

    /// Adds `step`, or merges its columns into an identical step already
    /// planned in the same directory.
    fn push(&mut self, step: Step) {
        if let Some(s) = self.steps.iter_mut().find(|s| s.id == step.id) {
            debug_assert_eq!(s.args, step.args, "two different steps in {}", s.id);
            for c in step.columns {
                if !s.columns.contains(&c) {
                    s.columns.push(c);
                }
            }
            return;
        }
        self.steps.push(step);
    }

    fn budget_args(
        &self,
        seed: u64,
        iterations: usize,
        network: bool,
        every_iteration: bool,
    ) -> Vec<Arg> {
        let b = &self.options.budget;
        let (eval, ckpt) = if every_iteration {
            (1, 1)
        } else {
            (b.eval_interval, b.checkpoint_interval)
        };
        let mut a = lit(["--preset", b.preset]);
        if network {
            a.extend(lit([
                "--layers".to_string(),
                b.layers.to_string(),
                "--d-model".into(),
                b.d_model.to_string(),
                "--d-ff".into(),
                b.d_ff.to_string(),
            ]));
        }
        a.extend(lit([
            "--steps-per-task".to_string(),
            b.steps_per_task.to_string(),
            "--envs-per-task".into(),
            b.envs_per_task.to_string(),
            "--iterations".into(),
            iterations.to_string(),
            "--eval-interval".into(),
            eval.to_string(),
            "--checkpoint-interval".into(),
            ckpt.to_string(),
            "--seed".into(),
            seed.to_string(),
            "--quiet".into(),
        ]));
        a
    }

    /// A `preco train` step; `iterations` is the budget in PreCo
    /// iterations, which the baselines translate into their own counters
    /// at equal environment steps (decisions D32).
    #[allow(clippy::too_many_arguments)]
    fn push_train(
        &mut self,
        seed: u64,
        method: &str,
        task: &str,
        tasks: &str,
        iterations: usize,
        algo: Option<&'static str>,
        extra: Vec<Arg>,
        columns: Vec<(Table, String)>,
    ) {
        let b = self.options.budget.clone();
        let id = format!("seed{seed}/{method}/{task}");
        let n_tasks = tasks.split(',').count();
        let out = [Arg::Lit("--out".into()), Arg::Out(PathBuf::from(&id))];
        let mut args = lit(["train"]);
        let mut resume_args = lit(["train"]);
        if let Some(a) = algo {
            args.extend(lit(["--algo", a]));
            resume_args.extend(lit(["--algo", a]));
        }
        args.extend(extra);
        args.extend(lit(["--tasks", tasks]));
        resume_args.extend(out.clone());
        let (counted, env_steps) = match algo {
            // MeCo (D31): --iterations counts outer steps of I inner
            // iterations on each of the K tasks; as many outer steps as
            // give PreCo's environment steps (I·K·T per outer step).
            Some("meco") => {
                let inner = iterations.clamp(1, MECO_INNER_ITERATIONS);
                let outer = iterations.div_ceil(inner);
                args.extend(lit(["--inner-iterations".to_string(), inner.to_string()]));
                args.extend(self.budget_args(seed, outer, true, true));
                resume_args.extend(lit([
                    "--resume".to_string(),
                    "--iterations".into(),
                    outer.to_string(),
                    "--quiet".into(),
                ]));
                (outer, outer * inner * b.steps_per_task * n_tasks)
            }
            // CuCo (D30): --iterations split over its stages; its own
            // controller (1 layer, d 64) unless the budget's is smaller;
            // a resumed CuCo run takes no --iterations.
            Some("cuco") => {
                args.extend(self.budget_args(seed, iterations, b.d_model < 64, false));
                resume_args.extend(lit(["--resume", "--quiet"]));
                (iterations, b.env_steps(iterations, n_tasks))
            }
            // GA (D29): robots of U PPO updates of 512 steps each; as many
            // robots as give the same environment steps.
            Some("ga") => {
                let (population, robots, updates) = ga_budget(b.env_steps(iterations, 1));
                args.extend(lit([
                    "--population".to_string(),
                    population.to_string(),
                    "--max-evaluations".into(),
                    robots.to_string(),
                    "--inner-iterations".into(),
                    updates.to_string(),
                    "--seed".into(),
                    seed.to_string(),
                    "--quiet".into(),
                ]));
                resume_args.extend(lit(["--resume", "--quiet"]));
                (robots, robots * updates * GA_STEPS_PER_UPDATE)
            }
            _ => {
                args.extend(self.budget_args(seed, iterations, true, false));
                resume_args.extend(lit([
                    "--resume".to_string(),
                    "--iterations".into(),
                    iterations.to_string(),
                    "--quiet".into(),
                ]));
                (iterations, b.env_steps(iterations, n_tasks))
            }
        };
        args.extend(out);
        self.push(Step {
            id,
            kind: StepKind::Train,
            seed,
            method: method.into(),
            task: task.into(),
            tasks: tasks.split(',').map(String::from).collect(),
            iterations: counted,
            env_steps,
            columns,
            algo,
            args,
            resume_args,
            episodes: 0,
        });
    }

    fn push_finetune(&mut self, seed: u64, m: Method, task: &str) {
        let iterations = self.options.budget.finetune_iterations;
        let id = format!("seed{seed}/{}/{task}", m.name());
        let from = Arg::Out(PathBuf::from(format!("seed{seed}/{}/pretrain", m.name())));
        let head = |resume: bool| {
            let mut a = lit(["finetune", "--from"]);
            a.push(from.clone());
            a.extend(lit(["--task", task, "--out"]));
            a.push(Arg::Out(PathBuf::from(&id)));
            if resume {
                a.extend(lit([
                    "--resume".to_string(),
                    "--iterations".into(),
                    iterations.to_string(),
                    "--quiet".into(),
                ]));
            }
            a
        };
        let mut args = head(false);
        args.extend(self.budget_args(seed, iterations, false, false));
        let resume_args = head(true);
        self.push(Step {
            id,
            kind: StepKind::Finetune,
            seed,
            method: m.name().into(),
            task: task.into(),
            tasks: vec![task.into()],
            iterations,
            env_steps: self.options.budget.env_steps(iterations, 1),
            columns: vec![(Table::One, m.table1_column().into())],
            algo: m.algo(),
            args,
            resume_args,
            episodes: 0,
        });
    }

    /// The earlier steps step `i` reads from: those whose directory one of
    /// its arguments names (a fine-tune's `--from OUT/seedS/preco/pretrain`,
    /// a zero-shot's checkpoint), other than its own `--out`. A plan lists a
    /// step after everything it needs, so `--jobs` can start a step as soon
    /// as these are done.
    pub fn needs(&self, i: usize) -> Vec<usize> {
        let step = &self.steps[i];
        let own = Path::new(&step.id);
        let paths: Vec<&Path> = step
            .args
            .iter()
            .chain(&step.resume_args)
            .filter_map(|a| match a {
                Arg::Out(p) if !p.starts_with(own) => Some(p.as_path()),
                _ => None,
            })
            .collect();
        (0..i)
            .filter(|&j| {
                let dir = Path::new(&self.steps[j].id);
                paths.iter().any(|p| p.starts_with(dir))
            })
            .collect()
    }

    /// The plan as text: one line per step with its command line (`--dry-run`).
    pub fn describe(&self, out: &Path) -> String {
        let mut s = String::new();
        for (k, step) in self.steps.iter().enumerate() {
            let cmd = match step.kind {
                StepKind::Random => step.signature(),
                _ => format!("preco {}", Step::render(&step.args, out).join(" ")),
            };
            let budget = match step.kind {
                StepKind::Train | StepKind::Finetune => match (step.kind, step.algo) {
                    (StepKind::Train, Some("meco")) => format!(
                        "{} outer steps of {} inner iterations × {} steps on each of {} tasks = {} env steps",
                        step.iterations,
                        step.env_steps / (step.iterations * self.options.budget.steps_per_task * step.tasks.len()).max(1),
                        self.options.budget.steps_per_task,
                        step.tasks.len(),
                        step.env_steps
                    ),
                    (StepKind::Train, Some("ga")) => format!(
                        "{} robots of {} updates × {GA_STEPS_PER_UPDATE} steps = {} env steps",
                        step.iterations,
                        step.env_steps / (step.iterations * GA_STEPS_PER_UPDATE).max(1),
                        step.env_steps
                    ),
                    _ => format!(
                        "{} it × {} steps × {} task(s) = {} env steps",
                        step.iterations,
                        self.options.budget.steps_per_task,
                        step.tasks.len(),
                        step.env_steps
                    ),
                },
                StepKind::ZeroShot => "1 deterministic episode".into(),
                StepKind::Random => format!("{} episodes", step.episodes),
            };
            s.push_str(&format!(
                "[{}/{}] {}  ({budget}{})\n    {cmd}\n",
                k + 1,
                self.steps.len(),
                step.id,
                step.algo
                    .map(|a| format!("; needs preco train --algo {a}"))
                    .unwrap_or_default()
            ));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::budget::Budget;

    fn options(table: &str, budget: Budget, seeds: &[u64]) -> PlanOptions {
        PlanOptions {
            tables: Table::parse(table).unwrap(),
            budget: budget.spec(),
            seeds: seeds.to_vec(),
            methods: Method::ALL.to_vec(),
            extended: false,
            targets: None,
        }
    }

    fn ids(p: &Plan) -> Vec<&str> {
        p.steps.iter().map(|s| s.id.as_str()).collect()
    }

    #[test]
    fn table_one_plans_four_pretrainings_then_ft_scratch_and_ga_on_five_targets_per_seed() {
        let p = Plan::new(options("1", Budget::Reduced, &[1, 2]));
        // Per seed: 4 pre-trainings, 4 × 5 fine-tunings, 5 scratch, 5 GA.
        assert_eq!(p.steps.len(), 2 * (4 + 20 + 5 + 5));
        let ids = ids(&p);
        assert_eq!(
            &ids[..4],
            [
                "seed1/preco/pretrain",
                "seed1/preco-sep/pretrain",
                "seed1/meco/pretrain",
                "seed1/cuco/pretrain"
            ]
        );
        assert!(ids.contains(&"seed2/preco/GapJumper-v0"));
        assert!(ids.contains(&"seed2/ga/Hurdler-v0"));
        let out = Path::new("runs/x");
        let pre = &p.steps[0];
        assert_eq!(
            Step::render(&pre.args, out).join(" "),
            "train --tasks Walker-v0,PlatformJumper-v0,UpStepper-v0,ObstacleTraverser-v0 --preset small --layers 1 --d-model 64 --d-ff 128 --steps-per-task 2048 --envs-per-task 8 --iterations 150 --eval-interval 10 --checkpoint-interval 10 --seed 1 --quiet --out runs/x/seed1/preco/pretrain"
        );
        assert_eq!(
            Step::render(&pre.resume_args, out).join(" "),
            "train --out runs/x/seed1/preco/pretrain --resume --iterations 150 --quiet"
        );
        let sep = &p.steps[1];
        assert!(Step::render(&sep.args, out)
            .join(" ")
            .starts_with("train --variant separate --tasks Walker-v0,"));
        let meco = &p.steps[2];
        assert_eq!(meco.algo, Some("meco"));
        // MeCo at PreCo's environment steps: 8 outer steps of 20 inner
        // iterations on each of the 4 tasks (≥ 150 iterations' steps).
        assert_eq!(
            Step::render(&meco.args, out).join(" "),
            "train --algo meco --tasks Walker-v0,PlatformJumper-v0,UpStepper-v0,ObstacleTraverser-v0 --inner-iterations 20 --preset small --layers 1 --d-model 64 --d-ff 128 --steps-per-task 2048 --envs-per-task 8 --iterations 8 --eval-interval 1 --checkpoint-interval 1 --seed 1 --quiet --out runs/x/seed1/meco/pretrain"
        );
        assert_eq!((meco.iterations, meco.env_steps), (8, 8 * 20 * 2048 * 4));
        let cuco = &p.steps[3];
        assert_eq!(
            Step::render(&cuco.args, out).join(" "),
            "train --algo cuco --tasks Walker-v0,PlatformJumper-v0,UpStepper-v0,ObstacleTraverser-v0 --preset small --steps-per-task 2048 --envs-per-task 8 --iterations 150 --eval-interval 10 --checkpoint-interval 10 --seed 1 --quiet --out runs/x/seed1/cuco/pretrain"
        );
        assert_eq!(
            Step::render(&cuco.resume_args, out).join(" "),
            "train --algo cuco --out runs/x/seed1/cuco/pretrain --resume --quiet"
        );
        // GA at Scratch's environment steps: 60 × 2048 = 240 updates of 512,
        // 24 robots of 10 updates.
        let ga = p
            .steps
            .iter()
            .find(|s| s.id == "seed1/ga/Hurdler-v0")
            .unwrap();
        assert_eq!(
            Step::render(&ga.args, out).join(" "),
            "train --algo ga --tasks Hurdler-v0 --population 12 --max-evaluations 24 --inner-iterations 10 --seed 1 --quiet --out runs/x/seed1/ga/Hurdler-v0"
        );
        assert_eq!(ga.env_steps, 60 * 2048);
        let text = p.describe(out);
        assert!(text.contains("seed1/ga/Hurdler-v0  (24 robots of 10 updates × 512 steps = 122880 env steps; needs preco train --algo ga)"), "{text}");
        assert!(text.contains("seed1/meco/pretrain  (8 outer steps of 20 inner iterations × 2048 steps on each of 4 tasks = 1310720 env steps; needs preco train --algo meco)"), "{text}");
        assert!(Step::render(&meco.resume_args, out)
            .join(" ")
            .starts_with("train --algo meco --out"));
        let ft = p
            .steps
            .iter()
            .find(|s| s.id == "seed1/preco/BridgeWalker-v0")
            .unwrap();
        assert_eq!(ft.kind, StepKind::Finetune);
        assert_eq!(
            Step::render(&ft.args, out).join(" "),
            "finetune --from runs/x/seed1/preco/pretrain --task BridgeWalker-v0 --out runs/x/seed1/preco/BridgeWalker-v0 --preset small --steps-per-task 2048 --envs-per-task 8 --iterations 60 --eval-interval 10 --checkpoint-interval 10 --seed 1 --quiet"
        );
        // Scratch at equal environment steps: as many iterations and steps as FT.
        let sc = p
            .steps
            .iter()
            .find(|s| s.id == "seed1/scratch/BridgeWalker-v0")
            .unwrap();
        assert_eq!(sc.iterations, ft.iterations);
        assert!(Step::render(&sc.args, out).join(" ").contains("--tasks BridgeWalker-v0 --preset small --layers 1 --d-model 64 --d-ff 128 --steps-per-task 2048 --envs-per-task 8 --iterations 60 "));
        assert_eq!(sc.columns, vec![(Table::One, "PreCo-Scratch".to_string())]);
        assert_eq!(
            ft.signature(),
            format!(
                "preco {}",
                Step::render(&ft.args, Path::new("OUT")).join(" ")
            )
        );
    }

    #[test]
    fn the_paper_budget_adds_the_long_scratch_and_table_three_reuses_it() {
        let p = Plan::new(options("all", Budget::Paper, &[1]));
        let long = p
            .steps
            .iter()
            .find(|s| s.id == "seed1/scratch-long/Hurdler-v0")
            .unwrap();
        assert_eq!(long.iterations, 2000);
        // Table 1's long scratch and Table 3's PreCo-Scratch are one run.
        assert_eq!(
            long.columns,
            vec![
                (Table::One, "PreCo-Scratch (2000 it)".to_string()),
                (Table::Three, "PreCo-Scratch".to_string())
            ]
        );
        let sc = p
            .steps
            .iter()
            .find(|s| s.id == "seed1/scratch/Hurdler-v0")
            .unwrap();
        assert_eq!(sc.iterations, 300);
        assert!(Step::render(&sc.args, Path::new("o"))
            .join(" ")
            .contains("--preset paper --layers 3 --d-model 128 --d-ff 256 --steps-per-task 5120"));
        // Zero-shot: 2 policies × 5 targets and the random baseline on 5.
        assert_eq!(
            p.steps
                .iter()
                .filter(|s| s.kind == StepKind::ZeroShot)
                .count(),
            10
        );
        assert_eq!(
            p.steps
                .iter()
                .filter(|s| s.kind == StepKind::Random)
                .count(),
            5
        );
        // Table 3: 10 tasks × 2 variants, the 4 shared with Table 1's
        // targets being the long scratch runs; Walker-v0 only in Table 3.
        assert!(ids(&p).contains(&"seed1/sep-scratch-long/Walker-v0"));
        assert!(ids(&p).contains(&"seed1/scratch-long/Climber-v0"));
        let pre = p.steps.iter().filter(|s| s.task == "pretrain").count();
        let ft = p
            .steps
            .iter()
            .filter(|s| s.kind == StepKind::Finetune)
            .count();
        let train = p.steps.iter().filter(|s| s.kind == StepKind::Train).count();
        assert_eq!((pre, ft), (4, 20));
        // 4 pre-trainings + 5 scratch + GA 5 + long scratch 10 (5 shared) + sep 10.
        assert_eq!(train, 4 + 5 + 5 + 10 + 10);
    }

    #[test]
    fn fine_tunes_and_zero_shots_need_their_pre_training_and_scratch_runs_need_nothing() {
        let p = Plan::new(options("all", Budget::Reduced, &[1]));
        let id = |j: usize| p.steps[j].id.as_str();
        for (i, s) in p.steps.iter().enumerate() {
            let needs: Vec<&str> = p.needs(i).into_iter().map(id).collect();
            match s.kind {
                StepKind::Finetune | StepKind::ZeroShot => {
                    let method = s.id.split('/').nth(1).unwrap();
                    assert_eq!(needs, [format!("seed1/{method}/pretrain")], "{}", s.id)
                }
                StepKind::Train | StepKind::Random => {
                    assert!(needs.is_empty(), "{}: {needs:?}", s.id)
                }
            }
        }
        assert!(p.steps.iter().any(|s| s.kind == StepKind::Finetune));
    }

    #[test]
    fn table_three_at_the_reduced_budget_shares_table_one_scratch_runs() {
        let p = Plan::new(options("all", Budget::Reduced, &[3]));
        let sc = p
            .steps
            .iter()
            .find(|s| s.id == "seed3/scratch/GapJumper-v0")
            .unwrap();
        assert_eq!(sc.columns.len(), 2);
        let p3 = Plan::new(options("3", Budget::Reduced, &[3]));
        assert_eq!(p3.steps.len(), 20);
        assert!(p3
            .steps
            .iter()
            .all(|s| s.kind == StepKind::Train && s.iterations == 60));
    }

    #[test]
    fn zero_shot_plans_pretraining_evaluation_and_the_random_baseline_only() {
        let mut o = options("zero-shot", Budget::Tiny, &[5]);
        o.methods = Method::parse_list("preco,scratch").unwrap();
        o.targets = Some(vec!["Hurdler-v0".into()]);
        let p = Plan::new(o);
        assert_eq!(
            ids(&p),
            [
                "seed5/preco/pretrain",
                "seed5/preco/zeroshot-Hurdler-v0",
                "seed5/random/Hurdler-v0"
            ]
        );
        let z = &p.steps[1];
        assert_eq!(
            Step::render(&z.args, Path::new("o")).join(" "),
            "eval --checkpoint o/seed5/preco/pretrain/checkpoint.safetensors --task Hurdler-v0 --json"
        );
        assert_eq!(
            p.steps[2].signature(),
            "random-baseline --task Hurdler-v0 --seed 5 --episodes 2"
        );
    }

    #[test]
    fn the_extended_variant_adds_pusher_and_carrier_to_pretraining_and_thrower_to_the_targets() {
        let mut o = options("1", Budget::Tiny, &[1]);
        o.extended = true;
        o.methods = vec![Method::Preco];
        let p = Plan::new(o);
        assert!(p.steps[0]
            .tasks
            .ends_with(&["Pusher-v0".to_string(), "Carrier-v0".to_string()]));
        assert_eq!(p.steps.len(), 1 + 6);
        assert!(ids(&p).contains(&"seed1/preco/Thrower-v0"));
    }

    #[test]
    fn bad_option_values_are_named() {
        let e = Method::parse_list("preco,bogus").unwrap_err().to_string();
        assert!(e.contains("--methods") && e.contains("bogus"), "{e}");
        let e = parse_seeds("1,x").unwrap_err().to_string();
        assert!(e.contains("--seeds") && e.contains("\"x\""), "{e}");
        assert!(Table::parse("2")
            .unwrap_err()
            .to_string()
            .contains("--table"));
    }
}
