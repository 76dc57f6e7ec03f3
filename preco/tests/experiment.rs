//! `preco experiment` end to end at the tiny budget: the whole plan of a
//! table on one target, its results and pictures, resume of done and of
//! interrupted steps (decisions D32).

use std::path::{Path, PathBuf};
use std::process::Command;

fn preco() -> Command {
    Command::new(env!("CARGO_BIN_EXE_preco"))
}

fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("preco-experiment-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn run(args: &[&str], out: &Path) -> String {
    let o = preco()
        .arg("experiment")
        .args(args)
        .arg("--out")
        .arg(out)
        .arg("--quiet")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success(),
        "preco experiment {args:?} failed:\n{stderr}"
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

const TINY: [&str; 8] = [
    "--budget",
    "tiny",
    "--seeds",
    "1",
    "--methods",
    "preco,scratch",
    "--targets",
    "Hurdler-v0",
];

#[test]
fn a_tiny_experiment_runs_end_to_end_writes_results_and_pictures_and_a_rerun_skips_every_step() {
    let out = out_dir("e2e");
    // Two steps at a time: the scratch run and the random baseline beside
    // the pre-training, the fine-tune and zero-shot after it.
    let mut args = vec!["--table", "all", "--jobs", "2"];
    args.extend(TINY);
    let stdout = run(&args, &out);
    assert!(
        stdout.contains("zero-shot beats random on ≥ 3 of 5"),
        "{stdout}"
    );
    let steps = [
        "seed1/preco/pretrain",
        "seed1/preco/zeroshot-Hurdler-v0",
        "seed1/random/Hurdler-v0",
        "seed1/preco/Hurdler-v0",
        "seed1/scratch/Hurdler-v0",
    ];
    for s in steps {
        assert!(out.join(s).join("done.json").exists(), "{s} not done");
    }
    let md = String::from_utf8(read(&out.join("results.md"))).unwrap();
    for needle in [
        "| Hurdler-v0 |",
        "4.10 ± 0.52",
        "Budget: pre-training on 4 tasks",
        "PreCo-FT beats PreCo-Scratch at equal environment steps",
        "plots/curve-Hurdler-v0.png",
        "plots/zero-shot.png",
        "designs/preco-ft-Hurdler-v0-seed1.png",
    ] {
        assert!(
            md.contains(needle),
            "{needle} missing from results.md:\n{md}"
        );
    }
    for f in [
        "plots/curve-Hurdler-v0.png",
        "plots/zero-shot.png",
        "designs/preco-ft-Hurdler-v0-seed1.png",
        "designs/preco-scratch-Hurdler-v0-seed1.png",
    ] {
        assert!(read(&out.join(f)).starts_with(b"\x89PNG"), "{f}");
    }
    let csv = read(&out.join("results.csv"));
    let text = String::from_utf8(csv.clone()).unwrap();
    assert!(text.contains("\n1,PreCo-FT,Hurdler-v0,1,1,"), "{text}");
    assert!(
        text.contains("\nzero-shot,Random,Hurdler-v0,mean,1,"),
        "{text}"
    );
    let markers: Vec<Vec<u8>> = steps
        .iter()
        .map(|s| read(&out.join(s).join("done.json")))
        .collect();
    let logs: Vec<Vec<u8>> = steps[..2]
        .iter()
        .map(|s| read(&out.join(s).join("step.log")))
        .collect();
    // Again: every step is skipped (markers and logs untouched), the same results.
    run(&args, &out);
    for (s, m) in steps.iter().zip(&markers) {
        assert_eq!(&read(&out.join(s).join("done.json")), m, "{s} ran again");
    }
    for (s, l) in steps[..2].iter().zip(&logs) {
        assert_eq!(&read(&out.join(s).join("step.log")), l, "{s} ran again");
    }
    assert_eq!(read(&out.join("results.csv")), csv);
    // A done step recorded the settings its command line resolved to; one
    // whose settings this build would resolve differently (changed
    // defaults) is refused by name, not skipped.
    let settings_path = out.join(steps[4]).join("settings.json");
    let settings = read(&settings_path);
    let v: serde_json::Value = serde_json::from_slice(&settings).unwrap();
    assert_eq!(v["algo"], "preco");
    assert_eq!(v["train"]["tasks"][0], "Hurdler-v0");
    let lr = v["train"]["ppo"]["lr"].clone();
    let mut old = v.clone();
    old["train"]["ppo"]["lr"] = serde_json::json!(0.5);
    std::fs::write(&settings_path, old.to_string()).unwrap();
    let o = preco()
        .arg("experiment")
        .args(&args)
        .arg("--out")
        .arg(&out)
        .arg("--quiet")
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(
        e.contains("step seed1/scratch/Hurdler-v0")
            && e.contains("was run with other settings than this build gives its command line")
            && e.contains(&format!("train.ppo.lr: 0.5 → {lr}")),
        "{e}"
    );
    std::fs::write(&settings_path, &settings).unwrap();
    // --report-only rewrites the same results from disk.
    std::fs::remove_file(out.join("results.csv")).unwrap();
    run(
        &[
            "--report-only",
            "--table",
            "all",
            "--budget",
            "tiny",
            "--seeds",
            "1",
            "--methods",
            "preco,scratch",
            "--targets",
            "Hurdler-v0",
        ],
        &out,
    );
    assert_eq!(read(&out.join("results.csv")), csv);
    // One step at a time gives the same bytes: every checkpoint, the results.
    let sequential = out_dir("e2e-one-job");
    let mut one_job = vec!["--table", "all", "--jobs", "1"];
    one_job.extend(TINY);
    run(&one_job, &sequential);
    for s in [steps[0], steps[3], steps[4]] {
        let f = Path::new(s).join("checkpoint.safetensors");
        assert!(
            read(&out.join(&f)) == read(&sequential.join(&f)),
            "{s}: --jobs 1 and --jobs 2 trained different weights"
        );
    }
    assert_eq!(read(&sequential.join("results.csv")), csv);
    std::fs::remove_dir_all(&sequential).unwrap();
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn an_interrupted_step_is_continued_with_resume_to_the_same_results() {
    let args = [
        "--table",
        "1",
        "--budget",
        "tiny",
        "--seeds",
        "1",
        "--methods",
        "scratch",
        "--targets",
        "Hurdler-v0",
    ];
    let whole = out_dir("whole");
    run(&args, &whole);
    let step = "seed1/scratch/Hurdler-v0";
    // The same step stopped after its first iteration's checkpoint, no done.json.
    let cut = out_dir("cut");
    let dir = cut.join(step);
    let s = preco()
        .args([
            "train",
            "--tasks",
            "Hurdler-v0",
            "--preset",
            "small",
            "--layers",
            "1",
            "--d-model",
            "16",
            "--d-ff",
            "32",
            "--steps-per-task",
            "64",
            "--envs-per-task",
            "2",
            "--iterations",
            "1",
            "--eval-interval",
            "1",
            "--checkpoint-interval",
            "1",
            "--seed",
            "1",
            "--quiet",
            "--out",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(s.status.success(), "{}", String::from_utf8_lossy(&s.stderr));
    assert!(dir.join("checkpoint.safetensors").exists() && !dir.join("done.json").exists());
    run(&args, &cut);
    let done: serde_json::Value = serde_json::from_slice(&read(&dir.join("done.json"))).unwrap();
    assert_eq!(done["resumed"], true, "{done}");
    assert!(
        done["ran"]
            .as_str()
            .unwrap()
            .contains(" --resume --iterations 2"),
        "{done}"
    );
    assert_eq!(
        read(&cut.join("results.csv")),
        read(&whole.join("results.csv"))
    );
    assert_eq!(
        read(&dir.join("policy.safetensors")),
        read(&whole.join(step).join("policy.safetensors"))
    );
    std::fs::remove_dir_all(&whole).unwrap();
    std::fs::remove_dir_all(&cut).unwrap();
}

#[test]
fn the_dry_run_prints_every_step_with_its_command_line_and_budget() {
    let out = out_dir("dry");
    let o = preco()
        .args([
            "experiment",
            "--table",
            "1",
            "--budget",
            "reduced",
            "--seeds",
            "1,2",
            "--dry-run",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains(
            "[1/68] seed1/preco/pretrain  (150 it × 2048 steps × 4 task(s) = 1228800 env steps)"
        ),
        "{text}"
    );
    assert!(text.contains("preco finetune --from "), "{text}");
    assert!(text.contains("seed2/ga/ObstacleTraverser-v1"), "{text}");
    assert!(!out.exists(), "a dry run wrote {}", out.display());
    let e = preco()
        .args(["experiment", "--budget", "huge", "--dry-run"])
        .output()
        .unwrap();
    assert!(!e.status.success());
    assert!(String::from_utf8_lossy(&e.stderr).contains("--budget \"huge\""));
}

#[test]
fn the_baselines_this_build_has_run_through_the_plan_and_the_others_are_marked_not_available() {
    let help = preco().args(["train", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&help.stdout).into_owned();
    let has = |algo: &str| {
        help.contains(&format!("- {algo}:"))
            || help.contains(&format!(" {algo},"))
            || help.contains(&format!(" {algo}]"))
    };
    let out = out_dir("baselines");
    let stdout = run(
        &[
            "--table",
            "1",
            "--budget",
            "tiny",
            "--seeds",
            "1",
            "--methods",
            "meco,cuco,ga",
            "--targets",
            "Hurdler-v0",
        ],
        &out,
    );
    assert!(stdout.contains("results:"), "{stdout}");
    let md = String::from_utf8(read(&out.join("results.md"))).unwrap();
    let csv = String::from_utf8(read(&out.join("results.csv"))).unwrap();
    for (algo, column) in [("meco", "MeCo-FT"), ("cuco", "CuCo-FT"), ("ga", "GA")] {
        let row = format!("1,{column},Hurdler-v0,mean,");
        let line = csv
            .lines()
            .find(|l| l.starts_with(&row))
            .unwrap_or_else(|| panic!("{row} missing:\n{csv}"));
        if has(algo) {
            assert!(line.ends_with(",ok"), "{line}");
            assert!(out
                .join(format!("seed1/{algo}/Hurdler-v0/done.json"))
                .exists());
        } else {
            assert!(line.ends_with(",not available in this build"), "{line}");
            assert!(
                md.contains(&format!("**{column}: not available in this build**")),
                "{md}"
            );
        }
    }
    std::fs::remove_dir_all(&out).unwrap();
}
