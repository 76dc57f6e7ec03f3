//! Job API messages to and from the coordinator's domain types (the job
//! spec becomes the same [`RunSpec`] `preco train` flags become).

use crate::core::Submission;
use crate::spec::{Preset, RunSpec};
use crate::store::{JobKind, JobRecord, JobState};
use preco_envs::InvalidDesign;
use preco_learner::{ActionRatio, DesignBaseline, ValueClip};
use preco_policy::Variant;
use preco_proto::v1;
use preco_proto::WireError;

fn opt(v: Option<u32>) -> Option<usize> {
    v.map(|x| x as usize)
}

fn ratio(field: &str, s: &str) -> Result<Option<ActionRatio>, WireError> {
    match s {
        "" => Ok(None),
        "joint" => Ok(Some(ActionRatio::Joint)),
        "per-cell" => Ok(Some(ActionRatio::PerCell)),
        other => Err(WireError::new(
            field,
            format!("{other:?} is not a ratio (joint, per-cell)"),
        )),
    }
}

/// An optional named setting (`""` for the preset's), read with the same
/// words as the command line.
fn named<T: std::str::FromStr<Err = String>>(
    field: &str,
    value: &str,
) -> Result<Option<T>, WireError> {
    if value.is_empty() {
        return Ok(None);
    }
    value
        .parse()
        .map(Some)
        .map_err(|why| WireError::new(field, why))
}

fn ratio_name(r: Option<ActionRatio>) -> String {
    match r {
        None => String::new(),
        Some(ActionRatio::Joint) => "joint".into(),
        Some(ActionRatio::PerCell) => "per-cell".into(),
    }
}

/// A submitted spec, validated into a [`Submission`].
pub fn submission_from_wire(spec: Option<v1::JobSpec>) -> Result<Submission, WireError> {
    let s = spec.ok_or_else(|| WireError::new("spec", "missing"))?;
    let kind = match v1::JobKind::try_from(s.kind) {
        Ok(v1::JobKind::Pretrain) => JobKind::Pretrain,
        Ok(v1::JobKind::Finetune) => JobKind::Finetune,
        Ok(v1::JobKind::Evaluate) => JobKind::Evaluate,
        _ => {
            return Err(WireError::new(
                "spec.kind",
                format!(
                "{} is not a job kind (JOB_KIND_PRETRAIN, JOB_KIND_FINETUNE, JOB_KIND_EVALUATE)",
                s.kind
            ),
            ))
        }
    };
    for (i, t) in s.tasks.iter().enumerate() {
        preco_proto::conversions::task(&format!("spec.tasks[{i}]"), t)?;
    }
    let preset = match s.preset.as_str() {
        "" => Preset::Small,
        name => Preset::from_name(name).ok_or_else(|| {
            WireError::new(
                "spec.preset",
                format!("{name:?} is not a preset (small, paper)"),
            )
        })?,
    };
    let variant = match s.variant.as_str() {
        "" => None,
        "shared" => Some(Variant::Shared),
        "separate" => Some(Variant::Separate),
        "cuco" => Some(Variant::Cuco),
        other => {
            return Err(WireError::new(
                "spec.variant",
                format!("{other:?} is not a variant (shared, separate, cuco)"),
            ))
        }
    };
    if let Some(i) = s.stage_iterations.iter().position(|&n| n == 0) {
        return Err(WireError::new(format!("spec.stage_iterations[{i}]"), "0"));
    }
    for (field, v) in [
        ("spec.lr", s.lr),
        ("spec.design_lr_scale", s.design_lr_scale),
    ] {
        if let Some(x) = v.filter(|x| !(x.is_finite() && *x > 0.0)) {
            return Err(WireError::new(
                field,
                format!("{x} is not a positive number"),
            ));
        }
    }
    for (field, v) in [
        ("spec.design_weight", s.design_weight),
        ("spec.design_entropy_coef", s.design_entropy_coef),
    ] {
        if let Some(w) = v.filter(|w| !(w.is_finite() && *w >= 0.0)) {
            return Err(WireError::new(field, format!("{w} is not a number ≥ 0")));
        }
    }
    // Network sizes (layers, d_model, d_ff) are checked with the rest of the
    // network configuration when the job is submitted (`PolicyConfig::validate`).
    for (field, v) in [
        ("spec.steps_per_task", s.steps_per_task),
        ("spec.envs_per_task", s.envs_per_task),
        ("spec.shards_per_task", s.shards_per_task),
        ("spec.epochs", s.epochs),
        ("spec.minibatches", s.minibatches),
    ] {
        if v == Some(0) {
            return Err(WireError::new(field, "0"));
        }
    }
    if s.empty_floor.is_none() {
        if let Some(n) = s.empty_floor_iterations {
            return Err(WireError::new(
                "spec.empty_floor_iterations",
                format!("{n} without spec.empty_floor"),
            ));
        }
    }
    let from_job = (!s.from_job.is_empty()).then(|| s.from_job.clone());
    Ok(Submission {
        kind,
        from_job,
        spec: RunSpec {
            tasks: s.tasks,
            preset,
            iterations: opt(s.iterations),
            steps_per_task: opt(s.steps_per_task),
            envs_per_task: opt(s.envs_per_task),
            shards_per_task: opt(s.shards_per_task),
            seed: s.seed,
            layers: opt(s.layers),
            d_model: opt(s.d_model),
            d_ff: opt(s.d_ff),
            variant,
            eval_interval: opt(s.eval_interval),
            checkpoint_interval: opt(s.checkpoint_interval),
            epochs: opt(s.epochs),
            minibatches: opt(s.minibatches),
            lr: s.lr,
            lr_horizon: opt(s.lr_horizon),
            design_ratio: ratio("spec.design_ratio", &s.design_ratio)?,
            control_ratio: ratio("spec.control_ratio", &s.control_ratio)?,
            design_weight: s.design_weight,
            design_weight_iterations: opt(s.design_weight_iterations),
            design_entropy_coef: s.design_entropy_coef,
            design_lr_scale: s.design_lr_scale,
            design_batch_iterations: opt(s.design_batch_iterations),
            invalid_design: named::<InvalidDesign>("spec.invalid_design", &s.invalid_design)?,
            design_baseline: named::<DesignBaseline>("spec.design_baseline", &s.design_baseline)?,
            body_episodes: opt(s.body_episodes),
            empty_floor: s.empty_floor,
            empty_floor_iterations: opt(s.empty_floor_iterations),
            value_clip: named::<ValueClip>("spec.value_clip", &s.value_clip)?,
            max_policy_lag: opt(s.max_policy_lag),
            stage_iterations: (!s.stage_iterations.is_empty())
                .then(|| s.stage_iterations.iter().map(|&n| n as usize).collect()),
            fixed_robot: None,
            fixed_connections: None,
        },
    })
}

/// A spec as sent (the inverse of [`submission_from_wire`]).
pub fn spec_to_wire(kind: JobKind, spec: &RunSpec, from_job: Option<&str>) -> v1::JobSpec {
    let u = |v: Option<usize>| v.map(|x| x as u32);
    v1::JobSpec {
        kind: match kind {
            JobKind::Pretrain => v1::JobKind::Pretrain,
            JobKind::Finetune => v1::JobKind::Finetune,
            JobKind::Evaluate => v1::JobKind::Evaluate,
        } as i32,
        tasks: spec.tasks.clone(),
        iterations: u(spec.iterations),
        seed: spec.seed,
        steps_per_task: u(spec.steps_per_task),
        envs_per_task: u(spec.envs_per_task),
        layers: u(spec.layers),
        d_model: u(spec.d_model),
        d_ff: u(spec.d_ff),
        from_job: from_job.unwrap_or_default().to_string(),
        shards_per_task: u(spec.shards_per_task),
        preset: match spec.preset {
            Preset::Small => "small",
            Preset::Paper => "paper",
        }
        .into(),
        eval_interval: u(spec.eval_interval),
        checkpoint_interval: u(spec.checkpoint_interval),
        epochs: u(spec.epochs),
        minibatches: u(spec.minibatches),
        lr: spec.lr,
        lr_horizon: u(spec.lr_horizon),
        design_ratio: ratio_name(spec.design_ratio),
        control_ratio: ratio_name(spec.control_ratio),
        design_weight: spec.design_weight,
        design_weight_iterations: u(spec.design_weight_iterations),
        design_entropy_coef: spec.design_entropy_coef,
        value_clip: spec.value_clip.map(|c| c.to_string()).unwrap_or_default(),
        design_lr_scale: spec.design_lr_scale,
        design_batch_iterations: u(spec.design_batch_iterations),
        design_baseline: spec
            .design_baseline
            .map(|b| b.name().to_string())
            .unwrap_or_default(),
        invalid_design: spec
            .invalid_design
            .map(|r| r.name().to_string())
            .unwrap_or_default(),
        body_episodes: u(spec.body_episodes),
        empty_floor: spec.empty_floor,
        empty_floor_iterations: u(spec.empty_floor_iterations),
        variant: match spec.variant {
            None => String::new(),
            Some(Variant::Shared) => "shared".into(),
            Some(Variant::Separate) => "separate".into(),
            Some(Variant::Cuco) => "cuco".into(),
        },
        max_policy_lag: u(spec.max_policy_lag),
        stage_iterations: spec
            .stage_iterations
            .iter()
            .flatten()
            .map(|&n| n as u32)
            .collect(),
    }
}

/// A job as sent.
pub fn job_to_wire(j: &JobRecord) -> v1::Job {
    v1::Job {
        job_id: j.job_id.clone(),
        state: match j.state {
            JobState::Queued => v1::JobState::Queued,
            JobState::Running => v1::JobState::Running,
            JobState::Succeeded => v1::JobState::Succeeded,
            JobState::Failed => v1::JobState::Failed,
            JobState::Cancelled => v1::JobState::Cancelled,
        } as i32,
        iteration: j.iteration as u32,
        error: j.error.clone(),
        spec: Some(spec_to_wire(j.kind, &j.spec, j.from_job.as_deref())),
        iterations: j.iterations as u32,
        last_eval: j.last_eval.unwrap_or(f64::NAN),
        created_ms: j.created_ms,
        updated_ms: j.updated_ms,
        artifacts: j.artifacts.clone(),
    }
}

/// Whether a wire job state is terminal.
pub fn is_terminal(state: i32) -> bool {
    matches!(
        v1::JobState::try_from(state),
        Ok(v1::JobState::Succeeded | v1::JobState::Failed | v1::JobState::Cancelled)
    )
}
