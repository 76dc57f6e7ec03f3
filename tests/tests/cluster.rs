//! The service end to end: real coordinator, learner and actor processes on
//! loopback. A job's weights are the same bytes as `preco train` with the
//! same settings — undisturbed, through a killed actor, a killed learner and
//! a killed coordinator.

use preco_system_tests::{
    embedded, metrics_without_timings, read, start_coordinator, wait_for, Cluster,
};
use std::time::Duration;

/// A small 2-task job, as `preco train` / `preco submit` flags.
fn job_flags(iterations: &str, steps: &str) -> Vec<String> {
    [
        "--tasks",
        "Walker-v0,UpStepper-v0",
        "--iterations",
        iterations,
        "--steps-per-task",
        steps,
        "--envs-per-task",
        "4",
        "--layers",
        "1",
        "--d-model",
        "32",
        "--d-ff",
        "64",
        "--eval-interval",
        "2",
        "--checkpoint-interval",
        "1",
        "--seed",
        "3",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

fn submit(c: &Cluster, kind: &str, flags: &[String]) -> String {
    let mut args: Vec<&str> = vec!["submit", kind];
    args.extend(flags.iter().map(String::as_str));
    let (code, out, err) = c.client(&args);
    assert_eq!(code, 0, "submit failed: {err}");
    out.trim().to_string()
}

fn watch(c: &Cluster, job: &str) {
    let (code, _, err) = c.client(&["jobs", "watch", job]);
    assert_eq!(code, 0, "job {job} did not succeed: {err}");
}

fn iteration(c: &Cluster, job: &str) -> u64 {
    c.job(job)["iteration"].as_u64().unwrap_or(0)
}

/// Waits for `job` to reach iteration `at`, then SIGKILLs the learner and
/// starts a new one on the same data folder.
fn restart_learner_at(c: &mut Cluster, job: &str, at: u64) {
    wait_for(&format!("iteration {at}"), Duration::from_secs(180), || {
        iteration(c, job) >= at
    });
    if let Some(l) = c.learner.as_mut() {
        l.kill();
    }
    c.start_learner();
}

/// Fetches `job` and checks it against `preco train` with the same flags
/// (weights bytes and metrics); the fetched folder.
fn assert_same_as_preco_train(c: &Cluster, job: &str, flags: &[String]) -> std::path::PathBuf {
    let fetched = c.fetch(job);
    let args: Vec<&str> = flags.iter().map(String::as_str).collect();
    let reference = embedded(&c.dir, "embedded", &args);
    assert_same_run(&reference, &fetched);
    fetched
}

fn assert_same_run(embedded_dir: &std::path::Path, fetched: &std::path::Path) {
    assert!(
        read(&embedded_dir.join("policy.safetensors")) == read(&fetched.join("policy.safetensors")),
        "policy.safetensors differs from preco train's"
    );
    assert_eq!(
        metrics_without_timings(&embedded_dir.join("metrics.csv")),
        metrics_without_timings(&fetched.join("metrics.csv")),
        "metrics differ from preco train's"
    );
}

#[test]
fn a_cluster_job_gives_the_same_bytes_and_metrics_as_preco_train() {
    let c = Cluster::start("same-bytes", 2);
    let flags = job_flags("3", "128");
    let job = submit(&c, "pretrain", &flags);
    watch(&c, &job);
    let fetched = assert_same_as_preco_train(&c, &job, &flags);
    let shown = c.job(&job);
    assert_eq!(shown["state"], "succeeded");
    assert_eq!(shown["iteration"], 3);
    // What the coordinator kept of the learner's reports is the job's
    // metrics.csv, byte for byte, timings included (decisions D58).
    let (code, history, err) = c.client(&["jobs", "history", &job]);
    assert_eq!(code, 0, "jobs history failed: {err}");
    assert_eq!(
        history,
        String::from_utf8_lossy(&read(&fetched.join("metrics.csv"))),
        "the reported history differs from the job's metrics.csv"
    );
    let (code, evaluations, err) = c.client(&["jobs", "history", &job, "--evaluations"]);
    assert_eq!(code, 0, "jobs history --evaluations failed: {err}");
    let iterations: Vec<u64> = evaluations
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("a JSON line");
            assert!(v["tasks"]["Walker-v0"].is_f64(), "{l}");
            v["iteration"].as_u64().expect("iteration")
        })
        .collect();
    assert_eq!(
        iterations,
        [0, 2],
        "an evaluation every 2 iterations from the first"
    );
    // Every process stops cleanly on SIGTERM.
    let mut c = c;
    let mut all: Vec<&mut preco_system_tests::Proc> = c.actors.iter_mut().collect();
    all.extend(c.learner.as_mut());
    all.push(&mut c.coordinator);
    for p in all {
        let name = p.name.clone();
        let status = p.terminate(Duration::from_secs(15));
        assert!(
            status.is_some_and(|s| s.success()),
            "{name} did not exit cleanly on SIGTERM: {status:?}"
        );
    }
}

#[test]
fn a_lagged_cluster_job_gives_the_same_bytes_as_a_lagged_preco_train() {
    let mut c = Cluster::start("lagged", 2);
    let mut flags = job_flags("6", "128");
    flags.extend(["--max-policy-lag".to_string(), "1".to_string()]);
    // The empty-material floor (decisions D60) travels to the actors, who
    // sample iteration j's designs under iteration j's floor while acting
    // with the weights of j − 1; it ends at iteration 4, after the restart.
    flags.extend(["--empty-floor", "0.3", "--empty-floor-iterations", "4"].map(String::from));
    let job = submit(&c, "pretrain", &flags);
    // A restart in a lagged run resumes with the weights its next
    // iteration was opened with (kept in the checkpoint).
    restart_learner_at(&mut c, &job, 3);
    watch(&c, &job);
    let fetched = assert_same_as_preco_train(&c, &job, &flags);
    let metrics = std::fs::read_to_string(fetched.join("metrics.csv")).unwrap_or_default();
    let header: Vec<&str> = metrics
        .lines()
        .next()
        .unwrap_or_default()
        .split(',')
        .collect();
    let col = header
        .iter()
        .position(|h| *h == "policy_lag")
        .expect("policy_lag column");
    let lags: Vec<&str> = metrics
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(col).unwrap_or(""))
        .collect();
    assert_eq!(lags, ["0", "1", "1", "1", "1", "1"]);
}

#[test]
fn an_actor_killed_mid_job_loses_nothing() {
    let mut c = Cluster::start("actor-kill", 2);
    let mut flags = job_flags("10", "256");
    // Bodies living two episodes (decisions D55): from iteration 8 (512
    // steps per environment) the actors run held episodes, which the
    // replacement actor must rebuild from the checkpoint.
    flags.extend(["--design-baseline", "episode", "--body-episodes", "2"].map(String::from));
    let job = submit(&c, "pretrain", &flags);
    wait_for("iteration 8", Duration::from_secs(300), || {
        iteration(&c, &job) >= 8
    });
    c.actors[0].kill();
    watch(&c, &job);
    assert_same_as_preco_train(&c, &job, &flags);
    let log = std::fs::read_to_string(&c.coordinator.log).unwrap_or_default();
    assert!(
        log.contains("actor lease expired"),
        "the coordinator never saw the actor go"
    );
}

#[test]
fn a_learner_killed_and_restarted_resumes_to_the_same_bytes() {
    let mut c = Cluster::start("learner-kill", 2);
    let mut flags = job_flags("10", "256");
    // Bodies judged by whole episodes (decisions D51): the learner's open
    // episodes, which span iterations, survive its restart.
    flags.extend(["--design-baseline", "episode"].map(String::from));
    let job = submit(&c, "pretrain", &flags);
    restart_learner_at(&mut c, &job, 3);
    watch(&c, &job);
    assert_same_as_preco_train(&c, &job, &flags);
    let learner_log = c
        .learner
        .as_ref()
        .map(|l| l.log.clone())
        .unwrap_or_default();
    let log = std::fs::read_to_string(learner_log).unwrap_or_default();
    assert!(
        log.contains("resuming from the checkpoint"),
        "the learner did not resume"
    );
}

#[test]
fn a_coordinator_killed_and_restarted_keeps_the_job_and_completes_it() {
    let mut c = Cluster::start("coordinator-kill", 2);
    let flags = job_flags("8", "256");
    let job = submit(&c, "pretrain", &flags);
    wait_for("iteration 2", Duration::from_secs(120), || {
        iteration(&c, &job) >= 2
    });
    let addr = c.addr();
    c.coordinator.kill();
    std::thread::sleep(Duration::from_millis(1500));
    c.coordinator = start_coordinator(&c.dir, &addr, c.lease_ms);
    assert_eq!(c.addr(), addr);
    watch(&c, &job);
    assert_same_as_preco_train(&c, &job, &flags);
}

#[test]
fn finetune_and_evaluate_jobs_run_from_a_finished_job() {
    let c = Cluster::start("finetune", 2);
    let pretrain = submit(&c, "pretrain", &job_flags("2", "128"));
    watch(&c, &pretrain);
    // Fine-tune on a task the pre-training never saw.
    let mut ft = job_flags("2", "128");
    ft[1] = "BridgeWalker-v0".into();
    ft.extend(["--from-job".to_string(), pretrain.clone()]);
    let finetune = submit(&c, "finetune", &ft);
    watch(&c, &finetune);
    let fetched = c.fetch(&finetune);
    for f in [
        "policy.safetensors",
        "policy.json",
        "metrics.csv",
        "checkpoint.safetensors",
        "best_design.json",
    ] {
        assert!(fetched.join(f).exists(), "fine-tune job has no {f}");
    }
    let rows = std::fs::read_to_string(fetched.join("metrics.csv")).unwrap_or_default();
    assert_eq!(rows.lines().count(), 3, "two iterations of metrics");
    assert!(rows.contains("eval/BridgeWalker-v0"));
    // `preco finetune` from the fetched pre-training runs the same code:
    // the same bytes and metrics as the job.
    let source = c.fetch(&pretrain);
    let embedded_ft = c.dir.join("embedded-finetune");
    let mut args: Vec<String> = vec![
        "finetune".into(),
        "--quiet".into(),
        "--from".into(),
        source.display().to_string(),
        "--task".into(),
        "BridgeWalker-v0".into(),
        "--out".into(),
        embedded_ft.display().to_string(),
    ];
    // The job's flags but its tasks (--tasks, value) and network.
    let network = ["--tasks", "--layers", "--d-model", "--d-ff"];
    let flags = job_flags("2", "128");
    for pair in flags.chunks(2) {
        if !network.contains(&pair[0].as_str()) {
            args.extend(pair.iter().cloned());
        }
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let (code, _, err) = preco_system_tests::run(&args, Duration::from_secs(240));
    assert_eq!(code, 0, "preco finetune failed: {err}");
    assert_same_run(&embedded_ft, &fetched);
    // Evaluate the pre-trained policy on a trained and an unseen task.
    let evaluate = submit(
        &c,
        "evaluate",
        &["--tasks", "Walker-v0,Hurdler-v0", "--from-job", &pretrain]
            .iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>(),
    );
    watch(&c, &evaluate);
    let fetched = c.fetch(&evaluate);
    let eval: serde_json::Value =
        serde_json::from_slice(&read(&fetched.join("evaluation.json"))).expect("evaluation JSON");
    let results = eval["results"].as_array().cloned().unwrap_or_default();
    assert_eq!(results.len(), 2);
    assert_eq!(results[1]["task"], "Hurdler-v0");
    assert!(results.iter().all(|r| r["return"].is_number()));
    // Its history holds that evaluation, task by task.
    let (code, out, err) = c.client(&["jobs", "history", &evaluate, "--evaluations"]);
    assert_eq!(code, 0, "jobs history --evaluations failed: {err}");
    let reported: serde_json::Value = serde_json::from_str(out.trim()).expect("one JSON line");
    for r in &results {
        let task = r["task"].as_str().unwrap_or_default();
        assert_eq!(reported["tasks"][task], r["return"], "{out}");
    }
    // A fine-tune from a job that does not exist is refused, naming the field.
    let (code, _, err) = c.client(&[
        "submit",
        "finetune",
        "--tasks",
        "Walker-v0",
        "--from-job",
        "job-999999",
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("from_job"), "{err}");
}

#[test]
fn a_job_with_split_tasks_gives_the_same_bytes_as_preco_train_with_the_same_shards() {
    let c = Cluster::start("shards", 3);
    let mut flags = job_flags("3", "128");
    // The design MDP's option travels to the actors too (decisions D44): an
    // actor ending the episodes the learner's evaluation repairs would give
    // other metrics.
    flags.extend(["--invalid-design", "keep-largest-part"].map(String::from));
    // And the learner's held design rows (decisions D46) live in the learner
    // node as in `preco train`'s.
    flags.extend(["--design-batch-iterations", "2"].map(String::from));
    // The population baseline (decisions D47) travels in the job spec.
    flags.extend(["--design-baseline", "population"].map(String::from));
    flags.extend(["--shards-per-task".to_string(), "2".to_string()]);
    let job = submit(&c, "pretrain", &flags);
    watch(&c, &job);
    let fetched = assert_same_as_preco_train(&c, &job, &flags);
    // Splitting changes the random streams, so it is a different run.
    let args: Vec<&str> = flags.iter().map(String::as_str).collect();
    let unsplit = embedded(&c.dir, "unsplit", &args[..args.len() - 2]);
    assert!(read(&unsplit.join("policy.safetensors")) != read(&fetched.join("policy.safetensors")));
}

#[test]
fn a_cuco_job_runs_its_curriculum_on_the_actors_to_preco_trains_bytes_through_a_learner_restart() {
    let mut c = Cluster::start("cuco", 2);
    let mut flags = job_flags("5", "128");
    flags.extend(["--algo", "cuco", "--stage-iterations", "2,3"].map(String::from));
    let job = submit(&c, "pretrain", &flags);
    // Into the 5×5 stage, whose episodes start from the 3×3 stage's bodies
    // (decisions D30): the actors get them with the stage (D48).
    restart_learner_at(&mut c, &job, 3);
    watch(&c, &job);
    let fetched = assert_same_as_preco_train(&c, &job, &flags);
    assert_eq!(c.job(&job)["iteration"], 5);
    for f in ["cuco.json", "checkpoint.safetensors", "best_design.json"] {
        assert!(fetched.join(f).exists(), "the cuco job has no {f}");
    }
    let last: serde_json::Value =
        serde_json::from_slice(&read(&fetched.join("train_config.json"))).expect("config JSON");
    assert_eq!(last["width"], 5);
    let canvases = last["nca_design"]["initial_designs"]
        .as_object()
        .cloned()
        .unwrap_or_default();
    assert_eq!(canvases.len(), 2, "each task starts from its 3×3 body");
    // A fine-tune job from it keeps designing in CuCo's MDP on its actors:
    // the same bytes as `preco finetune` from the fetched run.
    let ft = [
        "--tasks",
        "BridgeWalker-v0",
        "--iterations",
        "2",
        "--steps-per-task",
        "128",
        "--envs-per-task",
        "4",
        "--eval-interval",
        "2",
        "--seed",
        "3",
    ]
    .map(String::from);
    let mut submitted = ft.to_vec();
    submitted.extend(["--from-job".to_string(), job.clone()]);
    let finetune = submit(&c, "finetune", &submitted);
    watch(&c, &finetune);
    let fetched_ft = c.fetch(&finetune);
    let embedded_ft = c.dir.join("embedded-cuco-finetune");
    let mut args: Vec<String> = [
        "finetune",
        "--quiet",
        "--from",
        &fetched.display().to_string(),
        "--task",
        "BridgeWalker-v0",
        "--out",
        &embedded_ft.display().to_string(),
    ]
    .map(String::from)
    .to_vec();
    args.extend(ft[2..].iter().cloned());
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let (code, _, err) = preco_system_tests::run(&args, Duration::from_secs(240));
    assert_eq!(code, 0, "preco finetune failed: {err}");
    assert_same_run(&embedded_ft, &fetched_ft);
}
