//! Results: what the steps left on disk, as `results.csv`, `results.md`,
//! plots and design pictures (decisions D32). This module is the only writer
//! of `results.csv` and `results.md`.
//!
//! A run's *final performance* is its last evaluation's `eval_score` (the
//! paper's "final performance"); its best evaluation is reported beside it.

use crate::exec::{DONE_FILE, EVAL_FILE};
use crate::paper;
use crate::plan::{Plan, Step, StepKind, Table};
use crate::plots::{bars_png, curves_png, ranges, Series, COLORS};
use crate::{io, write_file, ExperimentError, Result};
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// What one finished step scored.
#[derive(Clone, Debug, PartialEq)]
pub struct StepScore {
    /// Final performance: the last evaluation.
    pub final_score: f64,
    /// The best evaluation.
    pub best: f64,
    /// Environment steps of the run (0 for evaluations).
    pub env_steps: f64,
    /// (timesteps, eval_score) of every evaluation.
    pub curve: Vec<(f64, f64)>,
    /// The designed body (best evaluation's, or the evaluated one).
    pub body: Option<Vec<Vec<i64>>>,
}

fn format_err(path: &Path, message: impl Into<String>) -> ExperimentError {
    ExperimentError::Format {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(io("read", path))
}

/// The evaluations of a `metrics.csv`: (timesteps, eval_score) of each row
/// whose `eval_score` is a number (the telemetry crate reads the file).
pub fn read_metrics(path: &Path) -> Result<Vec<(f64, f64)>> {
    use preco_telemetry::TelemetryError;
    let table = preco_telemetry::read_csv(path).map_err(|e| match e {
        TelemetryError::Io { action, source, .. } => io(action, path)(source),
        TelemetryError::Malformed { line, why, .. } => {
            format_err(path, format!("line {line}: {why}"))
        }
        other => format_err(path, other.to_string()),
    })?;
    let column = |name: &str| {
        table
            .column(name)
            .ok_or_else(|| format_err(path, format!("no column {name:?} in the header")))
    };
    let (ts, ev) = (column("timesteps")?, column("eval_score")?);
    Ok(ts
        .into_iter()
        .zip(ev)
        .filter(|(_, e)| !e.is_nan())
        .collect())
}

fn body_of(v: &serde_json::Value) -> Option<Vec<Vec<i64>>> {
    serde_json::from_value(v.get("body")?.clone()).ok()
}

/// The score of a finished step (`None` while it has no `done.json`).
pub fn read_step(step: &Step, out: &Path) -> Result<Option<StepScore>> {
    let dir = step.dir(out);
    if !dir.join(DONE_FILE).exists() {
        return Ok(None);
    }
    let json = |path: &Path| -> Result<serde_json::Value> {
        serde_json::from_str(&read_text(path)?).map_err(|e| format_err(path, e.to_string()))
    };
    match step.kind {
        StepKind::Train | StepKind::Finetune => {
            let path = dir.join("metrics.csv");
            let curve = read_metrics(&path)?;
            let Some(&(ts, last)) = curve.last() else {
                return Err(format_err(&path, "no evaluation (no eval_score value)"));
            };
            let best = curve.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
            let best_path = dir.join("best_design.json");
            let body = if best_path.exists() {
                body_of(&json(&best_path)?)
            } else {
                None
            };
            Ok(Some(StepScore {
                final_score: last,
                best,
                env_steps: ts,
                curve,
                body,
            }))
        }
        StepKind::ZeroShot => {
            let path = dir.join(EVAL_FILE);
            let v = json(&path)?;
            let r = v
                .get("results")
                .and_then(|r| r.get(0))
                .ok_or_else(|| format_err(&path, "no results[0]"))?;
            let ret = r
                .get("return")
                .and_then(|x| x.as_f64())
                .ok_or_else(|| format_err(&path, "results[0].return is not a number"))?;
            Ok(Some(StepScore {
                final_score: ret,
                best: ret,
                env_steps: 0.0,
                curve: vec![],
                body: body_of(r),
            }))
        }
        StepKind::Random => {
            let path = dir.join(EVAL_FILE);
            let v = json(&path)?;
            let m = v
                .get("mean_return")
                .and_then(|x| x.as_f64())
                .ok_or_else(|| format_err(&path, "mean_return is not a number"))?;
            let best = v
                .get("episodes")
                .and_then(|e| e.as_array())
                .map(|e| {
                    e.iter()
                        .filter_map(|x| x.get("return").and_then(|r| r.as_f64()))
                        .fold(f64::NEG_INFINITY, f64::max)
                })
                .unwrap_or(m);
            Ok(Some(StepScore {
                final_score: m,
                best,
                env_steps: 0.0,
                curve: vec![],
                body: None,
            }))
        }
    }
}

/// Mean and sample standard deviation (n − 1; 0 for one value).
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (m, 0.0);
    }
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

/// `mean ± std (n)`, the value alone for one seed (one value has no
/// sample std), or `—` without values.
pub fn fmt_cell(v: &[f64]) -> String {
    match v {
        [] => "—".into(),
        [x] => format!("{x:.2} (1)"),
        _ => {
            let (m, s) = mean_std(v);
            format!("{m:.2} ± {s:.2} ({})", v.len())
        }
    }
}

fn fmt_paper(p: Option<(f64, f64)>) -> String {
    p.map_or("—".into(), |(m, s)| format!("{m:.2} ± {s:.2}"))
}

/// One (table, column, task) cell: its seeds' scores.
#[derive(Clone, Debug, Default)]
struct Cell {
    finals: Vec<f64>,
    bests: Vec<f64>,
    env_steps: f64,
    per_seed: Vec<(u64, StepScore)>,
    unavailable: Option<&'static str>,
}

/// The collected scores of a plan.
struct Collected {
    cells: BTreeMap<(Table, String, String), Cell>,
}

impl Collected {
    fn get(&self, table: Table, column: &str, task: &str) -> Option<&Cell> {
        self.cells
            .get(&(table, column.to_string(), task.to_string()))
    }

    fn finals(&self, table: Table, column: &str, task: &str) -> Vec<f64> {
        self.get(table, column, task)
            .map(|c| c.finals.clone())
            .unwrap_or_default()
    }
}

fn collect(plan: &Plan, out: &Path, algos: &BTreeSet<String>) -> Result<Collected> {
    let mut cells: BTreeMap<(Table, String, String), Cell> = BTreeMap::new();
    for step in &plan.steps {
        if step.task == "pretrain" {
            continue;
        }
        // A step done before counts even if its --algo is gone now.
        let score = read_step(step, out)?;
        for (table, column) in &step.columns {
            let cell = cells
                .entry((*table, column.clone(), step.task.clone()))
                .or_default();
            if let Some(a) = step.algo {
                if !algos.contains(a) && score.is_none() {
                    cell.unavailable = Some(a);
                }
            }
            if let Some(s) = &score {
                cell.finals.push(s.final_score);
                cell.bests.push(s.best);
                cell.env_steps = s.env_steps;
                cell.per_seed.push((step.seed, s.clone()));
            }
        }
    }
    Ok(Collected { cells })
}

/// A target of the issue: how many tasks passed among those with values.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TargetCheck {
    /// Tasks where ours beat the comparison (mean final performance).
    pub wins: usize,
    /// Tasks with values on both sides.
    pub compared: usize,
    /// Tasks planned.
    pub planned: usize,
    /// Wins needed.
    pub needed: usize,
}

impl TargetCheck {
    /// `PASS`, `FAIL` or `INCOMPLETE` (not decided by the tasks run so far).
    pub fn verdict(&self) -> &'static str {
        let missing = self.planned.saturating_sub(self.compared);
        if self.wins >= self.needed {
            "PASS"
        } else if self.wins + missing < self.needed {
            "FAIL"
        } else {
            "INCOMPLETE"
        }
    }
}

/// The targets the issue's "≥ 3 of 5" checks count: the paper's 5.
pub const CHECKED_TARGETS: usize = 5;

/// Counts the tasks where `ours`' mean final score is above `theirs`'. An
/// experiment restricted to fewer than the paper's 5 targets leaves the
/// others missing, so its verdict waits (`INCOMPLETE`) rather than fails
/// unless the tasks run already decide it.
pub fn compare(ours: &[Vec<f64>], theirs: &[Vec<f64>], needed: usize) -> TargetCheck {
    let mut check = TargetCheck {
        wins: 0,
        compared: 0,
        planned: ours.len().max(CHECKED_TARGETS),
        needed,
    };
    for (a, b) in ours.iter().zip(theirs) {
        if a.is_empty() || b.is_empty() {
            continue;
        }
        check.compared += 1;
        if mean_std(a).0 > mean_std(b).0 {
            check.wins += 1;
        }
    }
    check
}

/// What the report found.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ResultsSummary {
    /// "FT beats Scratch at equal steps on ≥ 3 of 5" (Table 1 planned).
    pub ft_beats_scratch: Option<TargetCheck>,
    /// "Zero-shot beats random on ≥ 3 of 5" (zero-shot planned).
    pub zero_shot_beats_random: Option<TargetCheck>,
    /// `results.md`.
    pub markdown: PathBuf,
    /// `results.csv`.
    pub csv: PathBuf,
}

fn slug(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect::<String>()
        .split('-')
        .filter(|p| !p.is_empty())
        .collect::<Vec<_>>()
        .join("-")
}

fn csv_num(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.6}")
    } else {
        String::new()
    }
}

fn columns_of(plan: &Plan, table: Table) -> Vec<String> {
    let mut cols: Vec<String> = Vec::new();
    for s in &plan.steps {
        for (t, c) in &s.columns {
            if *t == table && !cols.contains(c) {
                cols.push(c.clone());
            }
        }
    }
    // Paper order for Table 1.
    if table == Table::One {
        let rank = |c: &String| {
            paper::TABLE1_COLUMNS
                .iter()
                .position(|p| c == p)
                .unwrap_or(if c.starts_with("PreCo-Scratch") { 5 } else { 9 })
        };
        cols.sort_by_key(rank);
    }
    cols
}

fn paper_value(table: Table, column: &str, task: &str) -> Option<(f64, f64)> {
    match table {
        Table::One => paper::table1(column, task).or_else(|| {
            column
                .starts_with("PreCo-Scratch (")
                .then(|| paper::table1("PreCo-Scratch", task))
                .flatten()
        }),
        Table::Three => paper::table3(column, task),
        Table::ZeroShot => None,
    }
}

fn tasks_of(plan: &Plan, table: Table) -> Vec<String> {
    match table {
        Table::One | Table::ZeroShot => plan.options.targets(),
        Table::Three => plan.options.table3_tasks(),
    }
}

/// Rewrites `results.csv`, `results.md`, `plots/` and `designs/` under
/// `out` from what the plan's steps left there. `algos` are the `--algo`
/// values this build accepts (methods without theirs are reported as not
/// available).
pub fn write_results(plan: &Plan, out: &Path, algos: &BTreeSet<String>) -> Result<ResultsSummary> {
    let c = collect(plan, out, algos)?;
    let tables: Vec<Table> = [Table::ZeroShot, Table::One, Table::Three]
        .into_iter()
        .filter(|t| plan.options.tables.contains(t))
        .collect();

    // results.csv
    let mut csv = String::from(
        "table,column,task,seed,n,final,final_std,best,env_steps,paper_mean,paper_std,status\n",
    );
    for &table in &tables {
        for column in columns_of(plan, table) {
            for task in tasks_of(plan, table) {
                let p = paper_value(table, &column, &task);
                let (pm, ps) = p.map_or((String::new(), String::new()), |(m, s)| {
                    (csv_num(m), csv_num(s))
                });
                let cell = c.get(table, &column, &task);
                let status = match cell {
                    Some(cell) if !cell.finals.is_empty() => "ok",
                    Some(cell) if cell.unavailable.is_some() => "not available in this build",
                    _ => "not run",
                };
                let t = table_key(table);
                if let Some(cell) = cell {
                    for (seed, s) in &cell.per_seed {
                        let _ = writeln!(
                            csv,
                            "{t},{column},{task},{seed},1,{},,{},{},{pm},{ps},ok",
                            csv_num(s.final_score),
                            csv_num(s.best),
                            csv_num(s.env_steps)
                        );
                    }
                }
                let finals = cell.map(|c| c.finals.clone()).unwrap_or_default();
                let bests = cell.map(|c| c.bests.clone()).unwrap_or_default();
                let (m, s) = mean_std(&finals);
                let _ = writeln!(
                    csv,
                    "{t},{column},{task},mean,{},{},{},{},{},{pm},{ps},{status}",
                    finals.len(),
                    csv_num(m),
                    csv_num(s),
                    csv_num(mean_std(&bests).0),
                    cell.filter(|c| !c.finals.is_empty())
                        .map_or(String::new(), |c| csv_num(c.env_steps))
                );
            }
        }
    }
    let csv_path = out.join("results.csv");
    write_file(&csv_path, csv.as_bytes())?;

    let designs = write_designs(plan, out, &c)?;
    let b = &plan.options.budget;
    let o = &plan.options;
    let seeds = o
        .seeds
        .iter()
        .map(|s| s.to_string())
        .collect::<Vec<_>>()
        .join(", ");
    let mut md = String::from("# PreCo experiment: results\n\n");
    let _ = writeln!(
        md,
        "Budget `{}` ({} preset: network {}, {} transitions per task per iteration, {} environments per task, evaluation every {} iterations); seeds {seeds}; methods {}{}.\n",
        b.budget.name(),
        b.preset,
        b.network(),
        b.steps_per_task,
        b.envs_per_task,
        b.eval_interval,
        o.methods.iter().map(|m| m.name()).collect::<Vec<_>>().join(", "),
        if o.extended { "; extended task sets (appendix G.2)" } else { "" }
    );
    md.push_str("Each cell is the final performance (the last evaluation's `eval_score`, one deterministic episode per task) as mean ± sample std (number of seeds; one seed's value stands alone), with the paper's value (7 runs) beside it; `results.csv` also holds the best evaluation of each run. Rewritten from the run directories by `preco experiment --report-only`.\n\n");
    let mut unavailable: BTreeSet<(String, &'static str)> = BTreeSet::new();
    for ((_, column, _), cell) in &c.cells {
        if let Some(a) = cell.unavailable {
            unavailable.insert((column.clone(), a));
        }
    }
    for (column, a) in &unavailable {
        let _ = writeln!(md, "- **{column}: not available in this build** (`preco train --algo {a}` is rejected by this binary; its steps were skipped).");
    }
    if !unavailable.is_empty() {
        md.push('\n');
    }

    // The issue's targets.
    let mut summary = ResultsSummary {
        ft_beats_scratch: None,
        zero_shot_beats_random: None,
        markdown: out.join("results.md"),
        csv: csv_path,
    };
    md.push_str("## The issue's targets\n\n");
    if tables.contains(&Table::One) {
        let targets = o.targets();
        let ft: Vec<Vec<f64>> = targets
            .iter()
            .map(|t| c.finals(Table::One, "PreCo-FT", t))
            .collect();
        let sc: Vec<Vec<f64>> = targets
            .iter()
            .map(|t| c.finals(Table::One, "PreCo-Scratch", t))
            .collect();
        let check = compare(&ft, &sc, 3);
        let _ = writeln!(md, "- PreCo-FT beats PreCo-Scratch at equal environment steps on ≥ 3 of 5 targets: **{}** ({} of {} compared, {} planned).", check.verdict(), check.wins, check.compared, check.planned);
        summary.ft_beats_scratch = Some(check);
    }
    if tables.contains(&Table::ZeroShot) {
        let targets = o.targets();
        let zs: Vec<Vec<f64>> = targets
            .iter()
            .map(|t| c.finals(Table::ZeroShot, "PreCo zero-shot", t))
            .collect();
        let rnd: Vec<Vec<f64>> = targets
            .iter()
            .map(|t| c.finals(Table::ZeroShot, "Random", t))
            .collect();
        let check = compare(&zs, &rnd, 3);
        let _ = writeln!(md, "- PreCo zero-shot beats the random-design, random-action policy on ≥ 3 of 5 targets: **{}** ({} of {} compared, {} planned).", check.verdict(), check.wins, check.compared, check.planned);
        summary.zero_shot_beats_random = Some(check);
    }
    md.push('\n');

    let pretrain = o.pretrain_tasks();
    let pre_budget = format!(
        "pre-training on {} tasks ({}): {} iterations × {} steps per task = {} environment steps",
        pretrain.len(),
        pretrain.join(", "),
        b.pretrain_iterations,
        b.steps_per_task,
        b.env_steps(b.pretrain_iterations, pretrain.len())
    );
    for &table in &tables {
        let cols = columns_of(plan, table);
        let tasks = tasks_of(plan, table);
        let _ = writeln!(
            md,
            "## {}\n",
            match table {
                Table::One => "Table 1: fine-tuning against scratch and the baselines",
                Table::Three => "Table 3: PreCo-Scratch against PreCo-Sep-Scratch",
                Table::ZeroShot => "Zero-shot on the unseen targets",
            }
        );
        let budget_line = match table {
            Table::ZeroShot => format!(
                "Budget: {pre_budget}; network {}; zero-shot: one deterministic episode per target (argmax design, mean actions); Random: {} episodes per target and seed, each a uniformly random valid 5×5 design (cells uniform over the 5 materials, redrawn until valid) driven by actions uniform in [0.6, 1.6]; seeds {seeds}.",
                b.network(), b.random_episodes
            ),
            Table::One => {
                let ga_steps = b.env_steps(b.scratch_long_iterations.unwrap_or(b.finetune_iterations), 1);
                let (pop, robots, updates) = crate::plan::ga_budget(ga_steps);
                let mut s = format!(
                    "Budget: FT columns: {pre_budget} (MeCo: as many environment steps in outer steps of 20 inner iterations per task; CuCo: the same iterations over its 3×3 and 5×5 stages), then {} fine-tune iterations × {} steps = {} environment steps per target; PreCo-Scratch: {} iterations × {} steps = {} environment steps per target (equal environment steps); GA: {robots} robots (population {pop}) of {updates} PPO updates × 512 steps = {} environment steps per target; network {}; seeds {seeds}. The paper: pre-training not stated, FT 300 iterations, Scratch and GA 2000 iterations of 5120 steps.",
                    b.finetune_iterations, b.steps_per_task, b.env_steps(b.finetune_iterations, 1),
                    b.finetune_iterations, b.steps_per_task, b.env_steps(b.finetune_iterations, 1),
                    robots * updates * 512, b.network()
                );
                if let Some(n) = b.scratch_long_iterations {
                    let _ = write!(s, " PreCo-Scratch ({n} it): the paper's longer from-scratch run, {n} iterations × {} steps = {} environment steps.", b.steps_per_task, b.env_steps(n, 1));
                }
                s
            }
            Table::Three => format!(
                "Budget: from scratch on each task, {} iterations × {} steps = {} environment steps; network {}; seeds {seeds}. The paper: 2000 iterations of 5120 steps.",
                b.table3_iterations, b.steps_per_task, b.env_steps(b.table3_iterations, 1), b.network()
            ),
        };
        let _ = writeln!(md, "{budget_line}\n");
        let mut head = String::from("| Environment |");
        let mut rule = String::from("|---|");
        for col in &cols {
            let _ = write!(head, " {col} |");
            rule.push_str("---|");
            if table != Table::ZeroShot {
                head.push_str(" paper |");
                rule.push_str("---|");
            }
        }
        let _ = writeln!(md, "{head}\n{rule}");
        for task in &tasks {
            let _ = write!(md, "| {task} |");
            for col in &cols {
                let cell = c.get(table, col, task);
                let text = match cell {
                    Some(cell) if !cell.finals.is_empty() => fmt_cell(&cell.finals),
                    Some(cell) if cell.unavailable.is_some() => "n/a".into(),
                    _ => "—".into(),
                };
                let _ = write!(md, " {text} |");
                if table != Table::ZeroShot {
                    let _ = write!(md, " {} |", fmt_paper(paper_value(table, col, task)));
                }
            }
            md.push('\n');
        }
        md.push('\n');
        match table {
            Table::ZeroShot => zero_shot_plot(&mut md, out, &c, &tasks, &cols)?,
            Table::One => curve_plots(&mut md, out, &c, &tasks)?,
            Table::Three => {}
        }
    }

    if !designs.is_empty() {
        md.push_str("## Designed bodies\n\nThe body of each run's best evaluation (zero-shot: the evaluated one), by seed.\n\n");
        let mut by_task: BTreeMap<&str, Vec<&(String, String, u64, String)>> = BTreeMap::new();
        for d in &designs {
            by_task.entry(d.1.as_str()).or_default().push(d);
        }
        for (task, ds) in by_task {
            let _ = writeln!(md, "### {task}\n\n| Method | Designs (seed) |\n|---|---|");
            let mut by_col: BTreeMap<&str, Vec<(u64, &str)>> = BTreeMap::new();
            for d in ds {
                by_col
                    .entry(d.0.as_str())
                    .or_default()
                    .push((d.2, d.3.as_str()));
            }
            for (col, list) in by_col {
                let imgs: Vec<String> = list
                    .iter()
                    .map(|(s, p)| format!("![seed {s}]({p}) s{s}"))
                    .collect();
                let _ = writeln!(md, "| {col} | {} |", imgs.join(" "));
            }
            md.push('\n');
        }
    }
    write_file(&summary.markdown, md.as_bytes())?;
    Ok(summary)
}

fn table_key(t: Table) -> &'static str {
    match t {
        Table::One => "1",
        Table::Three => "3",
        Table::ZeroShot => "zero-shot",
    }
}

/// Pictures of every finished run's body: (column, task, seed, relative path).
fn write_designs(
    plan: &Plan,
    out: &Path,
    c: &Collected,
) -> Result<Vec<(String, String, u64, String)>> {
    let mut done = Vec::new();
    let mut seen = BTreeSet::new();
    for ((_, column, task), cell) in &c.cells {
        for (seed, s) in &cell.per_seed {
            let Some(codes) = &s.body else { continue };
            let rel = format!("designs/{}-{}-seed{seed}.png", slug(column), task);
            if !seen.insert(rel.clone()) {
                continue;
            }
            let body = match preco_sim::Body::from_codes(codes) {
                Ok(b) if b.voxel_count() > 0 => b,
                _ => continue,
            };
            let path = out.join(&rel);
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).map_err(io("create", dir))?;
            }
            preco_render::write_design_png(&body, &path, 24).map_err(|e| {
                ExperimentError::Plot {
                    path: path.clone(),
                    message: e.to_string(),
                }
            })?;
            done.push((column.clone(), task.clone(), *seed, rel));
        }
    }
    let _ = plan;
    Ok(done)
}

fn zero_shot_plot(
    md: &mut String,
    out: &Path,
    c: &Collected,
    tasks: &[String],
    cols: &[String],
) -> Result<()> {
    let groups: Vec<(String, Vec<Option<f64>>)> = tasks
        .iter()
        .map(|t| {
            let vals = cols
                .iter()
                .map(|col| {
                    let f = c.finals(Table::ZeroShot, col, t);
                    (!f.is_empty()).then(|| mean_std(&f).0)
                })
                .collect();
            (t.clone(), vals)
        })
        .collect();
    if groups.iter().all(|g| g.1.iter().all(Option::is_none)) {
        return Ok(());
    }
    let (y0, y1) = bars_png(&out.join("plots/zero-shot.png"), &groups)?;
    let legend: Vec<String> = cols
        .iter()
        .enumerate()
        .map(|(i, col)| format!("{} {col}", color_name(i)))
        .collect();
    let _ = writeln!(
        md,
        "![zero-shot bars](plots/zero-shot.png)\n\nMean return per target, left to right {}; bars: {}; y from {y0:.2} to {y1:.2}, the black line is 0.\n",
        tasks.join(", "),
        legend.join(", ")
    );
    Ok(())
}

fn color_name(i: usize) -> &'static str {
    ["blue", "orange", "green"][i % 3]
}

/// Per x (timesteps): mean, min and max over the seeds that have it.
fn band(per_seed: &[(u64, StepScore)]) -> Vec<(f64, f64, f64, f64)> {
    let mut at: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for (_, s) in per_seed {
        for &(x, y) in &s.curve {
            at.entry(x as u64).or_default().push(y);
        }
    }
    at.into_iter()
        .map(|(x, ys)| {
            let lo = ys.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            (x as f64, mean_std(&ys).0, lo, hi)
        })
        .collect()
}

fn curve_plots(md: &mut String, out: &Path, c: &Collected, tasks: &[String]) -> Result<()> {
    let mut wrote = false;
    for task in tasks {
        let mut series = Vec::new();
        for (i, col) in ["PreCo-FT", "PreCo-Scratch"].iter().enumerate() {
            if let Some(cell) = c.get(Table::One, col, task) {
                if !cell.per_seed.is_empty() {
                    series.push(Series {
                        label: col.to_string(),
                        color: COLORS[i],
                        points: band(&cell.per_seed),
                    });
                }
            }
        }
        if series.is_empty() {
            continue;
        }
        if !wrote {
            md.push_str("### Learning curves (FT against Scratch)\n\nEvaluation return against the run's own environment steps (fine-tuning counted from 0, pre-training not included); line: mean over seeds, band: min–max over seeds.\n\n");
            wrote = true;
        }
        let rel = format!("plots/curve-{task}.png");
        curves_png(&out.join(&rel), &series)?;
        let ((x0, x1), (y0, y1)) = ranges(&series);
        let legend: Vec<String> = series
            .iter()
            .enumerate()
            .map(|(i, s)| format!("{} {}", color_name(i), s.label))
            .collect();
        let _ = writeln!(
            md,
            "**{task}** ({}; x {x0:.0}–{x1:.0} steps, y {y0:.2}–{y1:.2}, grey line 0)\n\n![{task} learning curves]({rel})\n",
            legend.join(", ")
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::budget::Budget;
    use crate::exec::DoneMarker;
    use crate::plan::{Method, PlanOptions};

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("preco-exp-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn mark_done(step: &Step, out: &Path) {
        let m = DoneMarker {
            step: step.id.clone(),
            command: step.signature(),
            ran: step.signature(),
            resumed: false,
            wall_seconds: 0.0,
        };
        write_file(
            &step.dir(out).join(DONE_FILE),
            &serde_json::to_vec(&m).unwrap(),
        )
        .unwrap();
    }

    /// A synthetic finished run: evaluations `scores` 100 steps apart.
    fn fake_run(step: &Step, out: &Path, scores: &[f64]) {
        let mut csv = String::from("iteration,timesteps,train_score,eval_score,eval/X\n");
        for (i, s) in scores.iter().enumerate() {
            csv.push_str(&format!("{i},{},0.5,{s},{s}\n", 100 * (i + 1)));
            csv.push_str(&format!("{i},{},0.5,NaN,NaN\n", 100 * (i + 1) + 50));
        }
        write_file(&step.dir(out).join("metrics.csv"), csv.as_bytes()).unwrap();
        write_file(
            &step.dir(out).join("best_design.json"),
            br#"{"body": [[3, 3], [3, 1]], "iteration": 0}"#,
        )
        .unwrap();
        mark_done(step, out);
    }

    fn fake_eval(step: &Step, out: &Path, ret: f64) {
        let text = match step.kind {
            StepKind::Random => format!(
                r#"{{"task": "{}", "seed": 1, "episodes": [{{"body": [[1]], "return": {ret}, "steps": 3}}], "mean_return": {ret}}}"#,
                step.task
            ),
            _ => format!(
                r#"{{"iteration": 2, "results": [{{"task": "{}", "return": {ret}, "body": [[4, 4], [0, 3]], "design_success": true}}]}}"#,
                step.task
            ),
        };
        write_file(&step.dir(out).join(EVAL_FILE), text.as_bytes()).unwrap();
        mark_done(step, out);
    }

    #[test]
    fn mean_and_sample_std_of_seeds() {
        let (m, s) = mean_std(&[1.0, 2.0, 3.0]);
        assert_eq!(m, 2.0);
        assert!((s - 1.0).abs() < 1e-12);
        assert_eq!(mean_std(&[4.0]), (4.0, 0.0));
        assert!(mean_std(&[]).0.is_nan());
        assert_eq!(fmt_cell(&[1.0, 2.0, 3.0]), "2.00 ± 1.00 (3)");
        assert_eq!(fmt_cell(&[0.971]), "0.97 (1)");
        assert_eq!(fmt_cell(&[]), "—");
    }

    #[test]
    fn a_target_passes_at_three_wins_fails_when_it_cannot_and_waits_otherwise() {
        let v = |x: f64| vec![x];
        let c = compare(
            &[v(2.0), v(2.0), v(2.0), v(0.0), v(0.0)],
            &[v(1.0), v(1.0), v(1.0), v(1.0), v(1.0)],
            3,
        );
        assert_eq!((c.wins, c.compared, c.verdict()), (3, 5, "PASS"));
        let c = compare(
            &[v(2.0), v(2.0), v(0.0), v(0.0), v(0.0)],
            &[v(1.0), v(1.0), v(1.0), v(1.0), v(1.0)],
            3,
        );
        assert_eq!(c.verdict(), "FAIL");
        let c = compare(
            &[v(2.0), vec![], vec![], v(0.0), v(3.0)],
            &[v(1.0), v(1.0), v(1.0), v(1.0), v(1.0)],
            3,
        );
        assert_eq!((c.wins, c.compared, c.verdict()), (2, 3, "INCOMPLETE"));
        // Two targets run (`--targets`), both lost: the other three could
        // still decide it.
        let c = compare(&[v(0.0), v(0.0)], &[v(1.0), v(1.0)], 3);
        assert_eq!((c.wins, c.compared, c.verdict()), (0, 2, "INCOMPLETE"));
        // Equal is not a win.
        assert_eq!(compare(&[v(1.0)], &[v(1.0)], 1).wins, 0);
    }

    #[test]
    fn metrics_files_give_the_last_and_best_evaluation_and_bad_cells_are_named() {
        let dir = tmp("metrics");
        let p = dir.join("metrics.csv");
        write_file(
            &p,
            b"iteration,timesteps,eval_score\n0,10,1.5\n1,20,NaN\n2,30,NaN\n3,40,0.5\n",
        )
        .unwrap();
        assert_eq!(read_metrics(&p).unwrap(), vec![(10.0, 1.5), (40.0, 0.5)]);
        write_file(&p, b"iteration,timesteps,eval_score\n0,10,x\n").unwrap();
        let e = read_metrics(&p).unwrap_err().to_string();
        assert!(
            e.contains("metrics.csv") && e.contains("line 2") && e.contains("eval_score"),
            "{e}"
        );
        write_file(&p, b"iteration,eval_score\n").unwrap();
        assert!(read_metrics(&p)
            .unwrap_err()
            .to_string()
            .contains("\"timesteps\""));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn tables_one_and_three_and_zero_shot_are_written_with_the_papers_numbers_and_the_targets() {
        let out = tmp("tables");
        let plan = Plan::new(PlanOptions {
            tables: Table::parse("all").unwrap(),
            budget: Budget::Tiny.spec(),
            seeds: vec![1, 2],
            methods: Method::ALL.to_vec(),
            extended: false,
            targets: None,
        });
        // FT beats scratch on BridgeWalker, Hurdler, DownStepper (3 of 5);
        // zero-shot beats random on 2 of 5.
        let ft_wins = ["BridgeWalker-v0", "Hurdler-v0", "DownStepper-v0"];
        let zs_wins = ["GapJumper-v0", "Hurdler-v0"];
        for s in &plan.steps {
            let bump = s.seed as f64 * 0.5;
            match (s.kind, s.method.as_str()) {
                (_, "meco" | "cuco" | "ga") => {}
                (_, _) if s.task == "pretrain" => {}
                (StepKind::Finetune, "preco") => {
                    let last = if ft_wins.contains(&s.task.as_str()) {
                        5.0
                    } else {
                        1.0
                    };
                    fake_run(s, &out, &[0.0, 2.0 + bump, last + bump]);
                }
                (StepKind::Finetune, _) => fake_run(s, &out, &[1.0, 1.0]),
                (StepKind::Train, _) => fake_run(s, &out, &[0.0, 3.0 + bump, 2.0 + bump]),
                (StepKind::ZeroShot, _) => fake_eval(
                    s,
                    &out,
                    if zs_wins.contains(&s.task.as_str()) {
                        1.0
                    } else {
                        -1.0
                    },
                ),
                (StepKind::Random, _) => fake_eval(s, &out, 0.0),
            }
        }
        let algos: BTreeSet<String> = ["meco".to_string()].into();
        let sum = write_results(&plan, &out, &algos).unwrap();
        let ft = sum.ft_beats_scratch.clone().unwrap();
        assert_eq!((ft.wins, ft.compared, ft.verdict()), (3, 5, "PASS"));
        let zs = sum.zero_shot_beats_random.clone().unwrap();
        assert_eq!((zs.wins, zs.compared, zs.verdict()), (2, 5, "FAIL"));
        let md = std::fs::read_to_string(&sum.markdown).unwrap();
        // Table 1: the FT cell (5.5, 6.0 → 5.75 ± 0.35, 2 seeds) beside the paper's 3.69 ± 0.63.
        assert!(md.contains("| BridgeWalker-v0 | 5.75 ± 0.35 (2) | 3.69 ± 0.63 | 1.00 ± 0.00 (2) | 3.11 ± 0.91 | — | 4.75 ± 0.62 | n/a | 4.37 ± 0.61 | 2.75 ± 0.35 (2) | 4.81 ± 0.21 | n/a | 5.31 ± 0.25 |"), "{md}");
        // MeCo has --algo here but never ran: "—"; CuCo and GA are unavailable.
        assert!(md.contains("CuCo-FT: not available in this build"), "{md}");
        assert!(md.contains("GA: not available in this build"), "{md}");
        assert!(!md.contains("MeCo-FT: not available"), "{md}");
        // Table 3 with its paper values.
        assert!(
            md.contains(
                "| Climber-v0 | 2.75 ± 0.35 (2) | 2.23 ± 0.87 | 2.75 ± 0.35 (2) | 0.43 ± 0.02 |"
            ),
            "{md}"
        );
        assert!(
            md.contains("| GapJumper-v0 | 1.00 ± 0.00 (2) | 1.00 ± 0.00 (2) | 0.00 ± 0.00 (2) |"),
            "{md}"
        );
        assert!(
            md.contains("**PASS** (3 of 5 compared") && md.contains("**FAIL** (2 of 5 compared"),
            "{md}"
        );
        // Every block states its budget.
        assert_eq!(md.matches("Budget: ").count(), 3, "{md}");
        assert!(
            md.contains("2 fine-tune iterations × 64 steps = 128 environment steps per target"),
            "{md}"
        );
        for f in [
            "plots/zero-shot.png",
            "plots/curve-Hurdler-v0.png",
            "designs/preco-ft-Hurdler-v0-seed2.png",
            "designs/preco-zero-shot-GapJumper-v0-seed1.png",
        ] {
            assert!(out.join(f).exists(), "{f}");
            assert!(md.contains(f), "{f} not linked");
        }
        let csv = std::fs::read_to_string(&sum.csv).unwrap();
        assert!(csv.contains("1,PreCo-FT,BridgeWalker-v0,1,1,5.500000,,5.500000,300.000000,3.690000,0.630000,ok\n"), "{csv}");
        assert!(csv.contains("1,PreCo-FT,BridgeWalker-v0,mean,2,5.750000,0.353553,5.750000,300.000000,3.690000,0.630000,ok\n"), "{csv}");
        assert!(
            csv.contains(
                "1,GA,Hurdler-v0,mean,0,,,,,1.510000,0.250000,not available in this build\n"
            ),
            "{csv}"
        );
        assert!(
            csv.contains(
                "zero-shot,Random,Hurdler-v0,mean,2,0.000000,0.000000,0.000000,0.000000,,,ok\n"
            ),
            "{csv}"
        );
        // The report is a function of the files: the same bytes again.
        write_results(&plan, &out, &algos).unwrap();
        assert_eq!(std::fs::read_to_string(&sum.csv).unwrap(), csv);
        assert_eq!(std::fs::read_to_string(&sum.markdown).unwrap(), md);
        std::fs::remove_dir_all(&out).unwrap();
    }
}
