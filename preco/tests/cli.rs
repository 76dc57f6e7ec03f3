//! Integration tests of the `preco` binary: `preco sim replay` and
//! `preco sim compare` on EvoGym's golden data (`../shared/reference/evogym`,
//! read in place), their exit codes (0 pass, 1 beyond tolerance, 2 error) and
//! their error messages for bad input.

use serde_json::Value;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

/// A one-iteration Walker-v0 run on the smallest network (`preco train`
/// flags without `--out`).
const SMALL_RUN: [&str; 15] = [
    "--tasks",
    "Walker-v0",
    "--iterations",
    "1",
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
    "--quiet",
];

/// A file of the golden data, e.g. `physics/passive_speed_bot.json`.
fn reference(rel: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference/evogym");
    assert!(
        dir.is_dir(),
        "golden data not found at {} (the tests need ../shared beside the clone)",
        dir.display()
    );
    dir.join(rel)
}

/// A fresh folder under the system temporary folder, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> TempDir {
        static COUNTER: AtomicUsize = AtomicUsize::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let dir = std::env::temp_dir().join(format!(
            "preco-cli-{name}-{}-{n}-{nanos}",
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).expect("create temporary folder");
        TempDir(dir)
    }

    fn path(&self, file: &str) -> PathBuf {
        self.0.join(file)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Runs `preco` with `args`; logging kept to warnings so stderr holds the error.
fn preco<I, S>(args: I) -> Output
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    Command::new(env!("CARGO_BIN_EXE_preco"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run the preco binary")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Asserts the exit code, showing both streams when it differs.
fn assert_code(o: &Output, code: i32, what: &str) {
    assert_eq!(
        o.status.code(),
        Some(code),
        "{what}: expected exit code {code}\n--- stdout\n{}\n--- stderr\n{}",
        stdout(o),
        stderr(o)
    );
}

/// `preco sim replay CASE --out OUT [--world WORLD]`, expected to succeed.
fn replay_ok(case: &Path, out: &Path, world: Option<&Path>) {
    let mut args = vec![
        "sim".into(),
        "replay".into(),
        case.as_os_str().to_owned(),
        "--out".into(),
        out.as_os_str().to_owned(),
    ];
    if let Some(w) = world {
        args.push("--world".into());
        args.push(w.as_os_str().to_owned());
    }
    let o = preco(&args);
    assert_code(&o, 0, &format!("replay {}", case.display()));
    assert!(out.is_file(), "replay wrote no {}", out.display());
}

fn compare(reference: &Path, ours: &Path) -> Output {
    preco([
        "sim".as_ref(),
        "compare".as_ref(),
        reference.as_os_str(),
        ours.as_os_str(),
    ])
}

fn read_json(path: &Path) -> Value {
    let text = std::fs::read_to_string(path).expect("read JSON file");
    serde_json::from_str(&text).expect("valid JSON")
}

fn write_json(path: &Path, v: &Value) {
    std::fs::write(path, serde_json::to_string(v).expect("serialise")).expect("write JSON file");
}

/// Replays a broken case; it must exit 2 without writing the output and with
/// every fragment of `expect` in its error message.
fn replay_fails(case: &Path, world: Option<&Path>, tmp: &TempDir, expect: &[&str]) {
    let out = tmp.path("out.json");
    let mut args = vec![
        "sim".into(),
        "replay".into(),
        case.as_os_str().to_owned(),
        "--out".into(),
        out.as_os_str().to_owned(),
    ];
    if let Some(w) = world {
        args.push("--world".into());
        args.push(w.as_os_str().to_owned());
    }
    let o = preco(&args);
    assert_code(&o, 2, &format!("replay of bad input {}", case.display()));
    let err = stderr(&o);
    for fragment in expect {
        assert!(
            err.contains(fragment),
            "error message lacks {fragment:?}:\n{err}"
        );
    }
    assert!(!out.exists(), "a failed replay wrote {}", out.display());
}

/// `passive_speed_bot` with `edit` applied, written to `tmp/name`.
fn edited_case(tmp: &TempDir, name: &str, edit: impl FnOnce(&mut Value)) -> PathBuf {
    let mut case = read_json(&reference("physics/passive_speed_bot.json"));
    edit(&mut case);
    let path = tmp.path(name);
    write_json(&path, &case);
    path
}

#[test]
fn replay_passive_case_is_bit_exact() {
    let tmp = TempDir::new("passive");
    let case = reference("physics/passive_speed_bot.json");
    let out = tmp.path("passive_speed_bot.out.json");
    replay_ok(&case, &out, None);
    let o = compare(&case, &out);
    assert_code(&o, 0, "compare passive_speed_bot");
    let text = stdout(&o);
    assert!(text.contains("PASS"), "no PASS in:\n{text}");
    assert!(
        text.contains("bit-exact (SHA-256): yes"),
        "trajectory not bit-exact:\n{text}"
    );
}

#[test]
fn replay_construction_case_matches() {
    let tmp = TempDir::new("construction");
    let case = reference("construction/construction_cut.json");
    let out = tmp.path("construction_cut.out.json");
    replay_ok(&case, &out, None);
    let o = compare(&case, &out);
    assert_code(&o, 0, "compare construction_cut");
    let text = stdout(&o);
    assert!(text.contains("PASS"), "no PASS in:\n{text}");
    assert!(!text.contains("FAIL"), "a field failed:\n{text}");
}

#[test]
fn world_file_gives_the_same_result_as_the_builtin_terrain() {
    let tmp = TempDir::new("world");
    let case = reference("physics/passive_speed_bot.json");
    let builtin = tmp.path("builtin.json");
    let from_file = tmp.path("from_file.json");
    replay_ok(&case, &builtin, None);
    replay_ok(&case, &from_file, Some(&reference("worlds/Walker-v0.json")));
    let a = std::fs::read(&builtin).expect("read builtin result");
    let b = std::fs::read(&from_file).expect("read world-file result");
    assert!(
        a == b,
        "the Walker-v0 world file and the built-in terrain give different results"
    );
}

#[test]
fn compare_fails_on_a_tampered_snapshot() {
    let tmp = TempDir::new("tamper");
    let case = reference("physics/passive_speed_bot.json");
    let out = tmp.path("tampered.json");
    replay_ok(&case, &out, None);
    let mut v = read_json(&out);
    let x = v
        .pointer_mut("/snapshots/10/positions/0/0")
        .expect("snapshot 10 has positions");
    let moved = x.as_f64().expect("a position is a number") + 1e-3;
    *x = serde_json::json!(moved);
    write_json(&out, &v);
    let o = compare(&case, &out);
    assert_code(&o, 1, "compare against a tampered file");
    let text = stdout(&o);
    assert!(text.contains("FAIL"), "no FAIL in:\n{text}");
}

#[test]
fn missing_case_file_is_an_error() {
    let tmp = TempDir::new("missing");
    let case = tmp.path("no_such_case.json");
    replay_fails(&case, None, &tmp, &["no_such_case.json"]);
}

#[test]
fn case_that_is_not_json_is_an_error() {
    let tmp = TempDir::new("notjson");
    let case = tmp.path("not_json.json");
    std::fs::write(&case, "this is not JSON").expect("write case");
    replay_fails(&case, None, &tmp, &["not_json.json", "not valid JSON"]);
}

#[test]
fn unknown_material_code_is_an_error() {
    let tmp = TempDir::new("material");
    let case = edited_case(&tmp, "material9.json", |c| {
        c["robot"]["body"][0][0] = 9.into();
    });
    replay_fails(&case, None, &tmp, &["material9.json", "robot.body", "9"]);
}

#[test]
fn unknown_case_kind_is_an_error() {
    let tmp = TempDir::new("kind");
    let case = edited_case(&tmp, "banana.json", |c| {
        c["kind"] = "banana".into();
    });
    replay_fails(&case, None, &tmp, &["banana.json", "kind", "banana"]);
}

#[test]
fn unknown_env_id_lists_the_terrains() {
    let tmp = TempDir::new("env");
    let case = edited_case(&tmp, "unknown_env.json", |c| {
        c["env_id"] = "Nowhere-v9".into();
    });
    replay_fails(
        &case,
        None,
        &tmp,
        &["Nowhere-v9", "Walker-v0", "Thrower-v0", "PlatformJumper-v0"],
    );
}

#[test]
fn malformed_world_file_is_an_error() {
    let tmp = TempDir::new("badworld");
    let world = tmp.path("broken_world.json");
    std::fs::write(&world, "{\"grid_width\": 3,").expect("write world");
    let case = reference("physics/passive_speed_bot.json");
    replay_fails(
        &case,
        Some(&world),
        &tmp,
        &["broken_world.json", "invalid JSON"],
    );
}

#[test]
fn robot_overlapping_the_terrain_is_an_error() {
    let tmp = TempDir::new("overlap");
    let case = edited_case(&tmp, "overlap.json", |c| {
        c["robot"]["placement_voxels"]["y"] = 0.into();
    });
    replay_fails(&case, None, &tmp, &["overlap", "ground"]);
}

#[test]
fn env_replay_matches_evogym_episodes() {
    let tmp = TempDir::new("env-replay");
    for case in [
        "env/env_Walker-v0_cut.json",
        "env/env_PlatformJumper-v0_vbot.json",
    ] {
        let reference = reference(case);
        let out = tmp.path("out.json");
        let o = preco([
            OsStr::new("env"),
            OsStr::new("replay"),
            reference.as_os_str(),
            OsStr::new("--out"),
            out.as_os_str(),
        ]);
        assert_code(&o, 0, "env replay");
        let o = compare(&reference, &out);
        assert_code(&o, 0, "compare env case");
        assert!(stdout(&o).contains("PASS"), "{}", stdout(&o));
        assert_eq!(
            read_json(&out)["obs_sha256"],
            read_json(&reference)["obs_sha256"]
        );
    }
}

#[test]
fn env_run_reports_an_episode_and_rejects_bad_input() {
    let tmp = TempDir::new("env-run");
    let robot = tmp.path("robot.json");
    std::fs::write(
        &robot,
        r#"{"body": [[3, 3, 3], [3, 1, 3], [3, 0, 3]], "connections": null}"#,
    )
    .unwrap();
    let o = preco([
        "env",
        "run",
        "--task",
        "Walker-v0",
        "--robot",
        robot.to_str().unwrap(),
        "--actions",
        "neutral",
    ]);
    assert_code(&o, 0, "env run");
    assert!(stdout(&o).contains("500 steps"), "{}", stdout(&o));
    // --gif: the start, every second step and the last, 251 frames.
    let gif_path = tmp.path("walk.gif");
    let o = preco([
        "env",
        "run",
        "--task",
        "Walker-v0",
        "--robot",
        robot.to_str().unwrap(),
        "--gif",
        gif_path.to_str().unwrap(),
    ]);
    assert_code(&o, 0, "env run --gif");
    assert!(stdout(&o).contains("251 frames in"), "{}", stdout(&o));
    let bytes = std::fs::read(&gif_path).unwrap();
    let mut decoder = gif::DecodeOptions::new()
        .read_info(bytes.as_slice())
        .unwrap();
    let mut frames = 0;
    while decoder.read_next_frame().unwrap().is_some() {
        frames += 1;
    }
    assert_eq!(frames, 251);
    let o = preco([
        "env",
        "run",
        "--task",
        "Walker-v9",
        "--robot",
        robot.to_str().unwrap(),
    ]);
    assert_code(&o, 2, "unknown task");
    assert!(
        stderr(&o).contains("valid tasks") && stderr(&o).contains("Thrower-v0"),
        "{}",
        stderr(&o)
    );
    std::fs::write(&robot, r#"{"body": [[3, 7]]}"#).unwrap();
    let o = preco([
        "env",
        "run",
        "--task",
        "Walker-v0",
        "--robot",
        robot.to_str().unwrap(),
    ]);
    assert_code(&o, 2, "bad material");
    assert!(
        stderr(&o).contains("body") && stderr(&o).contains('7'),
        "{}",
        stderr(&o)
    );
}

#[test]
fn train_rejects_bad_input_and_resumes_a_run() {
    let tmp = TempDir::new("train");
    let out = tmp.0.join("run");
    let o = preco([
        "train",
        "--tasks",
        "Walker-v9",
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert_code(&o, 2, "unknown task");
    assert!(
        stderr(&o).contains("Walker-v9") && stderr(&o).contains("Walker-v0"),
        "{}",
        stderr(&o)
    );
    let o = preco([
        "train",
        "--out",
        out.to_str().unwrap(),
        "--resume",
        "--quiet",
    ]);
    assert_code(&o, 2, "resume without a checkpoint");
    assert!(stderr(&o).contains("no checkpoint"), "{}", stderr(&o));
    let small = SMALL_RUN;
    let mut args = vec!["train", "--out", out.to_str().unwrap()];
    args.extend(small);
    assert_code(&preco(&args), 0, "short training run");
    let o = preco(&args);
    assert_code(&o, 2, "a second run into the same folder");
    assert!(stderr(&o).contains("--resume"), "{}", stderr(&o));
    // --resume keeps the saved settings: other settings are refused, by name.
    let o = preco([
        "train",
        "--out",
        out.to_str().unwrap(),
        "--resume",
        "--seed",
        "9",
        "--lr",
        "0.1",
        "--quiet",
    ]);
    assert_code(&o, 2, "resume with conflicting settings");
    assert!(
        stderr(&o).contains("--seed") && stderr(&o).contains("--lr"),
        "{}",
        stderr(&o)
    );
    let o = preco([
        "train",
        "--out",
        out.to_str().unwrap(),
        "--resume",
        "--iterations",
        "2",
        "--quiet",
    ]);
    assert_code(&o, 0, "resume to extend the run");
    // --lr-horizon sets the decay horizon independently of --iterations:
    // iteration 1 of 2 runs at lr0·(1 − 1/10), not lr0·(1 − 1/2).
    let out_h = tmp.0.join("horizon");
    let mut args = vec!["train", "--out", out_h.to_str().unwrap()];
    let mut two = small;
    two[3] = "2"; // --iterations
    args.extend(two);
    args.extend(["--lr-horizon", "10"]);
    assert_code(&preco(&args), 0, "training run with --lr-horizon");
    let csv = std::fs::read_to_string(out_h.join("metrics.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let lr_col = header.iter().position(|&h| h == "lr").unwrap();
    let lrs: Vec<f64> = lines
        .map(|l| l.split(',').nth(lr_col).unwrap().parse().unwrap())
        .collect();
    assert_eq!(lrs.len(), 2, "{csv}");
    assert!(
        (lrs[0] - 2.5e-4).abs() < 1e-12 && (lrs[1] - 2.25e-4).abs() < 1e-12,
        "{lrs:?}"
    );
    let column = |csv: &str, name: &str| -> Vec<f64> {
        let mut lines = csv.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let col = header.iter().position(|&h| h == name).unwrap();
        lines
            .map(|l| l.split(',').nth(col).unwrap().parse().unwrap())
            .collect()
    };
    // Per-cell ratios (the small preset's default, D28) report a per-cell
    // clip fraction; the reference's joint ratios do not; both report the
    // design entropy (iteration 0 starts every environment with a design
    // step).
    let out_j = tmp.0.join("joint");
    let mut args = vec!["train", "--out", out_j.to_str().unwrap()];
    args.extend(small);
    args.extend(["--design-ratio", "joint", "--control-ratio", "joint"]);
    assert_code(&preco(&args), 0, "training run with joint ratios");
    let joint = std::fs::read_to_string(out_j.join("metrics.csv")).unwrap();
    assert!(column(&joint, "cell_clip_fraction")[0].is_nan(), "{joint}");
    assert!(column(&joint, "design_entropy")[0] > 0.0, "{joint}");
    let f = column(&csv, "cell_clip_fraction")[0];
    assert!((0.0..=1.0).contains(&f), "cell_clip_fraction {f}: {csv}");
    let h = column(&csv, "design_entropy")[0];
    // 25 cells × ln 5 ≈ 40.2 is the most a 5×5 design distribution can have.
    assert!(
        h > 0.0 && h <= 25.0 * 5f64.ln() + 1e-6,
        "design_entropy {h}"
    );
    let mut args = vec!["train", "--out", out_j.to_str().unwrap()];
    args.extend(small);
    args.extend(["--control-ratio", "sideways"]);
    let o = preco(&args);
    assert_code(&o, 2, "unknown --control-ratio");
    assert!(stderr(&o).contains("sideways"), "{}", stderr(&o));
    let ckpt = out.join("checkpoint.safetensors");
    let o = preco([
        "eval",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--task",
        "Walker-v0",
        "--json",
    ]);
    assert_code(&o, 0, "eval");
    let v: Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(v["results"][0]["task"], "Walker-v0");
    assert_eq!(v["results"][0]["body"].as_array().unwrap().len(), 5);
    // Walker's 2-wide task vector cannot feed Hurdler's 14.
    let o = preco([
        "eval",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--task",
        "Hurdler-v0",
    ]);
    assert_code(&o, 2, "eval on a wider task");
    assert!(stderr(&o).contains("Hurdler-v0"), "{}", stderr(&o));
    // A corrupt checkpoint is named in the error.
    std::fs::write(&ckpt, b"not a checkpoint").unwrap();
    let o = preco([
        "eval",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--task",
        "Walker-v0",
    ]);
    assert_code(&o, 2, "corrupt checkpoint");
    assert!(
        stderr(&o).contains("checkpoint.safetensors"),
        "{}",
        stderr(&o)
    );
}

/// The fixed body of [`train_control_only_walker`].
const FIXED_WALKER: [[i64; 3]; 3] = [[0, 0, 0], [3, 3, 3], [3, 1, 3]];

/// A one-iteration control-only Walker-v0 run of a tiny network on
/// [`FIXED_WALKER`] in `tmp/run`; its checkpoint's path.
fn train_control_only_walker(tmp: &TempDir) -> PathBuf {
    let robot = tmp.path("robot.json");
    let body = FIXED_WALKER;
    std::fs::write(&robot, serde_json::json!({ "body": body }).to_string()).unwrap();
    let out = tmp.path("run");
    let o = preco([
        "train",
        "--tasks",
        "Walker-v0",
        "--robot",
        robot.to_str().unwrap(),
        "--iterations",
        "1",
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
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_code(&o, 0, "control-only train");
    out.join("checkpoint.safetensors")
}

#[test]
fn eval_of_a_control_only_run_evaluates_its_fixed_body() {
    let tmp = TempDir::new("eval-fixed");
    let body = FIXED_WALKER;
    let checkpoint = train_control_only_walker(&tmp);
    let o = preco([
        "eval",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--task",
        "Walker-v0",
        "--json",
    ]);
    assert_code(&o, 0, "eval");
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["results"][0]["body"], serde_json::json!(body), "{v}");
    assert_eq!(v["results"][0]["design_success"], true);
}

#[test]
fn render_and_the_dashboard_draw_the_episode_eval_scores_and_refuse_a_bad_view_or_task_by_name() {
    let tmp = TempDir::new("render");
    let body = FIXED_WALKER;
    let checkpoint = train_control_only_walker(&tmp);
    let checkpoint = checkpoint.to_str().unwrap();
    let o = preco([
        "eval",
        "--checkpoint",
        checkpoint,
        "--task",
        "Walker-v0",
        "--json",
    ]);
    assert_code(&o, 0, "eval");
    let eval: Value = serde_json::from_str(&stdout(&o)).unwrap();
    let gif_path = tmp.path("walk.gif");
    let render = |extra: &[&str]| {
        let mut args = vec![
            "render",
            "--checkpoint",
            checkpoint,
            "--task",
            "Walker-v0",
            "--out",
            gif_path.to_str().unwrap(),
            "--json",
        ];
        args.extend_from_slice(extra);
        preco(args)
    };
    let o = render(&["--every", "7", "--cell-px", "4"]);
    assert_code(&o, 0, "render");
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    // The same episode as eval's, to the bit.
    assert_eq!(v["return"], eval["results"][0]["return"], "{v}");
    assert_eq!(v["steps"], eval["results"][0]["steps"], "{v}");
    assert_eq!(v["body"], serde_json::json!(body), "{v}");
    // The first state, every 7th control step after it, and the last.
    let steps = v["steps"].as_u64().unwrap();
    let frames = v["frames"].as_u64().unwrap();
    let expected = steps / 7 + 1 + u64::from(!steps.is_multiple_of(7));
    assert_eq!(frames, expected, "{v}");
    let bytes = std::fs::read(&gif_path).unwrap();
    assert_eq!(v["bytes"].as_u64().unwrap(), bytes.len() as u64);
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::Indexed);
    let mut decoder = options.clone().read_info(bytes.as_slice()).unwrap();
    assert_eq!((decoder.width(), decoder.height()), (160, 80));
    let mut decoded = 0;
    while let Some(frame) = decoder.read_next_frame().unwrap() {
        assert_eq!(frame.delay, 4);
        // Each frame is captioned (the caption's text is palette index 7).
        assert!(frame.buffer.contains(&7), "frame {decoded} has a caption");
        decoded += 1;
    }
    assert_eq!(decoded, frames);
    let o = render(&["--every", "7", "--cell-px", "4", "--no-caption"]);
    assert_code(&o, 0, "render without captions");
    let plain = std::fs::read(&gif_path).unwrap();
    let mut decoder = options.read_info(plain.as_slice()).unwrap();
    while let Some(frame) = decoder.read_next_frame().unwrap() {
        assert!(!frame.buffer.contains(&7), "no caption with --no-caption");
    }
    // The same command writes the same bytes.
    assert_code(
        &render(&["--every", "7", "--cell-px", "4"]),
        0,
        "render again",
    );
    assert_eq!(std::fs::read(&gif_path).unwrap(), bytes);

    let o = render(&["--view", "40by20"]);
    assert_code(&o, 2, "bad view");
    assert!(
        stderr(&o).contains("--view \"40by20\": expected WIDTHxHEIGHT"),
        "{}",
        stderr(&o)
    );
    let o = render(&["--view", "0x20"]);
    assert_code(&o, 2, "empty view");
    assert!(stderr(&o).contains("at least 1 voxel"), "{}", stderr(&o));
    let o = render(&["--cell-px", "1000"]);
    assert_code(&o, 2, "huge frame");
    assert!(
        stderr(&o).contains("40000x20000 pixels is too large"),
        "{}",
        stderr(&o)
    );
    let o = preco([
        "render",
        "--checkpoint",
        checkpoint,
        "--task",
        "Walker-v9",
        "--out",
        tmp.path("x.gif").to_str().unwrap(),
    ]);
    assert_code(&o, 2, "unknown task");
    assert!(stderr(&o).contains("Walker-v9"), "{}", stderr(&o));
    assert!(!tmp.path("x.gif").exists());
    // What was written stays when a later render fails.
    assert_eq!(std::fs::read(&gif_path).unwrap(), bytes);

    // The dashboard over the same folder draws the same episode, to the
    // byte, as `preco render` at its defaults, and stops on SIGTERM.
    let default_gif = tmp.path("default.gif");
    let o = preco([
        "render",
        "--checkpoint",
        checkpoint,
        "--task",
        "Walker-v0",
        "--out",
        default_gif.to_str().unwrap(),
    ]);
    assert_code(&o, 0, "render at the defaults");
    /// Kills the server if an assertion fails first.
    struct Server(std::process::Child);
    impl Drop for Server {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut server = Server(
        Command::new(env!("CARGO_BIN_EXE_preco"))
            .args([
                "dashboard",
                "--runs",
                tmp.0.to_str().unwrap(),
                "--listen",
                "127.0.0.1:0",
                "--max-waiting",
                "0",
            ])
            .env("RUST_LOG", "warn")
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let child = &mut server.0;
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(child.stdout.take().unwrap()),
        &mut line,
    )
    .unwrap();
    let addr = line
        .split("http://")
        .nth(1)
        .and_then(|r| r.split('/').next())
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();
    let http_get = |target: &str| {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(&addr).unwrap();
        write!(
            s,
            "GET {target} HTTP/1.1\r\nHost: t\r\nConnection: close\r\n\r\n"
        )
        .unwrap();
        let mut raw = Vec::new();
        s.read_to_end(&mut raw).unwrap();
        let split = raw.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
        (
            String::from_utf8_lossy(&raw[..split]).to_string(),
            raw[split + 4..].to_vec(),
        )
    };
    let (head, page) = http_get("/");
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(String::from_utf8_lossy(&page).contains("href=\"run?path=run\""));
    let (head, page) = http_get("/run?path=run");
    assert!(
        String::from_utf8_lossy(&page).contains("episode.gif?path=run&amp;task=Walker-v0"),
        "{head}"
    );
    let (head, episode) = http_get("/episode.gif?path=run&task=Walker-v0");
    assert!(head.contains("image/gif"), "{head}");
    assert_eq!(episode, std::fs::read(&default_gif).unwrap());
    // Six at once with no room to wait: one draws, the ones that arrive
    // while it does are refused as busy, and the server answers them all.
    let answers: Vec<(String, Vec<u8>)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..6)
            .map(|_| scope.spawn(|| http_get("/episode.gif?path=run&task=Walker-v0")))
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let mut drawn = 0;
    for (head, body) in &answers {
        if head.starts_with("HTTP/1.1 200") {
            assert_eq!(body, &episode, "every episode served is the same bytes");
            drawn += 1;
        } else {
            assert!(head.starts_with("HTTP/1.1 503"), "{head}");
            assert!(String::from_utf8_lossy(body).contains("retry"), "{head}");
        }
    }
    assert!(drawn >= 1 && drawn < answers.len(), "{drawn} of 6 drawn");
    let (head, _) = http_get("/healthz");
    assert!(
        head.starts_with("HTTP/1.1 200"),
        "healthy after the burst: {head}"
    );
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    assert_eq!(
        child.wait().unwrap().code(),
        Some(0),
        "a clean stop on SIGTERM"
    );
    // Refused as usage errors (exit 2), each naming what is wrong.
    let runs = tmp.0.to_str().unwrap().to_string();
    let no_runs = tmp.path("nope").to_str().unwrap().to_string();
    let no_token = tmp.path("no-token").to_str().unwrap().to_string();
    let refusals: [(&str, Vec<&str>, &str); 3] = [
        (
            "a dashboard beyond loopback",
            vec!["--runs", &runs, "--listen", "0.0.0.0:0"],
            "loopback only",
        ),
        (
            "a missing runs folder",
            vec!["--runs", &no_runs, "--listen", "127.0.0.1:0"],
            "nope",
        ),
        (
            "a coordinator's token file that is missing",
            vec![
                "--runs",
                &runs,
                "--listen",
                "127.0.0.1:0",
                "--coordinator",
                "127.0.0.1:1",
                "--token-file",
                &no_token,
            ],
            "no-token",
        ),
    ];
    for (what, args, named) in refusals {
        let mut all = vec!["dashboard"];
        all.extend(args);
        let o = preco(all);
        assert_code(&o, 2, what);
        assert!(stderr(&o).contains(named), "{what}: {}", stderr(&o));
    }
}

#[test]
fn train_with_a_negative_or_nan_design_weight_or_design_entropy_coefficient_is_an_error_naming_the_setting(
) {
    let tmp = TempDir::new("train-design-weight");
    let out = tmp.path("run");
    for (arg, field, shown) in [
        ("--design-weight=-1", "design_weight", "-1"),
        ("--design-weight=nan", "design_weight", "NaN"),
        ("--design-entropy-coef=-0.5", "design_entropy_coef", "-0.5"),
        ("--design-entropy-coef=inf", "design_entropy_coef", "inf"),
    ] {
        let o = preco([
            "train",
            "--tasks",
            "Walker-v0",
            arg,
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ]);
        assert_code(&o, 2, arg);
        let e = stderr(&o);
        assert!(
            e.contains(&format!("ppo.{field} = {shown}: must be a number ≥ 0"))
                && !e.contains("panicked"),
            "{e}"
        );
        assert!(!out.join("metrics.csv").exists(), "{arg} started a run");
    }
    // CuCo keeps its reference's loss: the flags are refused by name.
    for flag in ["--design-weight", "--design-entropy-coef"] {
        let o = preco([
            "train",
            "--algo",
            "cuco",
            "--tasks",
            "Walker-v0",
            flag,
            "2",
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ]);
        assert_ne!(o.status.code(), Some(0), "{flag}");
        let e = stderr(&o);
        assert!(
            e.contains(
                "--design-weight, --design-weight-iterations, --design-entropy-coef, --design-lr-scale, \
                 --design-batch-iterations and --design-baseline do not apply to --algo cuco"
            ) && !e.contains("panicked"),
            "{e}"
        );
    }
}

/// The resolved settings `preco train --tasks Walker-v0 EXTRA` would run
/// with (`--print-config`), as JSON.
fn walker_settings(out: &str, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "train",
        "--tasks",
        "Walker-v0",
        "--out",
        out,
        "--print-config",
    ];
    args.extend_from_slice(extra);
    let o = preco(args);
    assert_code(&o, 0, "--print-config");
    serde_json::from_str(&stdout(&o)).unwrap()
}

#[test]
fn a_design_learning_rate_scale_shows_in_the_settings_and_a_bad_one_or_one_for_cuco_is_refused_by_name(
) {
    let tmp = TempDir::new("train-design-lr-scale");
    let out = tmp.path("run");
    let out = out.to_str().unwrap();
    let settings = |extra: &[&str]| walker_settings(out, extra);
    let plain = settings(&[]);
    assert!(
        plain["train"]["ppo"].get("design_lr_scale").is_none(),
        "unset stays out of the settings (and the checkpoint's bytes): {plain}"
    );
    let scaled = settings(&["--design-lr-scale", "0.25"]);
    assert_eq!(scaled["train"]["ppo"]["design_lr_scale"], 0.25, "{scaled}");
    for (arg, shown) in [
        ("--design-lr-scale=0", "0"),
        ("--design-lr-scale=-1", "-1"),
        ("--design-lr-scale=nan", "NaN"),
    ] {
        let o = preco([
            "train",
            "--tasks",
            "Walker-v0",
            arg,
            "--out",
            out,
            "--quiet",
        ]);
        assert_code(&o, 2, arg);
        let e = stderr(&o);
        assert!(
            e.contains(&format!(
                "ppo.design_lr_scale = {shown}: must be a positive number"
            )) && !e.contains("panicked"),
            "{e}"
        );
        assert!(
            !tmp.path("run").join("metrics.csv").exists(),
            "{arg} started a run"
        );
    }
    refused_for_algorithms(out, &["cuco", "ga"], "--design-lr-scale", "0.5");
}

/// A named PPO option's resolved setting `ppo.KEY` with `flags` given,
/// after checking that without them it stays out of the settings (and so
/// out of the checkpoint's bytes).
fn ppo_option_setting(out: &str, key: &str, flags: &[&str]) -> serde_json::Value {
    let plain = walker_settings(out, &[]);
    assert!(
        plain["train"]["ppo"].get(key).is_none(),
        "unset stays out of the settings: {plain}"
    );
    walker_settings(out, flags)["train"]["ppo"][key].clone()
}

/// `preco train --tasks Walker-v0 EXTRA --out OUT --quiet`.
fn walker_train(out: &str, extra: &[&str]) -> Output {
    let mut args = vec!["train", "--tasks", "Walker-v0"];
    args.extend_from_slice(extra);
    args.extend(["--out", out, "--quiet"]);
    preco(args)
}

/// `preco train --tasks Walker-v0 FLAG VALUE --out OUT` refused as a usage
/// error (exit 2) without a panic or a metrics file: its stderr.
fn walker_refusal(out: &str, flag: &str, value: &str) -> String {
    let o = walker_train(out, &[flag, value]);
    assert_code(&o, 2, &format!("{flag} {value}"));
    let e = stderr(&o);
    assert!(!e.contains("panicked"), "{e}");
    assert!(!std::path::Path::new(out).join("metrics.csv").exists());
    e
}

/// `preco train --algo A --tasks Walker-v0 FLAG VALUE` fails, naming the
/// flag, for every algorithm given.
fn refused_for_algorithms(out: &str, algos: &[&str], flag: &str, value: &str) {
    for &algo in algos {
        let o = walker_train(out, &["--algo", algo, flag, value]);
        assert_ne!(o.status.code(), Some(0), "{algo}");
        let e = stderr(&o);
        assert!(e.contains(flag) && !e.contains("panicked"), "{algo}: {e}");
    }
}

#[test]
fn a_design_batch_shows_in_the_settings_and_one_of_zero_or_for_another_algorithm_is_refused_by_name(
) {
    let tmp = TempDir::new("train-design-batch");
    let out = tmp.path("run");
    let out = out.to_str().unwrap();
    assert_eq!(
        ppo_option_setting(
            out,
            "design_batch_iterations",
            &["--design-batch-iterations", "4"]
        ),
        4
    );
    let e = walker_refusal(out, "--design-batch-iterations", "0");
    assert!(
        e.contains("ppo.design_batch_iterations = 0: must be at least 1"),
        "{e}"
    );
    refused_for_algorithms(
        out,
        &["cuco", "ga", "meco"],
        "--design-batch-iterations",
        "4",
    );
}

#[test]
fn a_population_design_baseline_shows_in_the_settings_and_a_bad_one_or_one_for_cuco_or_ga_is_refused_by_name(
) {
    let tmp = TempDir::new("train-design-baseline");
    let out = tmp.path("run");
    let out = out.to_str().unwrap();
    assert_eq!(
        ppo_option_setting(out, "design_baseline", &["--design-baseline", "population"]),
        "population"
    );
    let e = walker_refusal(out, "--design-baseline", "pop");
    assert!(
        e.contains("--design-baseline")
            && e.contains("\"pop\" is not a design baseline (critic, population, episode)"),
        "{e}"
    );
    refused_for_algorithms(out, &["cuco", "ga"], "--design-baseline", "population");
}

#[test]
fn an_episode_design_baseline_shows_in_the_settings_and_one_for_meco_cuco_ga_or_a_design_batch_is_refused_by_name(
) {
    let tmp = TempDir::new("train-episode-baseline");
    let out = tmp.path("run");
    let out = out.to_str().unwrap();
    assert_eq!(
        ppo_option_setting(out, "design_baseline", &["--design-baseline", "episode"]),
        "episode"
    );
    refused_for_algorithms(out, &["meco", "cuco", "ga"], "--design-baseline", "episode");
    let o = walker_train(
        out,
        &[
            "--design-baseline",
            "episode",
            "--design-batch-iterations",
            "2",
        ],
    );
    assert_ne!(o.status.code(), Some(0));
    let e = stderr(&o);
    assert!(
        e.contains(
            "ppo.design_batch_iterations = 2: does not combine with design_baseline = episode"
        ) && !e.contains("panicked"),
        "{e}"
    );
}

#[test]
fn bodies_living_several_episodes_show_in_the_settings_and_without_an_episode_baseline_or_for_another_algorithm_are_refused_by_name(
) {
    let tmp = TempDir::new("train-body-episodes");
    let out = tmp.path("run");
    let out = out.to_str().unwrap();
    let held = ["--design-baseline", "episode", "--body-episodes", "3"];
    assert_eq!(ppo_option_setting(out, "body_episodes", &held), 3);
    let o = walker_train(out, &["--body-episodes", "3"]);
    assert_ne!(o.status.code(), Some(0));
    let e = stderr(&o);
    assert!(
        e.contains("ppo.body_episodes = 3: needs design_baseline = episode")
            && !e.contains("panicked"),
        "{e}"
    );
    for algo in ["meco", "cuco", "ga"] {
        let mut args = vec!["--algo", algo];
        args.extend_from_slice(&held);
        let o = walker_train(out, &args);
        assert_ne!(o.status.code(), Some(0), "{algo}");
        let e = stderr(&o);
        assert!(
            (e.contains("--body-episodes") || e.contains("--design-baseline"))
                && !e.contains("panicked"),
            "{algo}: {e}"
        );
    }
}

#[test]
fn an_empty_floor_shows_in_the_settings_and_a_bad_one_one_without_a_probability_or_one_for_another_algorithm_is_refused_by_name(
) {
    let tmp = TempDir::new("train-empty-floor");
    let out = tmp.path("run");
    let out = out.to_str().unwrap();
    let floor = ppo_option_setting(
        out,
        "empty_floor",
        &["--empty-floor", "0.2", "--empty-floor-iterations", "30"],
    );
    assert_eq!(
        floor,
        serde_json::json!({"probability": 0.2, "iterations": 30})
    );
    let o = walker_train(out, &["--empty-floor", "1.5", "--iterations", "1"]);
    assert_ne!(o.status.code(), Some(0));
    let e = stderr(&o);
    assert!(
        e.contains("ppo.empty_floor.probability = 1.5") && !e.contains("panicked"),
        "{e}"
    );
    let e = walker_refusal(out, "--empty-floor-iterations", "30");
    assert!(e.contains("--empty-floor"), "{e}");
    refused_for_algorithms(out, &["meco", "cuco", "ga"], "--empty-floor", "0.2");
}

#[test]
fn a_rule_for_invalid_designs_shows_in_the_settings_and_a_bad_one_or_one_without_a_design_is_refused_by_name(
) {
    let tmp = TempDir::new("train-invalid-design");
    let out = tmp.path("run");
    let out = out.to_str().unwrap();
    let robot = tmp.path("block.json");
    std::fs::write(&robot, r#"{"body": [[3,3],[3,3]], "connections": null}"#).unwrap();
    let robot = robot.to_str().unwrap();
    let run = |extra: &[&str]| {
        let mut args = vec!["train", "--tasks", "Walker-v0", "--out", out];
        args.extend_from_slice(extra);
        preco(args)
    };
    let settings = |extra: &[&str]| walker_settings(out, extra);
    let plain = settings(&[]);
    assert!(
        plain["train"].get("invalid_design").is_none(),
        "the reference's rule stays out of the settings (and the checkpoint's bytes): {plain}"
    );
    let repaired = settings(&["--invalid-design", "keep-largest-part"]);
    assert_eq!(
        repaired["train"]["invalid_design"], "keep-largest-part",
        "{repaired}"
    );
    let ended = settings(&["--invalid-design", "end"]);
    assert!(ended["train"].get("invalid_design").is_none(), "{ended}");
    let o = run(&["--invalid-design", "repair", "--quiet"]);
    assert_code(&o, 2, "--invalid-design repair");
    let e = stderr(&o);
    assert!(
        e.contains("--invalid-design")
            && e.contains("\"repair\" is not a rule for invalid designs (end, keep-largest-part)")
            && !e.contains("panicked"),
        "{e}"
    );
    let refusals: [(&[&str], &str); 3] = [
        (
            &["--robot", robot],
            "invalid_design = keep-largest-part: a fixed_robot has no design to repair",
        ),
        (
            &["--algo", "cuco"],
            "invalid_design = keep-largest-part: CuCo's NCA designer",
        ),
        (&["--algo", "ga"], "--invalid-design"),
    ];
    for (extra, want) in refusals {
        let mut args = vec!["--invalid-design", "keep-largest-part", "--quiet"];
        args.extend_from_slice(extra);
        let o = run(&args);
        assert_ne!(o.status.code(), Some(0), "{extra:?}");
        let e = stderr(&o);
        assert!(
            e.contains(want) && !e.contains("panicked"),
            "{extra:?}: {e}"
        );
        assert!(
            !tmp.path("run").join("metrics.csv").exists(),
            "{extra:?} started a run"
        );
    }
}

#[test]
fn train_with_a_value_clip_that_is_not_surrogate_off_or_a_positive_number_is_an_error_naming_the_flag(
) {
    let tmp = TempDir::new("train-value-clip");
    let out = tmp.path("run");
    for value in ["-1", "0", "nan", "inf", "loose", ""] {
        let arg = format!("--value-clip={value}");
        let o = preco([
            "train",
            "--tasks",
            "Walker-v0",
            &arg,
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ]);
        assert_code(&o, 2, &arg);
        let e = stderr(&o);
        assert!(
            e.contains("--value-clip")
                && e.contains(&format!(
                    "{value:?} is not a value clip (surrogate, off, or a number > 0)"
                ))
                && !e.contains("panicked"),
            "{e}"
        );
        assert!(!out.exists(), "{arg} started a run");
    }
    // The GA's inner PPO is the spec's own; the flag is refused by name.
    let o = preco([
        "train",
        "--algo",
        "ga",
        "--tasks",
        "Walker-v0",
        "--value-clip",
        "off",
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert_code(&o, 2, "--algo ga --value-clip off");
    let e = stderr(&o);
    assert!(
        e.contains("--value-clip do not apply") && !e.contains("panicked"),
        "{e}"
    );
}

#[test]
fn print_config_shows_the_resolved_settings_of_a_new_run_and_writes_nothing() {
    let tmp = TempDir::new("print-config");
    let out = tmp.path("run");
    let out_s = out.to_str().unwrap();
    let json = |args: &[&str]| -> serde_json::Value {
        let o = preco(
            args.iter()
                .copied()
                .chain(["--print-config", "--out", out_s]),
        );
        assert_code(&o, 0, &args.join(" "));
        serde_json::from_str(&stdout(&o)).unwrap_or_else(|e| panic!("{e}: {}", stdout(&o)))
    };
    let v = json(&[
        "train",
        "--tasks",
        "Walker-v0",
        "--value-clip",
        "off",
        "--lr",
        "5e-4",
    ]);
    assert_eq!(v["algo"], "preco");
    let t = &v["train"];
    // Resolved: the small preset's sizes, one task's design weight (D37),
    // the task vector's width, the flags.
    assert_eq!(t["tasks"], serde_json::json!(["Walker-v0"]));
    assert_eq!(t["iterations"], 60);
    assert_eq!(t["policy"]["n_cells"], 25);
    assert_eq!(t["policy"]["other_dim"], 2);
    assert_eq!(t["ppo"]["design_weight"], 1.0);
    assert_eq!(t["ppo"]["value_clip"], "off");
    assert_eq!(t["ppo"]["lr"], 5e-4);
    assert!(!out.exists(), "--print-config wrote {}", out.display());
    // Each algorithm shows its own settings.
    assert_eq!(
        json(&["train", "--algo", "preco-sep"])["train"]["policy"]["variant"],
        "separate"
    );
    let m = json(&["train", "--algo", "meco", "--meta-lr", "0.5"]);
    assert_eq!(m["meco"]["meta_lr"], 0.5);
    assert_eq!(m["train"]["tasks"].as_array().unwrap().len(), 4);
    assert!(json(&["train", "--algo", "cuco", "--tasks", "Walker-v0"])["cuco"].is_object());
    let g = json(&[
        "train",
        "--algo",
        "ga",
        "--tasks",
        "Walker-v0",
        "--population",
        "6",
    ]);
    assert_eq!(g["ga"]["population"], 6);
    assert!(!out.exists());
    // It refuses what the run would refuse, and a resumed run's settings are
    // its checkpoint's.
    for (args, needle) in [
        (&["train", "--value-clip", "0"][..], "is not a value clip"),
        (
            &["train", "--algo", "ga", "--lr", "1e-3"][..],
            "--lr do not apply",
        ),
        (&["train", "--meta-lr", "0.5"][..], "add --algo meco"),
        (
            &["train", "--resume"][..],
            "--print-config shows the settings of a new run",
        ),
    ] {
        let o = preco(
            args.iter()
                .copied()
                .chain(["--print-config", "--out", out_s]),
        );
        assert_code(&o, 2, &args.join(" "));
        assert!(stderr(&o).contains(needle), "{args:?}: {}", stderr(&o));
    }
}

#[test]
fn train_with_a_zero_network_size_is_an_error_naming_the_flag_or_the_file() {
    let tmp = TempDir::new("train-zero");
    let out = tmp.path("run");
    for (flag, field) in [
        ("--d-model", "d_model"),
        ("--layers", "layers"),
        ("--d-ff", "d_ff"),
    ] {
        let o = preco([
            "train",
            "--tasks",
            "Walker-v0",
            flag,
            "0",
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ]);
        assert_code(&o, 2, flag);
        let e = stderr(&o);
        assert!(
            e.contains(&format!("{flag} 0: {field}: 0 (must be ≥ 1)")) && !e.contains("panicked"),
            "{e}"
        );
    }
    // A config file with 0 layers is named, with the field.
    let config = tmp.path("config.json");
    let mut c: Value = serde_json::from_str(
        r#"{"tasks":["Walker-v0"],"iterations":1,"steps_per_task":64,"envs_per_task":2,
            "seed":0,"width":5,"height":5,"eval_interval":1,"checkpoint_interval":1,
            "lr_horizon":null}"#,
    )
    .unwrap();
    c["policy"] = serde_json::json!({
        "variant": "shared", "n_cells": 25, "token_dim": 54, "other_dim": 0, "layers": 0,
        "heads": 1, "d_model": 16, "d_ff": 32, "decoder_hidden": 16, "action_std": 0.2,
        "critic_output_relu": false
    });
    c["ppo"] = serde_json::json!({
        "gamma": 0.99, "gae_lambda": 0.95, "clip": 0.1, "value_coef": 0.5,
        "entropy_coef": 0.01, "lr": 2.5e-4, "adam_eps": 1e-5, "max_grad_norm": 0.5,
        "epochs": 1, "minibatches": 2
    });
    write_json(&config, &c);
    let o = preco([
        "train",
        "--config",
        config.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert_code(&o, 2, "config file with 0 layers");
    let e = stderr(&o);
    assert!(
        e.contains("config.json") && e.contains("policy.layers: 0 (must be ≥ 1)"),
        "{e}"
    );
}

/// `preco` with info-level logs (the run's log lines on stderr).
fn preco_logged<I, S>(args: I) -> Output
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    Command::new(env!("CARGO_BIN_EXE_preco"))
        .args(args)
        .env("RUST_LOG", "info")
        .output()
        .expect("run the preco binary")
}

/// The values of column `name` of a metrics CSV, as written.
fn csv_column(path: &Path, name: &str) -> Vec<String> {
    let csv = std::fs::read_to_string(path).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = header
        .iter()
        .position(|&h| h == name)
        .unwrap_or_else(|| panic!("no column {name} in {csv}"));
    lines
        .map(|l| l.split(',').nth(col).unwrap().to_string())
        .collect()
}

#[test]
fn extending_a_run_on_resume_extends_its_learning_rate_decay_and_logs_the_schedule() {
    let tmp = TempDir::new("extend");
    let run = |out: &Path, iterations: &str| {
        preco_logged([
            "train",
            "--tasks",
            "Walker-v0",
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
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ])
    };
    // The issue's case: 2 iterations, then --resume --iterations 5.
    let extended = tmp.path("extended");
    let o = run(&extended, "2");
    assert_code(&o, 0, "2 iterations");
    assert!(
        stderr(&o)
            .contains("lr schedule: linear 2.5e-4 → 0 over 2 iterations (the run's --iterations)"),
        "{}",
        stderr(&o)
    );
    let o = preco_logged([
        "train",
        "--out",
        extended.to_str().unwrap(),
        "--resume",
        "--iterations",
        "5",
        "--quiet",
    ]);
    assert_code(&o, 0, "resume to 5 iterations");
    assert!(
        stderr(&o).contains(
            "lr schedule: linear 2.5e-4 → 0 over 5 iterations (horizon extended from 2 by \
             --iterations on resume); resuming at iteration 2 with lr 1.5e-4"
        ),
        "{}",
        stderr(&o)
    );
    let metrics = extended.join("metrics.csv");
    let lr = csv_column(&metrics, "lr");
    let loss = csv_column(&metrics, "policy_loss");
    let kl = csv_column(&metrics, "approx_kl");
    assert_eq!(lr.len(), 5, "{lr:?}");
    for j in 2..5 {
        let (lr, loss, kl): (f64, f64, f64) = (
            lr[j].parse().unwrap(),
            loss[j].parse().unwrap(),
            kl[j].parse().unwrap(),
        );
        assert!(lr > 0.0, "iteration {j}: lr {lr}");
        assert!(
            loss != 0.0 && loss.is_finite(),
            "iteration {j}: policy loss {loss}"
        );
        assert!(
            kl != 0.0,
            "iteration {j}: the update did not move the policy"
        );
    }
    // The added iterations run at exactly the learning rates of a run
    // planned with 5 iterations from the start; the first two kept theirs.
    let one_go = tmp.path("one-go");
    assert_code(&run(&one_go, "5"), 0, "5 iterations in one go");
    let planned = csv_column(&one_go.join("metrics.csv"), "lr");
    assert_eq!(lr[2..], planned[2..], "{lr:?} vs {planned:?}");
    let first: Vec<f64> = lr[..2].iter().map(|v| v.parse().unwrap()).collect();
    assert_eq!(first, [2.5e-4, 1.25e-4]);
    // An explicit --lr-horizon is kept on resume, and the iterations past
    // it are announced as running at lr 0.
    let explicit = tmp.path("explicit");
    let mut args: Vec<String> = ["train"]
        .iter()
        .chain(SMALL_RUN.iter())
        .chain(["--lr-horizon", "2", "--out"].iter())
        .map(|s| s.to_string())
        .collect();
    args.push(explicit.to_str().unwrap().into());
    assert_code(&preco(&args), 0, "1 iteration with --lr-horizon 2");
    let o = preco_logged([
        "train",
        "--out",
        explicit.to_str().unwrap(),
        "--resume",
        "--iterations",
        "3",
        "--quiet",
    ]);
    assert_code(&o, 0, "resume to 3 iterations");
    assert!(
        stderr(&o).contains(
            "lr schedule: linear 2.5e-4 → 0 over 2 iterations (a fixed horizon: --lr-horizon, or the main job's \
             (D34)); resuming at \
             iteration 1 with lr 1.25e-4; iteration 2 runs at lr 0"
        ),
        "{}",
        stderr(&o)
    );
    let lr = csv_column(&explicit.join("metrics.csv"), "lr");
    assert_eq!(lr[2].parse::<f64>().unwrap(), 0.0, "{lr:?}");
}

#[test]
fn finetune_continues_a_pretrained_run_on_a_new_task_resumes_and_refuses_bad_input() {
    let tmp = TempDir::new("finetune");
    // Pre-training on UpStepper-v0 too gives the network a task vector wide
    // enough for BridgeWalker-v0's 3 values (Walker-v0 alone has 2).
    let pre = tmp.path("pre");
    let mut small = SMALL_RUN;
    small[1] = "Walker-v0,UpStepper-v0";
    let mut args = vec!["train", "--out", pre.to_str().unwrap()];
    args.extend(small);
    assert_code(&preco(&args), 0, "pre-training");
    let narrow = tmp.path("narrow");
    let mut args = vec!["train", "--out", narrow.to_str().unwrap()];
    args.extend(SMALL_RUN);
    assert_code(&preco(&args), 0, "pre-training on Walker-v0 alone");
    let budget = ["--steps-per-task", "64", "--envs-per-task", "2", "--quiet"];
    let finetune = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "finetune",
            "--from",
            pre.to_str().unwrap(),
            "--task",
            "BridgeWalker-v0",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend(budget);
        args.extend(extra);
        preco(&args)
    };
    // Two iterations at once, and one then resumed to two: the same bytes.
    let whole = tmp.path("whole");
    assert_code(&finetune(&whole, &["--iterations", "2"]), 0, "fine-tune");
    let cols = csv_column(&whole.join("metrics.csv"), "eval/BridgeWalker-v0");
    assert_eq!(cols.len(), 2, "two iterations on the new task");
    let split = tmp.path("split");
    assert_code(
        &finetune(&split, &["--iterations", "1"]),
        0,
        "fine-tune, 1 iteration",
    );
    let o = preco([
        "finetune",
        "--from",
        pre.to_str().unwrap(),
        "--task",
        "BridgeWalker-v0",
        "--out",
        split.to_str().unwrap(),
        "--resume",
        "--iterations",
        "2",
        "--quiet",
    ]);
    assert_code(&o, 0, "resumed fine-tune");
    assert!(
        std::fs::read(whole.join("policy.safetensors")).unwrap()
            == std::fs::read(split.join("policy.safetensors")).unwrap(),
        "a resumed fine-tune differs from an uninterrupted one"
    );
    // Its checkpoint evaluates like any run's, on the task it was tuned on.
    let o = preco([
        "eval",
        "--checkpoint",
        whole.join("checkpoint.safetensors").to_str().unwrap(),
        "--task",
        "BridgeWalker-v0",
        "--json",
    ]);
    assert_code(&o, 0, "eval of the fine-tuned run");
    assert!(
        stdout(&o).contains("\"statistics\":\"own\""),
        "{}",
        stdout(&o)
    );
    // Bad input is refused, naming what is wrong.
    let bad = tmp.path("bad");
    for (extra, expect) in [
        (vec!["--layers", "3"], "--layers"),
        (vec!["--d-model", "64"], "keeps the network"),
        (vec!["--tasks", "Walker-v0"], "--task"),
    ] {
        let o = finetune(&bad, &extra);
        assert_code(&o, 2, expect);
        assert!(stderr(&o).contains(expect), "{expect}: {}", stderr(&o));
    }
    let o = preco([
        "finetune",
        "--from",
        tmp.path("nothing-here").to_str().unwrap(),
        "--task",
        "BridgeWalker-v0",
        "--out",
        bad.to_str().unwrap(),
    ]);
    assert_code(&o, 2, "missing source");
    assert!(stderr(&o).contains("nothing-here"), "{}", stderr(&o));
    let o = preco([
        "finetune",
        "--from",
        pre.join("policy.safetensors").to_str().unwrap(),
        "--task",
        "BridgeWalker-v0",
        "--out",
        bad.to_str().unwrap(),
    ]);
    assert_code(&o, 2, "weights without a run");
    assert!(stderr(&o).contains("policy.safetensors"), "{}", stderr(&o));
    let o = preco([
        "finetune",
        "--from",
        pre.to_str().unwrap(),
        "--task",
        "NoSuchTask-v9",
        "--out",
        bad.to_str().unwrap(),
    ]);
    assert_code(&o, 2, "unknown task");
    assert!(stderr(&o).contains("NoSuchTask-v9"), "{}", stderr(&o));
    let o = preco([
        "finetune",
        "--from",
        narrow.to_str().unwrap(),
        "--task",
        "BridgeWalker-v0",
        "--out",
        bad.to_str().unwrap(),
    ]);
    assert_code(&o, 2, "a task vector wider than the network's");
    assert!(stderr(&o).contains("3-wide task vector"), "{}", stderr(&o));
    assert!(!bad.join("checkpoint.safetensors").exists());
}

#[test]
fn train_algo_meco_runs_resumes_as_meco_and_its_checkpoint_evaluates() {
    let tmp = TempDir::new("meco");
    let out = tmp.0.join("run");
    let out_s = out.to_str().unwrap();
    // MeCo settings without --algo meco are refused, by name.
    let mut args = vec!["train", "--out", out_s, "--inner-iterations", "2"];
    args.extend(SMALL_RUN);
    let o = preco(&args);
    assert_code(&o, 2, "--inner-iterations without --algo meco");
    assert!(stderr(&o).contains("--algo meco"), "{}", stderr(&o));
    args.extend(["--algo", "meco", "--meta-lr", "0.5"]);
    assert_code(&preco(&args), 0, "a MeCo run");
    let metrics = out.join("metrics.csv");
    assert_eq!(csv_column(&metrics, "iteration"), ["0"]);
    assert_eq!(csv_column(&metrics, "timesteps"), ["128"]);
    assert_eq!(csv_column(&metrics, "policy_iterations"), ["2"]);
    assert!(csv_column(&metrics, "eval_score")[0].parse::<f64>().is_ok());
    assert!(out.join("best_design.json").exists() && out.join("policy.safetensors").exists());
    // --resume continues it as MeCo without --algo, keeping its settings.
    let o = preco([
        "train",
        "--out",
        out_s,
        "--resume",
        "--meta-lr",
        "0.1",
        "--quiet",
    ]);
    assert_code(&o, 2, "resume changing the meta-lr");
    assert!(stderr(&o).contains("--meta-lr"), "{}", stderr(&o));
    let o = preco([
        "train",
        "--out",
        out_s,
        "--resume",
        "--iterations",
        "2",
        "--quiet",
    ]);
    assert_code(&o, 0, "resume a MeCo run");
    assert!(stdout(&o).contains("MeCo"), "{}", stdout(&o));
    assert_eq!(csv_column(&metrics, "policy_iterations"), ["2", "4"]);
    // The checkpoint is a trained policy for `preco eval`.
    let ckpt = out.join("checkpoint.safetensors");
    let o = preco([
        "eval",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--task",
        "Walker-v0",
        "--json",
    ]);
    assert_code(&o, 0, "eval of a MeCo checkpoint");
    let v: Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(v["iteration"], 2);
    assert_eq!(v["results"][0]["statistics"], "own");
}

#[test]
fn submit_refuses_algorithms_that_run_embedded_only_and_cuco_settings_for_other_jobs() {
    // Refused before any connection: no coordinator listens there.
    let refusal = |args: &[&str], what: &str| {
        let o = preco(args.iter().chain(&["--coordinator", "127.0.0.1:1"]));
        assert_code(&o, 2, what);
        stderr(&o)
    };
    for algo in ["meco", "ga"] {
        let e = refusal(&["submit", "pretrain", "--algo", algo], algo);
        assert!(e.contains("runs embedded only") && e.contains(algo), "{e}");
    }
    let e = refusal(
        &["submit", "pretrain", "--stage-iterations", "2,3"],
        "--stage-iterations without cuco",
    );
    assert!(
        e.contains("--stage-iterations applies to --algo cuco only"),
        "{e}"
    );
    let e = refusal(
        &[
            "submit",
            "pretrain",
            "--algo",
            "cuco",
            "--variant",
            "separate",
        ],
        "--variant with cuco",
    );
    assert!(e.contains("--variant does not apply"), "{e}");
}

#[test]
fn train_algo_cuco_runs_its_curriculum_resumes_and_evaluates() {
    let tmp = TempDir::new("cuco");
    let out = tmp.path("run");
    let run = |extra: &[&str]| {
        let mut args = vec!["train"];
        args.extend(SMALL_RUN);
        args.extend(["--algo", "cuco", "--out", out.to_str().unwrap()]);
        args.extend(extra);
        preco(args)
    };
    // One stage too many, and a CuCo flag without CuCo: errors naming them.
    let o = run(&["--stage-iterations", "1,2,3"]);
    assert_code(&o, 2, "three stage lengths");
    assert!(
        stderr(&o).contains("stage_iterations has 3 values"),
        "{}",
        stderr(&o)
    );
    let o = preco(["train", "--stage-iterations", "1", "--out", "unused"]);
    assert_code(&o, 2, "--stage-iterations without cuco");
    assert!(stderr(&o).contains("--algo cuco"), "{}", stderr(&o));
    let o = run(&["--stage-iterations", "1"]);
    assert_code(&o, 0, "cuco run");
    for f in [
        "cuco.json",
        "stage-3x3/checkpoint.safetensors",
        "stage-5x5/checkpoint.safetensors",
        "checkpoint.safetensors",
        "policy.safetensors",
    ] {
        assert!(out.join(f).exists(), "{f}");
    }
    let m = out.join("metrics.csv");
    assert_eq!(csv_column(&m, "iteration"), ["0", "1"]);
    assert_eq!(csv_column(&m, "stage"), ["0", "1"]);
    assert_eq!(csv_column(&m, "timesteps"), ["64", "128"]);
    let best = read_json(&out.join("best_design.json"));
    assert_eq!(best["width"], 5, "{best}");
    // A finished run resumes to nothing more; its plan cannot change.
    let o = preco([
        "train",
        "--resume",
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_code(&o, 0, "resume of a finished cuco run");
    let o = preco([
        "train",
        "--resume",
        "--iterations",
        "9",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_code(&o, 2, "resume with new iterations");
    // The final checkpoint evaluates: a 5×5 NCA design.
    let checkpoint = out.join("checkpoint.safetensors");
    let o = preco([
        "eval",
        "--checkpoint",
        checkpoint.to_str().unwrap(),
        "--task",
        "Walker-v0",
        "--json",
    ]);
    assert_code(&o, 0, "eval");
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["results"][0]["body"].as_array().unwrap().len(), 5, "{v}");
}

#[test]
fn train_algo_ga_runs_a_tiny_ga_resumes_it_and_refuses_what_does_not_apply() {
    let tmp = TempDir::new("ga");
    let out = tmp.0.join("ga");
    let out_s = out.to_str().unwrap();
    let o = preco(["train", "--algo", "ga", "--out", out_s, "--quiet"]);
    assert_code(&o, 2, "GA on the four pre-training tasks");
    assert!(stderr(&o).contains("one task"), "{}", stderr(&o));
    let run = [
        "train",
        "--algo",
        "ga",
        "--tasks",
        "Walker-v0",
        "--population",
        "3",
        "--max-evaluations",
        "4",
        "--inner-iterations",
        "1",
        "--episode-steps",
        "20",
        "--seed",
        "4",
        "--out",
        out_s,
        "--quiet",
    ];
    assert_code(&preco(run), 0, "tiny GA run");
    let files = ["metrics.csv", "best_design.json", "policy.safetensors"];
    let before: Vec<Vec<u8>> = files
        .iter()
        .map(|f| std::fs::read(out.join(f)).unwrap())
        .collect();
    let csv = String::from_utf8(before[0].clone()).unwrap();
    assert_eq!(csv.lines().count(), 5, "{csv}");
    assert!(csv.starts_with("step,iteration,generation,timesteps,eval_score,"));
    assert_code(&preco(run), 2, "a second GA run into the same folder");
    let o = preco([
        "train", "--algo", "ga", "--resume", "--seed", "5", "--out", out_s, "--quiet",
    ]);
    assert_code(&o, 2, "resume with another seed");
    assert!(stderr(&o).contains("--seed"), "{}", stderr(&o));
    let o = preco([
        "train", "--algo", "ga", "--resume", "--out", out_s, "--quiet",
    ]);
    assert_code(&o, 0, "resume a finished GA run");
    for (f, b) in files.iter().zip(&before) {
        assert_eq!(&std::fs::read(out.join(f)).unwrap(), b, "{f}");
    }
    // The best robot's episode, drawn from its controller, is the one its
    // fitness was measured on (the run's 20-step limit included).
    let policy = out.join("policy.safetensors");
    let gif = tmp.0.join("ga.gif");
    let render = |task: &str| {
        preco([
            "render",
            "--checkpoint",
            policy.to_str().unwrap(),
            "--task",
            task,
            "--out",
            gif.to_str().unwrap(),
            "--every",
            "1",
            "--json",
        ])
    };
    let o = render("Walker-v0");
    assert_code(&o, 0, "render the GA's best robot");
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    let best: Value = serde_json::from_slice(&before[1]).unwrap();
    assert_eq!(v["return"], best["eval"][0]["return"], "{v}");
    assert_eq!(v["steps"], best["eval"][0]["steps"], "{v}");
    assert_eq!(v["body"], best["body"], "{v}");
    assert_eq!(v["frames"].as_u64(), v["steps"].as_u64().map(|s| s + 1));
    let o = render("Carrier-v0");
    assert_code(&o, 2, "a GA robot on another task");
    assert!(
        stderr(&o).contains("evolved on Walker-v0"),
        "{}",
        stderr(&o)
    );
    // preco eval scores the same episode.
    let eval = |task: &str| {
        preco([
            "eval",
            "--checkpoint",
            policy.to_str().unwrap(),
            "--task",
            task,
            "--json",
        ])
    };
    let o = eval("Walker-v0");
    assert_code(&o, 0, "eval the GA's best robot");
    let e: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(e["results"][0]["return"], best["eval"][0]["return"], "{e}");
    assert_eq!(e["results"][0]["body"], best["body"], "{e}");
    assert!(e["iteration"].is_null(), "{e}");
    let o = eval("Walker-v0,Carrier-v0");
    assert_code(&o, 2, "eval a GA robot on another task");
    assert!(
        stderr(&o).contains("evolved on Walker-v0"),
        "{}",
        stderr(&o)
    );
    let o = preco(["train", "--population", "3", "--out", out_s, "--quiet"]);
    assert_code(&o, 2, "a GA flag without --algo ga");
    assert!(stderr(&o).contains("--algo ga"), "{}", stderr(&o));
}

#[test]
fn bench_sim_without_evogym_prints_no_ratio_and_a_python_that_cannot_start_is_named() {
    let small = [
        "bench",
        "sim",
        "--steps",
        "20",
        "--batch",
        "1",
        "--batch-steps",
        "5",
    ];
    let o = preco(small.iter().chain(&["--repeats", "1", "--json"]));
    assert_code(&o, 0, "bench sim --json");
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert!(v["single_core_steps_per_sec"].as_f64().unwrap() > 0.0);
    assert!(v["speedup_vs_evogym_single_core"].is_null(), "{v}");
    assert!(v["evogym_single_core_steps_per_sec"].is_null(), "{v}");

    let o = preco(
        small
            .iter()
            .chain(&["--repeats", "1", "--evogym", "/nonexistent/python3.10"]),
    );
    assert_code(&o, 2, "bench sim --evogym with a missing Python");
    let e = stderr(&o);
    assert!(
        e.contains("--evogym")
            && e.contains("/nonexistent/python3.10")
            && e.contains("sim_steps.py"),
        "{e}"
    );
}
