//! `preco sim …`: replay reference cases on our simulator and compare results.

use anyhow::{Context, Result};
use clap::Subcommand;
use preco_replay::sim::{compare, replay, WorldSource};
use preco_sim::World;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Simulator subcommands.
#[derive(Subcommand)]
pub enum SimCommand {
    /// Recompute a `construction`, `passive` or `active` case and write the same schema.
    Replay {
        /// The case file (schema: shared/reference/evogym/README.md).
        case: PathBuf,
        /// Where to write the result.
        #[arg(long)]
        out: PathBuf,
        /// An EvoGym world file to use instead of the built-in terrain of `env_id`.
        #[arg(long)]
        world: Option<PathBuf>,
    },
    /// Print the largest error per field and step window; exit 1 beyond tolerance.
    Compare {
        /// The reference file.
        reference: PathBuf,
        /// The file to check (e.g. written by `preco sim replay`).
        ours: PathBuf,
    },
}

/// Reads and parses a JSON file, naming it in errors.
pub fn read_json(path: &Path) -> Result<Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))
}

pub fn run(cmd: SimCommand) -> Result<ExitCode> {
    match cmd {
        SimCommand::Replay { case, out, world } => {
            let value = read_json(&case)?;
            let source = case.display().to_string();
            let world = match world {
                Some(w) => WorldSource::Given(World::from_evogym_file(&w)?),
                None => WorldSource::Builtin,
            };
            let started = std::time::Instant::now();
            let result = replay(&value, &source, &world)?;
            preco_fsio::write_atomic(&out, serde_json::to_string(&result)?.as_bytes())?;
            tracing::info!(case = %source, out = %out.display(), seconds = started.elapsed().as_secs_f64(), "replayed");
            Ok(ExitCode::SUCCESS)
        }
        SimCommand::Compare { reference, ours } => {
            let r = read_json(&reference)?;
            let o = read_json(&ours)?;
            let reports = compare(&r, &o, &reference.display().to_string())?;
            println!(
                "{:<28} {:>13} {:>12} {:>10} {:>8} {:>10}  status",
                "field", "steps", "max |error|", "tolerance", "values", "mismatch"
            );
            let mut ok = true;
            for rep in &reports {
                let window = match rep.window {
                    Some((a, b)) if b == usize::MAX => format!("{a}-end"),
                    Some((a, b)) => format!("{a}-{b}"),
                    None => "-".into(),
                };
                let pass = rep.passed();
                ok &= pass;
                println!(
                    "{:<28} {:>13} {:>12.3e} {:>10.1e} {:>8} {:>10}  {}",
                    rep.field,
                    window,
                    rep.max_abs_error,
                    rep.tolerance,
                    rep.values,
                    rep.mismatches,
                    if pass { "ok" } else { "FAIL" }
                );
            }
            if let (Some(a), Some(b)) = (
                r.get("robot_positions_sha256"),
                o.get("robot_positions_sha256"),
            ) {
                println!(
                    "robot trajectory bit-exact (SHA-256): {}",
                    if a == b { "yes" } else { "no" }
                );
            }
            println!("{}", if ok { "PASS" } else { "FAIL: beyond tolerance" });
            Ok(if ok {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(1)
            })
        }
    }
}
