//! `preco render`: an animated GIF of a checkpoint's deterministic
//! evaluation episode, the same episode `preco eval` scores (decisions D53).

use crate::evaluated::EvaluatedPolicy;
use anyhow::{Context, Result};
use clap::Args;
use preco_coordinator::{RenderedEpisode, StatsSource};
use preco_envs::TaskId;
use preco_render::{EpisodeGif, View};
use std::path::PathBuf;
use std::process::ExitCode;

/// `preco render` options.
#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Checkpoint of a training run (what `preco eval --checkpoint` takes),
    /// or a GA run's `policy.safetensors` (its best robot).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The task to run it on (trained or unseen).
    #[arg(long)]
    task: String,
    /// Where to write the GIF (atomically).
    #[arg(long, default_value = "episode.gif")]
    out: PathBuf,
    /// Pixels per voxel.
    #[arg(long, default_value_t = View::default().cell_px)]
    cell_px: u32,
    /// Frame size in voxels, WIDTHxHEIGHT; the camera follows the robot.
    #[arg(long, default_value = "40x20", value_parser = parse_view_cells)]
    view: (u32, u32),
    /// Draw every Nth control step (the first and the last always).
    #[arg(long, default_value_t = EpisodeGif::DEFAULT_EVERY, value_parser = clap::value_parser!(u32).range(1..))]
    every: u32,
    /// How long each frame shows, in hundredths of a second.
    #[arg(long, default_value_t = EpisodeGif::DEFAULT_DELAY_CS, value_parser = clap::value_parser!(u16).range(1..))]
    delay_cs: u16,
    /// Frames without the caption (task, control step, return so far).
    #[arg(long)]
    no_caption: bool,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `WIDTHxHEIGHT`, both at least 1.
fn parse_view_cells(s: &str) -> Result<(u32, u32), String> {
    let bad = || format!("--view {s:?}: expected WIDTHxHEIGHT in voxels, e.g. 40x20");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let (w, h): (u32, u32) = (
        w.trim().parse().map_err(|_| bad())?,
        h.trim().parse().map_err(|_| bad())?,
    );
    if w == 0 || h == 0 {
        return Err(format!("--view {s:?}: both sides must be at least 1 voxel"));
    }
    Ok((w, h))
}

pub fn render(a: RenderArgs) -> Result<ExitCode> {
    let task = TaskId::from_name(a.task.trim())?;
    let view = View {
        cell_px: a.cell_px,
        width_cells: a.view.0,
        height_cells: a.view.1,
    };
    let mut gif = EpisodeGif::new(view, a.delay_cs, a.every).context("--cell-px / --view")?;
    if a.no_caption {
        gif = gif.without_captions();
    }
    let RenderedEpisode {
        result: r,
        source,
        gif: bytes,
        frames,
    } = EvaluatedPolicy::load(&a.checkpoint)?.render_episode(task, gif)?;
    let source = match source {
        StatsSource::Own => "own".to_string(),
        StatsSource::Pooled(from) => format!("pooled from {}", from.join(", ")),
    };
    preco_render::write_picture(&a.out, &bytes)?;
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "task": r.task, "return": r.total_return, "steps": r.steps,
                "frames": frames, "out": a.out, "bytes": bytes.len(),
                "body": r.design.to_codes(), "statistics": source,
            })
        );
    } else {
        println!(
            "{}: return {:.4} in {} steps (statistics {source}); {frames} frames, {} KiB in {}",
            r.task,
            r.total_return,
            r.steps,
            bytes.len().div_ceil(1024),
            a.out.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}
