//! `preco bench cluster`: the same small job embedded (`preco train`'s
//! loop in this process) and as a loopback cluster (coordinator, learner and
//! N actors as child processes), in one invocation, so the ratio is measured
//! on the same machine at the same time.

use crate::client_cmd::connect;
use crate::node_cmd::terminate;
use crate::train_cmd::split_tasks;
use anyhow::{bail, Context, Result};
use preco_coordinator::store::JobKind;
use preco_coordinator::wire::{is_terminal, spec_to_wire};
use preco_coordinator::{Preset, RunSpec, Trainer};
use preco_proto::v1;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// What to run.
#[derive(Debug, Clone)]
pub struct ClusterBench {
    /// Actor processes.
    pub actors: usize,
    /// Tasks.
    pub tasks: String,
    /// Iterations.
    pub iterations: usize,
    /// Steps per task per iteration.
    pub steps_per_task: usize,
    /// Shards per task.
    pub shards_per_task: usize,
    /// Policy lag (0: synchronous).
    pub max_policy_lag: usize,
    /// Embedded/cluster pairs (alternating); the median ratio is reported.
    pub repeats: usize,
    /// Print JSON.
    pub json: bool,
}

struct Children(Vec<Child>);

impl Drop for Children {
    fn drop(&mut self) {
        for c in &self.0 {
            terminate(c.id());
        }
        for c in &mut self.0 {
            let _ = c.wait();
        }
    }
}

fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// Starts `preco args...`; for a server, waits for the address it announces.
fn spawn(dir: &Path, name: &str, args: &[String], server: bool) -> Result<(Child, Option<String>)> {
    let log = std::fs::File::create(dir.join(format!("{name}.log")))?;
    let mut child = Command::new(std::env::current_exe()?)
        .args(args)
        // This process set RAYON_NUM_THREADS=1 for candle's products (D18);
        // children size their own pools as this one was sized.
        .env(
            "RAYON_NUM_THREADS",
            rayon::current_num_threads().to_string(),
        )
        .stdout(Stdio::piped())
        .stderr(log)
        .spawn()
        .with_context(|| format!("starting the {name}"))?;
    if !server {
        return Ok((child, None));
    }
    let out = child.stdout.take().context("stdout")?;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut lines = BufReader::new(out).lines();
        if let Some(Ok(line)) = lines.next() {
            let _ = tx.send(line);
        }
        for _ in lines {}
    });
    let line = rx.recv_timeout(Duration::from_secs(30)).with_context(|| {
        format!(
            "the {name} did not start (see {}/{name}.log)",
            dir.display()
        )
    })?;
    let addr = line.rsplit(' ').next().unwrap_or_default().to_string();
    Ok((child, Some(addr)))
}

/// Seconds per iteration from a metrics.csv: the wall-clock time between
/// the first and the last iteration's end, over the iterations between.
fn seconds_per_iteration(metrics: &Path) -> Result<f64> {
    let text = std::fs::read_to_string(metrics)
        .with_context(|| format!("{}: cannot read", metrics.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = header
        .iter()
        .position(|c| *c == "wall_seconds")
        .context("metrics.csv has no wall_seconds")?;
    let walls: Vec<f64> = lines
        .filter_map(|l| l.split(',').nth(col)?.parse().ok())
        .collect();
    if walls.len() < 2 {
        bail!("{}: fewer than 2 iterations", metrics.display());
    }
    Ok((walls[walls.len() - 1] - walls[0]) / (walls.len() - 1) as f64)
}

/// A counter or a histogram's (sum, count) from a Prometheus text page.
fn scrape(addr: &str, name: &str) -> Result<f64> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr)?;
    s.set_read_timeout(Some(Duration::from_secs(3)))?;
    write!(s, "GET /metrics HTTP/1.0\r\nHost: {addr}\r\n\r\n")?;
    let mut body = String::new();
    s.read_to_string(&mut body)?;
    Ok(body
        .lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let (key, value) = l.rsplit_once(' ')?;
            let metric = key.split('{').next()?;
            (metric == name)
                .then(|| value.parse::<f64>().ok())
                .flatten()
        })
        .sum())
}

pub fn bench_cluster(b: ClusterBench) -> Result<()> {
    let dir = std::env::temp_dir().join(format!("preco-bench-cluster-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let spec = RunSpec {
        tasks: split_tasks(&b.tasks),
        preset: Preset::Small,
        iterations: Some(b.iterations),
        steps_per_task: Some(b.steps_per_task),
        shards_per_task: Some(b.shards_per_task),
        max_policy_lag: Some(b.max_policy_lag),
        eval_interval: Some(b.iterations * 10),
        checkpoint_interval: Some(b.iterations * 10),
        seed: Some(1),
        ..RunSpec::default()
    };
    // The same job on a loopback cluster.
    let lease = "3000".to_string();
    let mut children = Children(Vec::new());
    let (c, addr) = spawn(
        &dir,
        "coordinator",
        &[
            "coordinator".into(),
            "--listen".into(),
            "127.0.0.1:0".into(),
            "--store".into(),
            dir.join("store/jobs.redb").display().to_string(),
            "--lease-ms".into(),
            lease,
        ],
        true,
    )?;
    children.0.push(c);
    let coordinator = addr.context("coordinator address")?;
    let learner_metrics = format!("127.0.0.1:{}", free_port()?);
    let (c, _) = spawn(
        &dir,
        "learner",
        &[
            "learner".into(),
            "--coordinator".into(),
            coordinator.clone(),
            "--listen".into(),
            "127.0.0.1:0".into(),
            "--data".into(),
            dir.join("learner").display().to_string(),
            "--metrics".into(),
            learner_metrics.clone(),
        ],
        true,
    )?;
    children.0.push(c);
    let mut actor_metrics = Vec::new();
    for i in 0..b.actors {
        let m = format!("127.0.0.1:{}", free_port()?);
        let (c, _) = spawn(
            &dir,
            &format!("actor{i}"),
            &[
                "actor".into(),
                "--coordinator".into(),
                coordinator.clone(),
                "--actor-id".into(),
                format!("actor-{i}"),
                "--metrics".into(),
                m.clone(),
            ],
            false,
        )?;
        children.0.push(c);
        actor_metrics.push(m);
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    // Embedded and cluster runs alternate, so both see the same machine.
    let mut pairs: Vec<(f64, f64)> = Vec::new();
    let (mut embedded_wall, mut cluster_wall, mut same) = (0.0, 0.0, true);
    for r in 0..b.repeats.max(1) {
        let embedded_dir = dir.join(format!("embedded{r}"));
        let t = Instant::now();
        let mut trainer = Trainer::new(spec.to_config(None), embedded_dir.clone())?;
        trainer.run(|_| {})?;
        embedded_wall += t.elapsed().as_secs_f64();
        drop(trainer);
        let embedded_spi = seconds_per_iteration(&embedded_dir.join("metrics.csv"))?;
        let (job_id, wall) = rt.block_on(run_job(&coordinator, &spec))?;
        cluster_wall += wall;
        let job_dir: PathBuf = dir.join("learner/jobs").join(&job_id);
        let cluster_spi = seconds_per_iteration(&job_dir.join("metrics.csv"))?;
        same &= std::fs::read(embedded_dir.join("policy.safetensors"))?
            == std::fs::read(job_dir.join("policy.safetensors"))?;
        pairs.push((embedded_spi, cluster_spi));
    }
    drop(rt);
    let n = pairs.len() as f64;
    let batch_bytes = scrape(&learner_metrics, "preco_learner_batch_bytes_total")? / n;
    let (mut pull_sum, mut pull_count) = (0.0, 0.0);
    for m in &actor_metrics {
        pull_sum += scrape(m, "preco_actor_weight_pull_seconds_sum")?;
        pull_count += scrape(m, "preco_actor_weight_pull_seconds_count")?;
    }
    let weights_bytes = std::fs::metadata(dir.join("embedded0/policy.safetensors"))?.len();
    drop(children);
    let mut ratios: Vec<f64> = pairs.iter().map(|(e, c)| c / e).collect();
    ratios.sort_by(f64::total_cmp);
    let ratio = ratios[ratios.len() / 2];
    let embedded_spi = pairs.iter().map(|p| p.0).sum::<f64>() / n;
    let cluster_spi = pairs.iter().map(|p| p.1).sum::<f64>() / n;
    let result = serde_json::json!({
        "actors": b.actors,
        "tasks": b.tasks,
        "iterations": b.iterations,
        "steps_per_task": b.steps_per_task,
        "shards_per_task": b.shards_per_task,
        "max_policy_lag": b.max_policy_lag,
        "embedded_seconds_per_iteration": embedded_spi,
        "cluster_seconds_per_iteration": cluster_spi,
        "overhead_ratio": ratio,
        "embedded_wall_seconds": embedded_wall / n,
        "cluster_wall_seconds": cluster_wall / n,
        "repeats": pairs.len(),
        "overhead_ratios": ratios,
        "trajectory_bytes_per_iteration": batch_bytes / b.iterations as f64,
        "trajectory_mb_per_second": batch_bytes / 1e6 / (cluster_spi * b.iterations as f64),
        "weights_bytes": weights_bytes,
        "weight_pull_seconds_mean": if pull_count > 0.0 { pull_sum / pull_count } else { f64::NAN },
        "byte_identical": same,
    });
    let _ = std::fs::remove_dir_all(&dir);
    if b.json {
        println!("{result}");
    } else {
        println!(
            "{} actors, {} × {} steps, {} iterations, {} pairs: embedded {:.3} s/iteration, cluster {:.3} s/iteration, overhead ratio {:.3} (median; each pair {:?})",
            b.actors, b.tasks, b.steps_per_task, b.iterations, pairs.len(), embedded_spi, cluster_spi, ratio, ratios
        );
        println!(
            "trajectories {:.1} MB/iteration ({:.1} MB/s), weights {} bytes pulled in {:.2} ms on average; final weights byte-identical: {same}",
            batch_bytes / 1e6 / b.iterations as f64,
            result["trajectory_mb_per_second"].as_f64().unwrap_or(f64::NAN),
            weights_bytes,
            result["weight_pull_seconds_mean"].as_f64().unwrap_or(f64::NAN) * 1e3,
        );
    }
    if !same {
        bail!("the cluster's weights differ from the embedded run's");
    }
    Ok(())
}

/// Submits the bench job to the cluster and waits for it: (job id, seconds).
async fn run_job(coordinator: &str, spec: &RunSpec) -> Result<(String, f64)> {
    let mut client = connect(coordinator, &Default::default()).await?;
    let t = Instant::now();
    let job = client
        .submit_job(v1::SubmitJobRequest {
            spec: Some(spec_to_wire(JobKind::Pretrain, spec, None)),
        })
        .await
        .map_err(|s| anyhow::anyhow!("submit: {}", s.message()))?
        .into_inner();
    loop {
        let j = client
            .get_job(v1::GetJobRequest {
                job_id: job.job_id.clone(),
            })
            .await
            .map_err(|s| anyhow::anyhow!("get: {}", s.message()))?
            .into_inner();
        if is_terminal(j.state) {
            if j.state != v1::JobState::Succeeded as i32 {
                bail!("the cluster job ended {}: {}", j.state, j.error);
            }
            return Ok((job.job_id, t.elapsed().as_secs_f64()));
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}
