//! The dashboard over a directory of runs, served on port 0 and read over
//! plain HTTP.

use preco_dashboard::{router, serve, DashboardConfig};
use preco_sim::Body;
use preco_telemetry::CsvLog;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> TempDir {
        let p = std::env::temp_dir().join(format!("preco-dashboard-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A run as `preco train` leaves it: metrics with an evaluation every other
/// row, and the best body's picture.
fn write_run(dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    let columns = [
        "step",
        "timesteps",
        "train_score",
        "eval_score",
        "design_entropy",
        "eval/Walker-v0",
    ];
    let mut log = CsvLog::open(dir.join("metrics.csv"), &columns).unwrap();
    log.write_row(&[0.0, 2048.0, 0.1, 0.5, 40.0, 0.5]).unwrap();
    log.write_row(&[1.0, 4096.0, 0.3, f64::NAN, 39.0, f64::NAN])
        .unwrap();
    log.write_row(&[2.0, 6144.0, 0.7, 1.25, 38.5, 1.25])
        .unwrap();
    let body = Body::from_codes(&[vec![3, 3], vec![1, 4]]).unwrap();
    preco_render::write_design_png(&body, dir.join("best_design.png"), 8).unwrap();
}

fn runs_dir(name: &str) -> TempDir {
    let tmp = TempDir::new(name);
    write_run(&tmp.0.join("exp/seed1/walker"));
    write_run(&tmp.0.join(".hidden/run"));
    std::fs::create_dir_all(tmp.0.join("broken")).unwrap();
    std::fs::write(
        tmp.0.join("broken/metrics.csv"),
        "step,eval_score\n0,oops\n",
    )
    .unwrap();
    tmp
}

async fn start(
    root: &Path,
) -> (
    SocketAddr,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<std::io::Result<()>>,
) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let app = router(DashboardConfig::new(root.to_path_buf())).unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(serve(listener, app, async {
        let _ = rx.await;
    }));
    (addr, tx, server)
}

/// GET `target`: the status, the content type and the body.
async fn get(addr: SocketAddr, target: &str) -> (u16, String, Vec<u8>) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let req = format!("GET {target} HTTP/1.1\r\nHost: test\r\nConnection: close\r\n\r\n");
    s.write_all(req.as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).await.unwrap();
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("a header");
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let status = head.split(' ').nth(1).unwrap().parse().unwrap();
    let content_type = head
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("content-type: ")
                .map(str::to_string)
        })
        .unwrap_or_default();
    (status, content_type, raw[split + 4..].to_vec())
}

fn text(b: &[u8]) -> String {
    String::from_utf8(b.to_vec()).unwrap()
}

#[tokio::test]
async fn the_index_lists_every_run_with_its_evaluations_and_names_the_unreadable_ones() {
    let tmp = runs_dir("index");
    let (addr, stop, server) = start(&tmp.0).await;
    let (status, kind, body) = get(addr, "/").await;
    assert_eq!(status, 200);
    assert!(kind.starts_with("text/html"), "{kind}");
    let page = text(&body);
    assert!(
        page.contains("<a href=\"run?path=exp%2Fseed1%2Fwalker\">exp/seed1/walker</a>"),
        "{page}"
    );
    assert!(
        page.contains("<td>3</td><td>6144</td><td>1.250</td><td>1.250</td>"),
        "{page}"
    );
    assert!(
        page.contains("file?path=exp%2Fseed1%2Fwalker&amp;name=best_design.png"),
        "{page}"
    );
    assert!(!page.contains(".hidden"), "hidden folders are not entered");
    assert!(page.contains("<code>broken</code>"), "{page}");
    assert!(
        page.contains("line 2: column &quot;eval_score&quot;: &quot;oops&quot; is not a number"),
        "{page}"
    );
    assert_eq!(get(addr, "/healthz").await.2, b"ok\n");
    stop.send(()).unwrap();
    server.await.unwrap().unwrap();
}

#[tokio::test]
async fn a_run_page_draws_its_curves_and_links_its_body_and_episodes() {
    let tmp = runs_dir("run");
    let (addr, stop, server) = start(&tmp.0).await;
    let (status, _, body) = get(addr, "/run?path=exp/seed1/walker").await;
    assert_eq!(status, 200);
    let page = text(&body);
    let lines: Vec<&str> = page.split("<polyline").skip(1).collect();
    // Evaluation (2 finite points of 3), training (3), then design entropy (3).
    let points = |l: &str| {
        l.split("points=\"")
            .nth(1)
            .unwrap()
            .split('"')
            .next()
            .unwrap()
            .split(' ')
            .count()
    };
    assert_eq!(
        lines.iter().map(|l| points(l)).collect::<Vec<_>>(),
        [2, 3, 3],
        "{page}"
    );
    assert!(page.contains("last evaluation 1.250, best 1.250"), "{page}");
    // No checkpoint, so no episode links.
    assert!(!page.contains("episode.gif"), "{page}");
    let (status, kind, png) = get(addr, "/file?path=exp/seed1/walker&name=best_design.png").await;
    assert_eq!((status, kind.as_str()), (200, "image/png"));
    assert_eq!(
        png,
        std::fs::read(tmp.0.join("exp/seed1/walker/best_design.png")).unwrap()
    );
    stop.send(()).unwrap();
    server.await.unwrap().unwrap();
}

#[tokio::test]
async fn paths_outside_the_runs_missing_runs_and_files_and_bad_queries_are_refused_by_name() {
    let tmp = runs_dir("refuse");
    std::fs::write(tmp.0.parent().unwrap().join("secret.txt"), "no").ok();
    let (addr, stop, server) = start(&tmp.0).await;
    for (target, code, says) in [
        ("/run?path=../", 400, "outside the runs directory"),
        ("/run?path=%2Fetc", 400, "outside the runs directory"),
        ("/run?path=exp/../../x", 400, "outside the runs directory"),
        ("/run?path=exp/seed9", 404, "no run at \"exp/seed9\""),
        (
            "/run?path=exp",
            404,
            "no run at \"exp\" (no metrics.csv there)",
        ),
        ("/run", 400, "the query needs path="),
        (
            "/file?path=exp/seed1/walker&name=metrics.csv",
            404,
            "\"metrics.csv\" is not served",
        ),
        ("/file?path=../&name=best_design.png", 400, "outside"),
        (
            "/episode.gif?path=exp/seed1/walker&task=Walker-v0",
            404,
            "has no checkpoint.safetensors (nor a GA run's policy.safetensors)",
        ),
        (
            "/episode.gif?path=exp/seed1/walker&task=Walker-v9",
            400,
            "Walker-v9",
        ),
        (
            "/episode.gif?path=exp/seed1/walker",
            400,
            "the query needs task=",
        ),
    ] {
        let (status, _, body) = get(addr, target).await;
        assert_eq!(status, code, "{target}: {}", text(&body));
        assert!(text(&body).contains(says), "{target}: {}", text(&body));
    }
    stop.send(()).unwrap();
    server.await.unwrap().unwrap();
}

#[test]
fn a_runs_directory_that_cannot_be_listed_is_refused_naming_it() {
    let missing = std::env::temp_dir().join("preco-dashboard-no-such-dir");
    let e = router(DashboardConfig::new(missing.clone())).err().unwrap();
    assert!(
        e.to_string().contains(&missing.display().to_string()),
        "{e}"
    );
}

#[tokio::test]
async fn a_ga_run_serves_its_best_robots_episode_and_refuses_another_task_or_an_unreadable_controller(
) {
    let tmp = TempDir::new("ga");
    let dir = tmp.0.join("ga");
    let mut config = preco_ga::GaConfig::new("Walker-v0");
    config.seed = 3;
    config.population = 3;
    config.max_evaluations = 3;
    config.inner.iterations = 1;
    config.inner.episode_steps = Some(30);
    preco_ga::GaRun::create(config, dir.clone())
        .unwrap()
        .run_to_end(|_| {})
        .unwrap();
    let (addr, stop, server) = start(&tmp.0).await;
    let (status, _, body) = get(addr, "/run?path=ga").await;
    assert_eq!(status, 200);
    let page = text(&body);
    assert!(
        page.contains("episode.gif?path=ga&amp;task=Walker-v0"),
        "{page}"
    );
    assert!(page.contains("best robot"), "{page}");
    let (status, kind, gif) = get(addr, "/episode.gif?path=ga&task=Walker-v0").await;
    assert_eq!(
        (status, kind.as_str()),
        (200, "image/gif"),
        "{}",
        String::from_utf8_lossy(&gif)
    );
    let robot = preco_ga::GaController::load(&dir.join(preco_ga::POLICY_FILE)).unwrap();
    let expected = robot
        .render_episode(preco_render::EpisodeGif::with_defaults().unwrap())
        .unwrap();
    assert_eq!(gif, expected.gif, "the bytes preco render writes");
    let (status, _, body) = get(addr, "/episode.gif?path=ga&task=Carrier-v0").await;
    assert_eq!(status, 400);
    assert!(
        text(&body).contains("evolved on Walker-v0"),
        "{}",
        text(&body)
    );
    // A GA run whose controller cannot be read is refused naming the file,
    // not mistaken for a run without one.
    std::fs::write(dir.join(preco_ga::POLICY_FILE), b"not a policy").unwrap();
    let (status, _, body) = get(addr, "/episode.gif?path=ga&task=Walker-v0").await;
    assert_eq!(status, 422, "{}", text(&body));
    assert!(
        text(&body).contains(preco_ga::POLICY_FILE),
        "{}",
        text(&body)
    );
    stop.send(()).unwrap();
    server.await.unwrap().unwrap();
}
