//! Security on loopback, with certificates made here (rcgen): mutual TLS
//! between the cluster's nodes, bearer tokens on every rpc, the
//! non-loopback rule, the per-token and per-job limits, message sizes, and
//! a plaintext health listener for probes.

use preco_net::client::{connect, ClientSecurity};
use preco_net::tls::TlsFiles;
use preco_net::token::Secret;
use preco_proto::v1;
use preco_proto::v1::cluster_client::ClusterClient;
use preco_proto::v1::coordinator_client::CoordinatorClient;
use preco_system_tests::{
    read, run, scratch, start_coordinator_with, wait_for, Cluster, NodeFlags, Proc,
};
use std::path::{Path, PathBuf};
use std::time::Duration;
use tonic::Code;

const CLUSTER_TOKEN: &str = "cluster-token-7f3a9c";
const USER_TOKEN: &str = "user-token-c41d0e";

/// A CA, one node certificate (server and client) for localhost and
/// 127.0.0.1, and token files, in `dir/pki` (`preco pki`'s code, rcgen).
struct Pki {
    ca: PathBuf,
    cert: PathBuf,
    key: PathBuf,
    tokens: PathBuf,
    cluster_token: PathBuf,
    user_token: PathBuf,
}

fn make_pki(dir: &Path) -> Pki {
    let pki = dir.join("pki");
    let hosts = ["localhost".to_string(), "127.0.0.1".to_string()];
    preco_net::pki::ensure(&pki, &hosts).unwrap();
    let p = Pki {
        ca: pki.join("ca.crt"),
        cert: pki.join("tls.crt"),
        key: pki.join("tls.key"),
        tokens: pki.join("tokens"),
        cluster_token: pki.join("token"),
        user_token: pki.join("user-token"),
    };
    // Known tokens, so the logs can be searched for them.
    std::fs::write(&p.tokens, format!("{CLUSTER_TOKEN}\n{USER_TOKEN}\n")).unwrap();
    std::fs::write(&p.cluster_token, format!("{CLUSTER_TOKEN}\n")).unwrap();
    std::fs::write(&p.user_token, format!("{USER_TOKEN}\n")).unwrap();
    p
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// Flags of a node that serves and dials with mutual TLS and `token_file`.
fn node(p: &Pki, token_file: &Path) -> Vec<String> {
    [
        "--tls-cert",
        &s(&p.cert),
        "--tls-key",
        &s(&p.key),
        "--tls-ca",
        &s(&p.ca),
        "--token-file",
        &s(token_file),
    ]
    .map(String::from)
    .to_vec()
}

/// Flags of a user: checks the server against the CA, sends a token, no
/// client certificate.
fn user(p: &Pki, token_file: &Path) -> Vec<String> {
    ["--tls-ca", &s(&p.ca), "--token-file", &s(token_file)]
        .map(String::from)
        .to_vec()
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

fn tls_client(p: &Pki, with_cert: bool, token: Option<&str>) -> ClientSecurity {
    let files = TlsFiles {
        cert: with_cert.then(|| p.cert.clone()),
        key: with_cert.then(|| p.key.clone()),
        ca: Some(p.ca.clone()),
        domain: None,
    };
    ClientSecurity {
        tls: files.client().unwrap(),
        token: token.map(|t| Secret::new(t, "test").unwrap()),
    }
}

fn small_job() -> Vec<&'static str> {
    small_job_with("Walker-v0", "2")
}

fn small_job_with(tasks: &'static str, iterations: &'static str) -> Vec<&'static str> {
    vec![
        "--tasks",
        tasks,
        "--iterations",
        iterations,
        "--steps-per-task",
        "64",
        "--envs-per-task",
        "2",
        "--layers",
        "1",
        "--d-model",
        "16",
        "--d-ff",
        "32",
        "--eval-interval",
        "2",
    ]
}

#[test]
fn a_job_runs_over_mutual_tls_with_tokens_and_no_token_reaches_a_log() {
    let p = make_pki(&scratch("secure-cluster-pki"));
    let mut coordinator = node(&p, &p.tokens);
    coordinator.extend(["--health-listen".into(), "127.0.0.1:0".into()]);
    let flags = NodeFlags {
        coordinator,
        learner: node(&p, &p.cluster_token),
        actor: node(&p, &p.cluster_token),
        client: user(&p, &p.user_token),
    };
    let c = Cluster::start_with("secure-cluster", 1, flags);
    let mut args = vec!["submit", "pretrain"];
    args.extend(small_job());
    args.push("--watch");
    let (code, out, err) = c.client(&args);
    assert_eq!(code, 0, "a job over TLS failed: {out}\n{err}");
    let fetched = c.fetch("job-000001");
    assert!(read(&fetched.join("policy.safetensors")).len() > 1000);
    // The learner advertised an https address, and actors reached it.
    let learner_log = std::fs::read_to_string(&c.learner.as_ref().unwrap().log).unwrap();
    assert!(learner_log.contains("https://"), "{learner_log}");
    for entry in std::fs::read_dir(&c.dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "log") {
            let text = std::fs::read_to_string(&path).unwrap();
            for t in [CLUSTER_TOKEN, USER_TOKEN] {
                assert!(!text.contains(t), "{} carries a token", path.display());
            }
        }
    }
}

#[test]
fn a_wrong_or_missing_token_gets_unauthenticated_and_plaintext_gets_nothing() {
    let dir = scratch("secure-refusals");
    let p = make_pki(&dir);
    let coordinator = start_coordinator_with(
        &dir,
        "127.0.0.1:0",
        1000,
        &node(&p, &p.tokens)
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    let addr = coordinator.addr().to_string();
    runtime().block_on(async {
        // The right token over TLS, without a client certificate: the job
        // API answers.
        let mut jobs = CoordinatorClient::new(
            connect(&addr, &tls_client(&p, false, Some(USER_TOKEN)))
                .await
                .unwrap(),
        );
        jobs.list_jobs(v1::ListJobsRequest {}).await.unwrap();
        // A wrong token, and none.
        for token in [Some("not-a-token"), None] {
            let mut jobs = CoordinatorClient::new(
                connect(&addr, &tls_client(&p, false, token)).await.unwrap(),
            );
            let e = jobs.list_jobs(v1::ListJobsRequest {}).await.unwrap_err();
            assert_eq!(
                e.code(),
                Code::Unauthenticated,
                "{token:?}: {}",
                e.message()
            );
        }
        // The cluster service needs a client certificate as well as a
        // token.
        let mut cluster = ClusterClient::new(
            connect(&addr, &tls_client(&p, false, Some(CLUSTER_TOKEN)))
                .await
                .unwrap(),
        );
        let e = cluster
            .actor_heartbeat(v1::ActorHeartbeatRequest {
                actor_id: "probe".into(),
                cores: 1,
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{}", e.message());
        assert!(
            e.message().contains("client certificate"),
            "{}",
            e.message()
        );
        // With one, it gets past authentication.
        let mut cluster = ClusterClient::new(
            connect(&addr, &tls_client(&p, true, Some(CLUSTER_TOKEN)))
                .await
                .unwrap(),
        );
        let r = cluster
            .actor_heartbeat(v1::ActorHeartbeatRequest {
                actor_id: "probe".into(),
                cores: 1,
            })
            .await;
        assert!(
            !matches!(&r, Err(e) if e.code() == Code::Unauthenticated),
            "{r:?}"
        );
        // Plaintext against the TLS port gets no answer.
        let plain = connect(&addr, &ClientSecurity::default()).await;
        if let Ok(channel) = plain {
            let mut jobs = CoordinatorClient::new(channel);
            assert!(jobs.list_jobs(v1::ListJobsRequest {}).await.is_err());
        }
    });
    // The CLI says what is wrong.
    let (code, _, err) = run(
        &[
            "jobs",
            "list",
            "--coordinator",
            &addr,
            "--tls-ca",
            &s(&p.ca),
        ],
        Duration::from_secs(30),
    );
    assert_ne!(code, 0);
    assert!(err.contains("token"), "{err}");
}

#[test]
fn binding_beyond_loopback_needs_tls_and_a_token_or_insecure() {
    let dir = scratch("secure-exposure");
    let store = s(&dir.join("jobs.redb"));
    let (code, _, err) = run(
        &["coordinator", "--listen", "0.0.0.0:0", "--store", &store],
        Duration::from_secs(30),
    );
    assert_ne!(code, 0);
    assert!(
        err.contains("--listen 0.0.0.0") && err.contains("--insecure"),
        "{err}"
    );
    let p = make_pki(&dir);
    let flags = ["--tls-cert", &s(&p.cert), "--tls-key", &s(&p.key)];
    let mut args = vec!["coordinator", "--listen", "0.0.0.0:0", "--store", &store];
    args.extend(flags);
    let (code, _, err) = run(&args, Duration::from_secs(30));
    assert_ne!(code, 0, "TLS without a token");
    assert!(err.contains("token"), "{err}");
    let mut c = Proc::start(
        &dir,
        "insecure",
        &[
            "coordinator",
            "--listen",
            "0.0.0.0:0",
            "--store",
            &store,
            "--insecure",
        ],
        true,
    );
    assert!(c.addr().starts_with("0.0.0.0:"));
    assert!(c
        .terminate(Duration::from_secs(10))
        .is_some_and(|s| s.success()));
}

#[test]
fn submissions_are_limited_per_token_per_job_and_per_minute_and_messages_by_size() {
    let dir = scratch("secure-limits");
    let coordinator = start_coordinator_with(
        &dir,
        "127.0.0.1:0",
        1000,
        &[
            "--max-jobs-per-token",
            "1",
            "--submits-per-minute",
            "3",
            "--max-tasks",
            "1",
            "--max-iterations",
            "10",
        ],
    );
    let addr = coordinator.addr().to_string();
    let submit = |tasks: &'static str, iterations: &'static str| {
        let mut args = vec!["submit", "pretrain", "--coordinator", &addr];
        args.extend(small_job_with(tasks, iterations));
        run(&args, Duration::from_secs(30))
    };
    let (code, _, err) = submit("Walker-v0,UpStepper-v0", "2");
    assert_ne!(code, 0);
    assert!(
        err.contains("InvalidArgument") && err.contains("tasks"),
        "{err}"
    );
    let (code, _, err) = submit("Walker-v0", "11");
    assert_ne!(code, 0);
    assert!(
        err.contains("InvalidArgument") && err.contains("iterations"),
        "{err}"
    );
    // No learner: this job stays queued (a second one would be over the
    // per-token limit; the next test shows that).
    let (code, _, err) = submit("Walker-v0", "2");
    assert_eq!(code, 0, "{err}");
    // Three calls so far this minute: the fourth is refused by rate.
    let (code, _, err) = submit("Walker-v0", "2");
    assert_ne!(code, 0);
    assert!(err.contains("calls per minute"), "{err}");
    // A message over the job API's size limit is refused before decoding.
    runtime().block_on(async {
        let mut jobs =
            CoordinatorClient::new(connect(&addr, &ClientSecurity::default()).await.unwrap());
        let e = jobs
            .get_job(v1::GetJobRequest {
                job_id: "x".repeat(300 << 10),
            })
            .await
            .unwrap_err();
        assert!(
            matches!(e.code(), Code::OutOfRange | Code::ResourceExhausted),
            "{e:?}"
        );
    });
    let (code, out, err) = run(
        &["jobs", "list", "--coordinator", &addr],
        Duration::from_secs(30),
    );
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        out.lines().filter(|l| l.contains("job-")).count(),
        1,
        "{out}"
    );
}

#[test]
fn the_job_limit_per_token_counts_queued_jobs() {
    let dir = scratch("secure-per-token");
    let coordinator =
        start_coordinator_with(&dir, "127.0.0.1:0", 1000, &["--max-jobs-per-token", "1"]);
    let addr = coordinator.addr().to_string();
    let submit = || {
        let mut args = vec!["submit", "pretrain", "--coordinator", &addr];
        args.extend(small_job());
        run(&args, Duration::from_secs(30))
    };
    assert_eq!(submit().0, 0);
    let (code, _, err) = submit();
    assert_ne!(code, 0);
    assert!(err.contains("queued or running"), "{err}");
}

#[test]
fn a_tls_server_answers_probes_on_its_plaintext_health_listener() {
    let dir = scratch("secure-health");
    let p = make_pki(&dir);
    let mut flags = node(&p, &p.tokens);
    flags.extend(["--health-listen".into(), "127.0.0.1:0".into()]);
    let coordinator = start_coordinator_with(
        &dir,
        "127.0.0.1:0",
        1000,
        &flags.iter().map(String::as_str).collect::<Vec<_>>(),
    );
    let log = coordinator.log.clone();
    let mut health = String::new();
    wait_for("the health listener", Duration::from_secs(10), || {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        if let Some(line) = text.lines().find(|l| l.contains("health on")) {
            // The address after "127.0.0.1:" (the log line carries colour
            // codes around the field name).
            if let Some(at) = line.find("127.0.0.1:") {
                health = line[at..]
                    .chars()
                    .take_while(|c| c.is_ascii_digit() || *c == '.' || *c == ':')
                    .collect();
            }
        }
        !health.is_empty()
    });
    let (code, out, err) = run(&["healthcheck", &health], Duration::from_secs(10));
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("SERVING"));
    // The main port needs TLS to answer the same check.
    let (code, _, _) = run(
        &["healthcheck", coordinator.addr()],
        Duration::from_secs(10),
    );
    assert_ne!(code, 0);
    let (code, out, err) = run(
        &["healthcheck", coordinator.addr(), "--tls-ca", &s(&p.ca)],
        Duration::from_secs(10),
    );
    assert_eq!(code, 0, "{out}{err}");
}
