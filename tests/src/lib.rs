//! A harness for tests that start real `preco` processes on loopback: free
//! ports (every server binds port 0 and announces its address), bounded
//! waits, and processes that are killed when the test ends, pass or fail.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The `preco` binary of this build (beside the test executable's folder).
pub fn preco_bin() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target profile folder");
    let bin = dir.join(format!("preco{}", std::env::consts::EXE_SUFFIX));
    assert!(
        bin.exists(),
        "{} is missing: build it first (cargo test --workspace builds it)",
        bin.display()
    );
    bin
}

/// A fresh scratch folder for one test.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("preco-system-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch folder");
    d
}

/// A running `preco` process; killed on drop.
pub struct Proc {
    /// What it is (for messages).
    pub name: String,
    child: Option<Child>,
    /// The address it announced (servers only).
    pub addr: Option<String>,
    /// Its log file (stderr).
    pub log: PathBuf,
}

impl Proc {
    /// Starts `preco args...`, logging stderr to `dir/name.log`; servers
    /// (`listen` true) are waited for until they announce their address.
    pub fn start(dir: &Path, name: &str, args: &[&str], listen: bool) -> Proc {
        let log = dir.join(format!("{name}.log"));
        let err = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .expect("log file");
        let mut child = Command::new(preco_bin())
            .args(args)
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name}: {e}"));
        let mut addr = None;
        if listen {
            let out = child.stdout.take().expect("stdout");
            let (tx, rx) = std::sync::mpsc::channel();
            std::thread::spawn(move || {
                let mut lines = BufReader::new(out).lines();
                if let Some(Ok(line)) = lines.next() {
                    let _ = tx.send(line);
                }
                for _ in lines {}
            });
            let line = rx
                .recv_timeout(Duration::from_secs(30))
                .unwrap_or_else(|_| {
                    panic!("{name} did not announce its address; see {}", log.display())
                });
            addr = Some(
                line.rsplit(' ')
                    .next()
                    .expect("address in the first line")
                    .to_string(),
            );
        }
        Proc {
            name: name.into(),
            child: Some(child),
            addr,
            log,
        }
    }

    /// The announced address.
    pub fn addr(&self) -> &str {
        self.addr.as_deref().expect("a server process")
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// SIGKILL, and wait for it.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM, then wait (at most `timeout`) for a clean exit; its status.
    pub fn terminate(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let mut c = self.child.take()?;
        let _ = Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status();
        let start = Instant::now();
        loop {
            if let Ok(Some(s)) = c.try_wait() {
                return Some(s);
            }
            if start.elapsed() > timeout {
                let _ = c.kill();
                let _ = c.wait();
                return None;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Runs `preco args...` to completion (at most `timeout`); (status, stdout,
/// stderr).
pub fn run(args: &[&str], timeout: Duration) -> (i32, String, String) {
    let mut child = Command::new(preco_bin())
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("preco");
    let start = Instant::now();
    loop {
        if let Ok(Some(_)) = child.try_wait() {
            break;
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            panic!("preco {} ran past {timeout:?}", args.join(" "));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().expect("output");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Polls `check` every 100 ms until it is true; panics after `timeout`.
pub fn wait_for(what: &str, timeout: Duration, mut check: impl FnMut() -> bool) {
    let start = Instant::now();
    while !check() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A coordinator, a learner and `actors` actors on loopback.
pub struct Cluster {
    /// Scratch folder.
    pub dir: PathBuf,
    /// The coordinator.
    pub coordinator: Proc,
    /// The learner.
    pub learner: Option<Proc>,
    /// The actors.
    pub actors: Vec<Proc>,
    /// Lease in milliseconds.
    pub lease_ms: u64,
    /// Extra flags of each role and of clients.
    pub flags: NodeFlags,
}

/// Extra flags per role (TLS and token settings, limits).
#[derive(Clone, Debug, Default)]
pub struct NodeFlags {
    /// The coordinator's.
    pub coordinator: Vec<String>,
    /// The learner's.
    pub learner: Vec<String>,
    /// Each actor's.
    pub actor: Vec<String>,
    /// Every client command's (`preco submit`, `preco jobs`).
    pub client: Vec<String>,
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

impl Cluster {
    /// Starts the cluster (lease 1 s, so lost members move fast).
    pub fn start(name: &str, actors: usize) -> Cluster {
        Cluster::start_with(name, actors, NodeFlags::default())
    }

    /// Starts the cluster with extra flags per role.
    pub fn start_with(name: &str, actors: usize, flags: NodeFlags) -> Cluster {
        let dir = scratch(name);
        let lease_ms = 1000;
        let coordinator =
            start_coordinator_with(&dir, "127.0.0.1:0", lease_ms, &strs(&flags.coordinator));
        let mut c = Cluster {
            learner: None,
            actors: Vec::new(),
            coordinator,
            dir,
            lease_ms,
            flags,
        };
        c.start_learner();
        for i in 0..actors {
            c.start_actor(i);
        }
        c
    }

    /// The coordinator's address.
    pub fn addr(&self) -> String {
        self.coordinator.addr().to_string()
    }

    /// (Re)starts the learner with its data folder and id.
    pub fn start_learner(&mut self) {
        let data = self.dir.join("learner");
        let addr = self.addr();
        let data = data.display().to_string();
        let mut args = vec![
            "learner",
            "--coordinator",
            &addr,
            "--listen",
            "127.0.0.1:0",
            "--data",
            &data,
            "--learner-id",
            "learner-0",
        ];
        args.extend(strs(&self.flags.learner));
        self.learner = Some(Proc::start(&self.dir, "learner", &args, true));
    }

    /// Starts actor `i`.
    pub fn start_actor(&mut self, i: usize) {
        let addr = self.addr();
        let id = format!("actor-{i}");
        let mut args = vec!["actor", "--coordinator", &addr, "--actor-id", &id];
        args.extend(strs(&self.flags.actor));
        self.actors.push(Proc::start(&self.dir, &id, &args, false));
    }

    /// Runs a `preco` client command against the coordinator.
    pub fn client(&self, args: &[&str]) -> (i32, String, String) {
        let mut all: Vec<&str> = args.to_vec();
        let addr = self.addr();
        all.extend(["--coordinator", &addr]);
        all.extend(strs(&self.flags.client));
        run(&all, Duration::from_secs(240))
    }

    /// A job's fields (`preco jobs show --json`).
    pub fn job(&self, job_id: &str) -> serde_json::Value {
        let (code, out, err) = self.client(&["jobs", "show", job_id, "--json"]);
        assert_eq!(code, 0, "jobs show: {err}");
        serde_json::from_str(&out).expect("job JSON")
    }

    /// Fetches every artifact of a job into `dir/<job_id>/`.
    pub fn fetch(&self, job_id: &str) -> PathBuf {
        let out = self.dir.join(format!("fetched-{job_id}"));
        let (code, _, err) =
            self.client(&["jobs", "fetch", job_id, "--out", &out.display().to_string()]);
        assert_eq!(code, 0, "jobs fetch: {err}");
        out
    }
}

/// Starts a coordinator on `listen` with its store in `dir/store`.
pub fn start_coordinator(dir: &Path, listen: &str, lease_ms: u64) -> Proc {
    start_coordinator_with(dir, listen, lease_ms, &[])
}

/// [`start_coordinator`] with extra flags.
pub fn start_coordinator_with(dir: &Path, listen: &str, lease_ms: u64, extra: &[&str]) -> Proc {
    let store = dir.join("store/jobs.redb").display().to_string();
    let lease = lease_ms.to_string();
    let mut args = vec![
        "coordinator",
        "--listen",
        listen,
        "--store",
        &store,
        "--lease-ms",
        &lease,
    ];
    args.extend_from_slice(extra);
    Proc::start(dir, "coordinator", &args, true)
}

/// Runs `preco train` with `args` into `dir/name` and returns the folder.
pub fn embedded(dir: &Path, name: &str, args: &[&str]) -> PathBuf {
    let out = dir.join(name);
    let mut all = vec!["train", "--quiet", "--out"];
    let o = out.display().to_string();
    all.push(&o);
    all.extend_from_slice(args);
    let (code, _, err) = run(&all, Duration::from_secs(240));
    assert_eq!(code, 0, "preco train failed: {err}");
    out
}

/// The metric columns that measure time, not learning.
pub const TIMING_COLUMNS: [&str; 4] = [
    "rollout_seconds",
    "update_seconds",
    "env_steps_per_second",
    "wall_seconds",
];

/// A metrics.csv without its timing columns, as lines.
pub fn metrics_without_timings(path: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !TIMING_COLUMNS.contains(&header[i]))
        .collect();
    let head: Vec<&str> = keep.iter().map(|&i| header[i]).collect();
    std::iter::once(head.join(","))
        .chain(lines.map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            keep.iter()
                .map(|&i| cells.get(i).copied().unwrap_or(""))
                .collect::<Vec<_>>()
                .join(",")
        }))
        .collect()
}

/// Reads a file, naming it on failure.
pub fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}
