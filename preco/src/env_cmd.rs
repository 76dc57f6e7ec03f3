//! `preco env …`: run EvoGym tasks and replay EvoGym `env` reference cases.

use crate::sim_cmd::read_json;
use anyhow::{bail, Context, Result};
use clap::Subcommand;
use preco_envs::{TaskEnv, TaskId};
use preco_render::caption::episode_caption;
use preco_render::EpisodeGif;
use preco_replay::env::replay_env;
use preco_sim::bench::sine_action;
use preco_sim::Robot;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

/// Task subcommands.
#[derive(Subcommand)]
pub enum EnvCommand {
    /// Recompute an `env` reference case (a whole episode) and write the same schema.
    Replay {
        /// The case file.
        case: PathBuf,
        /// Where to write the result.
        #[arg(long)]
        out: PathBuf,
    },
    /// Run one episode of a task and print the return, the length and steps/s.
    Run {
        /// EvoGym task id, e.g. Walker-v0.
        #[arg(long)]
        task: String,
        /// Robot JSON: {"body": [[...]], "connections": null | [[a, b], ...]}.
        #[arg(long)]
        robot: PathBuf,
        /// `sine` (the reference schedule), `neutral` (all 1.0) or a JSON file
        /// with one action vector per step.
        #[arg(long, default_value = "sine")]
        actions: String,
        /// Also write the episode as an animated GIF here (every second
        /// step and the last, the camera on the robot; decisions D53).
        #[arg(long)]
        gif: Option<PathBuf>,
    },
}

pub fn run(cmd: EnvCommand) -> Result<ExitCode> {
    match cmd {
        EnvCommand::Replay { case, out } => {
            let value = read_json(&case)?;
            let result = replay_env(&value, &case.display().to_string())?;
            preco_fsio::write_atomic(&out, serde_json::to_string(&result)?.as_bytes())?;
            tracing::info!(case = %case.display(), out = %out.display(), "replayed");
            Ok(ExitCode::SUCCESS)
        }
        EnvCommand::Run {
            task,
            robot,
            actions,
            gif,
        } => {
            let task = TaskId::from_name(&task)?;
            let r = Robot::read(&robot)?;
            let mut env = TaskEnv::new(task, r.body, r.connections).with_context(|| {
                format!("{}: robot does not fit {}", robot.display(), task.name())
            })?;
            let n = env.n_actuators();
            let file: Option<Vec<Vec<f64>>> = match actions.as_str() {
                "sine" | "neutral" => None,
                path => Some(
                    serde_json::from_value(read_json(Path::new(path))?)
                        .with_context(|| format!("{path}: expected a list of action vectors"))?,
                ),
            };
            env.reset();
            let mut recording = match gif {
                Some(_) => Some(EpisodeGif::with_defaults()?),
                None => None,
            };
            if let Some(g) = &mut recording {
                g.record(
                    env.sim(),
                    env.robot(),
                    &episode_caption(task.name(), 0, 0.0),
                )?;
            }
            let started = Instant::now();
            let (mut total, mut steps) = (0.0, 0);
            loop {
                let a: Vec<f64> = match (&file, actions.as_str()) {
                    (Some(list), _) => match list.get(steps) {
                        Some(a) => a.clone(),
                        None => break,
                    },
                    (None, "neutral") => vec![1.0; n],
                    _ => (0..n).map(|i| sine_action(steps, i)).collect(),
                };
                if a.len() != n {
                    bail!(
                        "{actions}: step {steps} has {} values, the robot has {n} actuators",
                        a.len()
                    );
                }
                let s = env.step(&a)?;
                total += s.reward;
                steps += 1;
                if let Some(g) = &mut recording {
                    let caption = episode_caption(task.name(), steps, total);
                    g.record(env.sim(), env.robot(), &caption)?;
                }
                if s.terminated || s.truncated {
                    break;
                }
            }
            let secs = started.elapsed().as_secs_f64();
            if let (Some(g), Some(path)) = (recording, &gif) {
                let (bytes, frames) = g.finish()?;
                preco_render::write_picture(path, &bytes)?;
                println!("{frames} frames in {}", path.display());
            }
            println!(
                "task {}: return {total:.6}, {steps} steps, {:.0} steps/s",
                task.name(),
                steps as f64 / secs
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}
