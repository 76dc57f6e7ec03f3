//! Running a plan: each step a child `preco` process (or the in-process
//! random baseline), done steps skipped, interrupted ones resumed
//! (decisions D32).

use crate::plan::{Plan, Step, StepKind};
use crate::random::random_baseline;
use crate::{io, write_file, ExperimentError, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;
use std::panic::{self, AssertUnwindSafe};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::Instant;

/// The marker of a finished step, written after its child exited 0.
pub const DONE_FILE: &str = "done.json";
/// The child's stderr (and stdout, but for zero-shot steps).
pub const STEP_LOG: &str = "step.log";
/// The settings a train or fine-tune step started with, as `preco ...
/// --print-config` resolved its command line.
pub const SETTINGS_FILE: &str = "settings.json";
/// A zero-shot or random step's result.
pub const EVAL_FILE: &str = "eval.json";
/// The checkpoint a train or finetune step resumes from.
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
/// What an interrupted run leaves to resume from: PreCo's and MeCo's
/// checkpoint, CuCo's curriculum (D30; its stages checkpoint in
/// subdirectories), the GA's checkpoint (D29).
pub const RESUMABLE_FILES: [&str; 3] = [CHECKPOINT_FILE, "cuco.json", "ga_checkpoint.json"];

/// What `done.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DoneMarker {
    /// The step's id.
    pub step: String,
    /// Its planned command line ([`Step::signature`]).
    pub command: String,
    /// The command line that finished it (`--resume` for a continued step).
    pub ran: String,
    /// Whether it was continued from a checkpoint.
    pub resumed: bool,
    /// Wall time of the last invocation, seconds.
    pub wall_seconds: f64,
}

/// What happened to a step.
#[derive(Clone, Debug, PartialEq)]
pub enum StepOutcome {
    /// Already done (its `done.json` matches the plan).
    Skipped,
    /// Run now, from the start or continued with `--resume`.
    Ran {
        /// Continued from a checkpoint.
        resumed: bool,
        /// Seconds.
        seconds: f64,
    },
    /// Needs `preco train --algo X`, which this build rejects.
    Unavailable(&'static str),
}

/// The `--algo` values the `preco` binary `exe` accepts, from `preco train
/// --help` (an older build without `--algo` accepts none).
pub fn available_algos(exe: &Path) -> Result<BTreeSet<String>> {
    let out = Command::new(exe)
        .args(["train", "--help"])
        .stdin(Stdio::null())
        .output()
        .map_err(io("run", exe))?;
    Ok(parse_algos(&String::from_utf8_lossy(&out.stdout)))
}

/// The `--algo` values a `--help` text lists: in the `--algo` option's
/// section (up to the next option), clap's long form (`- meco: …` lines)
/// or its short form (`[possible values: preco, meco]`).
pub fn parse_algos(help: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let Some(start) = help.find("--algo") else {
        return out;
    };
    let rest = &help[start + "--algo".len()..];
    let end = ["\n  -", "\n      --"]
        .iter()
        .filter_map(|p| rest.find(p))
        .min()
        .unwrap_or(rest.len());
    let section = &rest[..end];
    for line in section.lines() {
        if let Some(item) = line.trim_start().strip_prefix("- ") {
            if let Some((name, _)) = item.split_once(':') {
                out.insert(name.trim().to_string());
            }
        }
    }
    if let Some(i) = section.find("[possible values: ") {
        let list = &section[i + "[possible values: ".len()..];
        let list = &list[..list.find(']').unwrap_or(list.len())];
        out.extend(
            list.split(',')
                .map(|v| v.trim().to_string())
                .filter(|v| !v.is_empty()),
        );
    }
    out
}

/// Reads a step's `done.json`, if any.
pub fn read_done(step: &Step, out: &Path) -> Result<Option<DoneMarker>> {
    let path = step.dir(out).join(DONE_FILE);
    match std::fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| ExperimentError::Format {
                path,
                message: e.to_string(),
            }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io("read", &path)(e)),
    }
}

/// Runs `plan` under `out` with the `preco` binary `exe`, up to `jobs`
/// steps at a time: a step starts once the steps it needs
/// ([`Plan::needs`]) are done, in plan order otherwise. `observe(k, n,
/// step, outcome)` is called (on this thread) when step `k` starts (`None`)
/// and when it finishes. The first failing step stops new starts; the
/// running ones finish, and the error names the failed step. Rerunning
/// continues where it stopped. Each step is its own seeded process, so the
/// results do not depend on `jobs`.
pub fn run_plan(
    plan: &Plan,
    out: &Path,
    exe: &Path,
    algos: &BTreeSet<String>,
    jobs: usize,
    mut observe: impl FnMut(usize, usize, &Step, Option<&StepOutcome>),
) -> Result<Vec<StepOutcome>> {
    let n = plan.steps.len();
    let jobs = jobs.max(1);
    let needs: Vec<Vec<usize>> = (0..n).map(|i| plan.needs(i)).collect();
    let threads = child_threads(jobs);
    let mut outcomes: Vec<Option<StepOutcome>> = vec![None; n];
    let mut started = vec![false; n];
    let mut failure: Option<ExperimentError> = None;
    std::thread::scope(|scope| {
        let (done_tx, done_rx) = mpsc::channel::<(usize, Result<StepOutcome>)>();
        let mut running = 0;
        loop {
            if failure.is_none() {
                for i in 0..n {
                    if running == jobs {
                        break;
                    }
                    if started[i] || needs[i].iter().any(|&d| outcomes[d].is_none()) {
                        continue;
                    }
                    started[i] = true;
                    running += 1;
                    let step = &plan.steps[i];
                    observe(i, n, step, None);
                    let tx = done_tx.clone();
                    scope.spawn(move || {
                        let r = panic::catch_unwind(AssertUnwindSafe(|| {
                            run_step(step, out, exe, algos, threads)
                        }))
                        .unwrap_or_else(|_| {
                            Err(ExperimentError::StepPanicked {
                                step: step.id.clone(),
                            })
                        });
                        // The receiver outlives every step thread.
                        let _ = tx.send((i, r));
                    });
                }
            }
            if running == 0 {
                break;
            }
            // Every running step sends exactly once (panics included).
            let Ok((i, r)) = done_rx.recv() else { break };
            running -= 1;
            match r {
                Ok(o) => {
                    observe(i, n, &plan.steps[i], Some(&o));
                    outcomes[i] = Some(o);
                }
                Err(e) => {
                    failure.get_or_insert(e);
                }
            }
        }
    });
    if let Some(e) = failure {
        return Err(e);
    }
    Ok(outcomes.into_iter().flatten().collect())
}

/// `RAYON_NUM_THREADS` for each child when `jobs` steps share the machine:
/// the cores divided among them (none set for one job, or when the caller
/// set it).
fn child_threads(jobs: usize) -> Option<usize> {
    if jobs == 1 || std::env::var_os("RAYON_NUM_THREADS").is_some() {
        return None;
    }
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    Some((cores / jobs).max(1))
}

fn run_step(
    step: &Step,
    out: &Path,
    exe: &Path,
    algos: &BTreeSet<String>,
    threads: Option<usize>,
) -> Result<StepOutcome> {
    let span = tracing::info_span!("step", step = %step.id, task = %step.task);
    let _g = span.enter();
    let dir = step.dir(out);
    let planned = step.signature();
    if let Some(done) = read_done(step, out)? {
        if done.command != planned {
            return Err(ExperimentError::PlanMismatch {
                step: step.id.clone(),
                dir,
                found: done.command,
                planned,
            });
        }
        check_settings(step, out, exe)?;
        tracing::info!("done before; skipped");
        return Ok(StepOutcome::Skipped);
    }
    if let Some(a) = step.algo {
        if !algos.contains(a) {
            tracing::warn!(
                algo = a,
                "preco train --algo {a} is not available in this build; skipped"
            );
            return Ok(StepOutcome::Unavailable(a));
        }
    }
    let started = Instant::now();
    let resumed = matches!(step.kind, StepKind::Train | StepKind::Finetune)
        && RESUMABLE_FILES.iter().any(|f| dir.join(f).exists());
    let ran = match step.kind {
        StepKind::Random => {
            std::fs::create_dir_all(&dir).map_err(io("create", &dir))?;
            let r = random_baseline(&step.task, step.seed, step.episodes)?;
            let text = serde_json::to_vec_pretty(&r).map_err(|e| ExperimentError::Format {
                path: dir.join(EVAL_FILE),
                message: e.to_string(),
            })?;
            write_file(&dir.join(EVAL_FILE), &text)?;
            tracing::info!(mean_return = r.mean_return, "random baseline");
            planned.clone()
        }
        _ => {
            if !resumed && dir.exists() {
                // A run that stopped before its first checkpoint starts over.
                std::fs::remove_dir_all(&dir).map_err(io("remove", &dir))?;
            }
            std::fs::create_dir_all(&dir).map_err(io("create", &dir))?;
            if resumed {
                check_settings(step, out, exe)?;
            } else if let Some(settings) = step_settings(step, out, exe) {
                write_file(&dir.join(SETTINGS_FILE), settings.to_string().as_bytes())?;
            }
            let args = Step::render(
                if resumed {
                    &step.resume_args
                } else {
                    &step.args
                },
                out,
            );
            run_child(step, exe, &args, &dir, threads)?;
            format!("preco {}", args.join(" "))
        }
    };
    let seconds = started.elapsed().as_secs_f64();
    let marker = DoneMarker {
        step: step.id.clone(),
        command: planned,
        ran,
        resumed,
        wall_seconds: seconds,
    };
    let text = serde_json::to_vec_pretty(&marker).map_err(|e| ExperimentError::Format {
        path: dir.join(DONE_FILE),
        message: e.to_string(),
    })?;
    write_file(&dir.join(DONE_FILE), &text)?;
    tracing::info!(seconds, resumed, "step done");
    Ok(StepOutcome::Ran { resumed, seconds })
}

/// The settings `exe` gives a train or fine-tune step's command line
/// (`--print-config`); `None` for other steps, or, with a warning, when the
/// build cannot say (one older than `--print-config`).
fn step_settings(step: &Step, out: &Path, exe: &Path) -> Option<serde_json::Value> {
    if !matches!(step.kind, StepKind::Train | StepKind::Finetune) {
        return None;
    }
    let mut args = Step::render(&step.args, out);
    args.push("--print-config".into());
    let why = match Command::new(exe).args(&args).stdin(Stdio::null()).output() {
        Ok(o) if o.status.success() => match serde_json::from_slice(&o.stdout) {
            Ok(v) => return Some(v),
            Err(e) => format!("it printed no JSON ({e})"),
        },
        Ok(o) => String::from_utf8_lossy(&o.stderr).trim().to_string(),
        Err(e) => e.to_string(),
    };
    tracing::warn!(
        "preco {} failed, so the step's settings go unchecked: {why}",
        args.join(" ")
    );
    None
}

/// Refuses a step whose recorded settings ([`SETTINGS_FILE`]) differ from
/// those this build gives its command line: a done step is skipped, and an
/// interrupted one continued, only under the same settings. A step without
/// the file (run by an older build) or a build that cannot say is let
/// through.
fn check_settings(step: &Step, out: &Path, exe: &Path) -> Result<()> {
    let path = step.dir(out).join(SETTINGS_FILE);
    let recorded: serde_json::Value = match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| ExperimentError::Format {
            path: path.clone(),
            message: e.to_string(),
        })?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io("read", &path)(e)),
    };
    let Some(now) = step_settings(step, out, exe) else {
        return Ok(());
    };
    let mut changes = Vec::new();
    differences(&recorded, &now, "", &mut changes);
    if changes.is_empty() {
        return Ok(());
    }
    let n = changes.len();
    changes.truncate(5);
    if n > 5 {
        changes.push(format!("and {} more", n - 5));
    }
    Err(ExperimentError::SettingsChanged {
        step: step.id.clone(),
        dir: step.dir(out),
        changes: changes.join("; "),
    })
}

/// Appends `path: a → b` for each leaf where `a` and `b` differ (objects
/// compared key by key; `(absent)` for a missing key).
fn differences(a: &serde_json::Value, b: &serde_json::Value, path: &str, out: &mut Vec<String>) {
    use serde_json::Value;
    if let (Value::Object(x), Value::Object(y)) = (a, b) {
        let keys: BTreeSet<&String> = x.keys().chain(y.keys()).collect();
        for k in keys {
            let sub = if path.is_empty() {
                k.clone()
            } else {
                format!("{path}.{k}")
            };
            match (x.get(k), y.get(k)) {
                (Some(p), Some(q)) => differences(p, q, &sub, out),
                (p, q) => {
                    let show = |v: Option<&Value>| v.map_or("(absent)".into(), Value::to_string);
                    out.push(format!("{sub}: {} → {}", show(p), show(q)));
                }
            }
        }
    } else if a != b {
        out.push(format!("{path}: {a} → {b}"));
    }
}

fn run_child(
    step: &Step,
    exe: &Path,
    args: &[String],
    dir: &Path,
    threads: Option<usize>,
) -> Result<()> {
    let log_path = dir.join(STEP_LOG);
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .map_err(io("open", &log_path))?;
    let err_log = log.try_clone().map_err(io("open", &log_path))?;
    tracing::info!(command = %format!("preco {}", args.join(" ")), "running");
    let mut cmd = Command::new(exe);
    cmd.args(args).stdin(Stdio::null()).stderr(err_log);
    if let Some(t) = threads {
        cmd.env("RAYON_NUM_THREADS", t.to_string());
    }
    if step.kind == StepKind::ZeroShot {
        let output = cmd
            .stdout(Stdio::piped())
            .output()
            .map_err(io("run", exe))?;
        check_status(step, output.status, &log_path)?;
        let eval = dir.join(crate::exec::EVAL_FILE);
        serde_json::from_slice::<serde_json::Value>(&output.stdout).map_err(|e| {
            ExperimentError::Format {
                path: eval.clone(),
                message: format!("preco eval --json printed no JSON: {e}"),
            }
        })?;
        write_file(&eval, &output.stdout)?;
    } else {
        let status = cmd.stdout(log).status().map_err(io("run", exe))?;
        check_status(step, status, &log_path)?;
    }
    Ok(())
}

fn check_status(step: &Step, status: std::process::ExitStatus, log: &Path) -> Result<()> {
    if status.success() {
        return Ok(());
    }
    Err(ExperimentError::StepFailed {
        step: step.id.clone(),
        status: status.to_string(),
        log: log.to_path_buf(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::budget::Budget;
    use crate::plan::{Method, PlanOptions, Table};
    use std::path::PathBuf;

    fn scratch_plan() -> Plan {
        Plan::new(PlanOptions {
            tables: vec![Table::One],
            budget: Budget::Tiny.spec(),
            seeds: vec![1],
            methods: vec![Method::Scratch, Method::Ga],
            extended: false,
            targets: Some(vec!["Hurdler-v0".into()]),
        })
    }

    #[test]
    fn settings_differences_name_each_changed_or_missing_leaf_by_its_path() {
        let a = serde_json::json!({"algo": "preco", "train": {"ppo": {"lr": 0.5, "clip": 0.1}, "tasks": ["Walker-v0"]}});
        let b = serde_json::json!({"algo": "preco", "train": {"ppo": {"lr": 0.00025, "clip": 0.1, "value_clip": "off"}, "tasks": ["Walker-v0"]}});
        let mut d = Vec::new();
        differences(&a, &b, "", &mut d);
        assert_eq!(
            d,
            [
                "train.ppo.lr: 0.5 → 0.00025",
                "train.ppo.value_clip: (absent) → \"off\""
            ]
        );
        d.clear();
        differences(&a, &a, "", &mut d);
        assert!(d.is_empty());
        differences(
            &serde_json::json!([1, 2]),
            &serde_json::json!([1]),
            "tasks",
            &mut d,
        );
        assert_eq!(d, ["tasks: [1,2] → [1]"]);
    }

    #[test]
    fn a_failing_step_stops_the_plan_naming_the_step_and_its_log() {
        let out = std::env::temp_dir().join(format!("preco-exp-fail-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let plan = scratch_plan();
        let mut seen = Vec::new();
        let e = run_plan(
            &plan,
            &out,
            Path::new("/bin/false"),
            &BTreeSet::new(),
            1,
            |k, _, s, o| seen.push((k, s.id.clone(), o.cloned())),
        )
        .unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("step seed1/scratch/Hurdler-v0 failed") && text.contains("step.log"),
            "{text}"
        );
        assert!(!out
            .join("seed1/scratch/Hurdler-v0")
            .join(DONE_FILE)
            .exists());
        // The GA step after it never started.
        assert_eq!(seen.len(), 1);
        std::fs::remove_dir_all(&out).unwrap();
    }

    #[test]
    fn a_step_done_by_another_command_line_is_refused_and_a_missing_algo_is_skipped() {
        let out = std::env::temp_dir().join(format!("preco-exp-mismatch-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let plan = scratch_plan();
        let marker = DoneMarker {
            step: plan.steps[0].id.clone(),
            command: "preco train --iterations 999".into(),
            ran: String::new(),
            resumed: false,
            wall_seconds: 1.0,
        };
        write_file(
            &plan.steps[0].dir(&out).join(DONE_FILE),
            &serde_json::to_vec(&marker).unwrap(),
        )
        .unwrap();
        let e = run_plan(
            &plan,
            &out,
            Path::new("/bin/false"),
            &BTreeSet::new(),
            1,
            |_, _, _, _| {},
        )
        .unwrap_err();
        assert!(matches!(e, ExperimentError::PlanMismatch { .. }), "{e}");
        assert!(e.to_string().contains("--iterations 999"), "{e}");
        // Done as planned: skipped; GA without `--algo ga`: not available.
        let marker = DoneMarker {
            command: plan.steps[0].signature(),
            ..marker
        };
        write_file(
            &plan.steps[0].dir(&out).join(DONE_FILE),
            &serde_json::to_vec(&marker).unwrap(),
        )
        .unwrap();
        let o = run_plan(
            &plan,
            &out,
            Path::new("/bin/false"),
            &BTreeSet::new(),
            1,
            |_, _, _, _| {},
        )
        .unwrap();
        assert_eq!(
            o,
            vec![StepOutcome::Skipped, StepOutcome::Unavailable("ga")]
        );
        std::fs::remove_dir_all(&out).unwrap();
    }

    /// A stand-in `preco` that logs `start DIR` and `end DIR` (its `--out`)
    /// around a half-second sleep.
    fn logging_exe(dir: &Path) -> (PathBuf, PathBuf) {
        use std::os::unix::fs::PermissionsExt;
        let log = dir.join("calls.log");
        let exe = dir.join("fake-preco");
        let script = format!(
            "#!/bin/sh\nout=\"\"; prev=\"\"\nfor a in \"$@\"; do [ \"$prev\" = --out ] && out=\"$a\"; prev=\"$a\"; done\n\
             for a in \"$@\"; do [ \"$a\" = --print-config ] && {{ echo '{{}}'; exit 0; }}; done\n\
             echo \"start $out\" >> '{0}'\nsleep 0.5\necho \"end $out\" >> '{0}'\n",
            log.display()
        );
        std::fs::write(&exe, script).unwrap();
        std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755)).unwrap();
        (exe, log)
    }

    #[test]
    fn two_jobs_overlap_independent_steps_and_start_a_fine_tune_only_after_its_pre_training() {
        let root = std::env::temp_dir().join(format!("preco-exp-jobs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let (exe, log) = logging_exe(&root);
        let plan = Plan::new(PlanOptions {
            tables: vec![Table::One],
            budget: Budget::Tiny.spec(),
            seeds: vec![1],
            methods: vec![Method::Preco, Method::Scratch],
            extended: false,
            targets: Some(vec!["Hurdler-v0".into()]),
        });
        let ids: Vec<&str> = plan.steps.iter().map(|s| s.id.as_str()).collect();
        assert_eq!(
            ids,
            [
                "seed1/preco/pretrain",
                "seed1/preco/Hurdler-v0",
                "seed1/scratch/Hurdler-v0"
            ]
        );
        let out = root.join("out");
        let order = |jobs: usize| {
            let _ = std::fs::remove_dir_all(&out);
            let _ = std::fs::remove_file(&log);
            let o = run_plan(&plan, &out, &exe, &BTreeSet::new(), jobs, |_, _, _, _| {}).unwrap();
            assert_eq!(o.len(), 3);
            assert!(o
                .iter()
                .all(|x| matches!(x, StepOutcome::Ran { resumed: false, .. })));
            assert!(plan
                .steps
                .iter()
                .all(|s| s.dir(&out).join(DONE_FILE).exists()));
            let text = std::fs::read_to_string(&log).unwrap();
            let rel = format!("{}/", out.display());
            text.lines()
                .map(|l| l.replace(&rel, ""))
                .collect::<Vec<_>>()
        };
        let at = |lines: &[String], l: &str| lines.iter().position(|x| x == l).unwrap();
        let two = order(2);
        // The scratch run needs nothing: it runs beside the pre-training.
        assert!(
            at(&two, "start seed1/scratch/Hurdler-v0") < at(&two, "end seed1/preco/pretrain"),
            "{two:?}"
        );
        assert!(
            at(&two, "start seed1/preco/Hurdler-v0") > at(&two, "end seed1/preco/pretrain"),
            "{two:?}"
        );
        // One job: plan order, one step at a time.
        let one = order(1);
        let sequential: Vec<String> = ids
            .iter()
            .flat_map(|id| [format!("start {id}"), format!("end {id}")])
            .collect();
        assert_eq!(one, sequential);
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn the_algo_values_are_read_from_the_help_text_of_the_algo_option_only() {
        let help = "Options:\n      --tasks <TASKS>\n          tasks [default: ga]\n      --algo <ALGO>\n          Which co-design algorithm\n\n          Possible values:\n          - preco:     PreCo\n          - preco-sep: PreCo-Sep\n          - meco:      MeCo (Reptile)\n\n          [default: preco]\n\n      --preset <PRESET>\n          cuco\n";
        let a = parse_algos(help);
        assert!(a.contains("meco") && a.contains("preco-sep") && a.contains("preco"));
        assert!(!a.contains("ga") && !a.contains("cuco"), "{a:?}");
        let short =
            "  --algo <ALGO>  [default: preco] [possible values: preco, ga]\n  --out <OUT>\n";
        assert!(parse_algos(short).contains("ga"));
        assert!(parse_algos("  --tasks <T>  meco\n").is_empty());
    }
}
