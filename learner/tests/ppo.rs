//! PPO: gradients against finite differences, learning a small co-design
//! problem, and exact save/restore of the learner.

use candle_core::Device;
use preco_learner::ppo::{gradients, ppo_loss, ppo_loss_floored, Targets};
use preco_learner::{
    population_design_advantages, ActionRatio, DesignBaseline, Learner, PpoConfig, ValueClip,
};
use preco_policy::store::{ArrayData, TensorFile};
use preco_policy::trajectory::{EpisodeStats, TrajectoryBatch};
use preco_policy::{
    ActMode, EmptyFloor, ObsBatch, ObsRow, Policy, PolicyConfig, PolicyInput, Variant,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn tiny(token_dim: usize, n_cells: usize) -> PolicyConfig {
    PolicyConfig {
        variant: Variant::Shared,
        n_cells,
        token_dim,
        other_dim: 2,
        layers: 1,
        heads: 1,
        d_model: 16,
        d_ff: 32,
        decoder_hidden: 16,
        action_std: 0.2,
        critic_output_relu: false,
        learned_action_std: false,
        other_encoder: false,
    }
}

/// A policy and an 8-row minibatch of its own sampled actions (3 design
/// rows; padding and actuators varying by row), with old log-probs and values
/// offset from the current ones so that ratios and values are inside their
/// clip ranges but away from the kinks.
fn sampled_minibatch() -> (Policy, PolicyInput, Targets) {
    sampled_minibatch_with(0.0, 0.03)
}

/// [`sampled_minibatch`] with designs sampled under the empty-material
/// floor `floor` (D60) and old log-probs offset by `lp_offset`.
fn sampled_minibatch_with(floor: f64, lp_offset: f32) -> (Policy, PolicyInput, Targets) {
    let c = tiny(10, 4);
    let policy = Policy::new(c.clone(), 1, &Device::Cpu).unwrap();
    let mut rng = StdRng::seed_from_u64(5);
    let mut obs = ObsBatch::new(&c);
    for i in 0..8 {
        let tokens: Vec<f32> = (0..4 * 10).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let pad: Vec<u8> = (0..4).map(|k| u8::from(i % 2 == 1 && k == 3)).collect();
        let act: Vec<u8> = (0..4).map(|k| u8::from(k % 2 == 0)).collect();
        obs.push(ObsRow {
            design: i < 3,
            tokens: &tokens,
            other: &[0.3, -0.2],
            pad: &pad,
            act_mask: &act,
        })
        .unwrap();
    }
    let acted = policy
        .act_floored(&obs, ActMode::Sample, floor, &mut rng)
        .unwrap();
    let input = PolicyInput::new(&obs, None, &Device::Cpu).unwrap();
    let pick = |v: &[f32]| input.order.iter().map(|&i| v[i]).collect::<Vec<f32>>();
    let old_lp: Vec<f32> = pick(&acted.log_probs)
        .iter()
        .map(|x| x + lp_offset)
        .collect();
    let old_v: Vec<f32> = pick(&acted.values).iter().map(|x| x - 0.02).collect();
    let targets = Targets {
        actions: input
            .order
            .iter()
            .flat_map(|&i| acted.actions[i].clone())
            .collect(),
        old_log_probs: old_lp,
        old_values: old_v,
        returns: (0..8).map(|i| i as f32 * 0.3 - 1.0).collect(),
        advantages: (0..8)
            .map(|i| if i % 2 == 0 { 1.0 } else { -0.7 })
            .collect(),
        old_design_cell_log_probs: None,
        old_control_cell_log_probs: None,
    };
    (policy, input, targets)
}

#[test]
fn ppo_loss_gradients_match_finite_differences() {
    let (policy, input, targets) = sampled_minibatch();
    check_gradients(&policy, &PpoConfig::default(), &input, &targets);
    // Per-cell ratios, design and control, with each live cell's old
    // log-probability offset by its share of the joint offset (4 design
    // cells; 2 actuators per control row).
    let ev = policy.evaluate(&input, &targets.actions).unwrap();
    let flat = |t: Option<candle_core::Tensor>| {
        t.unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    let cells = flat(ev.design_cell_log_probs);
    let control = flat(ev.control_cell_log_probs);
    let per_cell = Targets {
        old_design_cell_log_probs: Some(cells.iter().map(|x| x + 0.03 / 4.0).collect()),
        old_control_cell_log_probs: Some(
            control
                .iter()
                .map(|&x| if x == 0.0 { 0.0 } else { x + 0.03 / 2.0 })
                .collect(),
        ),
        ..targets
    };
    let cfg = PpoConfig {
        design_ratio: ActionRatio::PerCell,
        control_ratio: ActionRatio::PerCell,
        ..PpoConfig::default()
    };
    check_gradients(&policy, &cfg, &input, &per_cell);
    // Design rows weighted 3× against control rows (D33).
    let weighted = PpoConfig {
        design_weight: 3.0,
        ..cfg
    };
    check_gradients(&policy, &weighted, &input, &per_cell);
    // Design rows with an entropy coefficient of their own (D38).
    let design_entropy = PpoConfig {
        design_entropy_coef: Some(0.5),
        ..weighted
    };
    check_gradients(&policy, &design_entropy, &input, &per_cell);
    // The value loss unclipped, and clipped at a range of its own (D39).
    for value_clip in [ValueClip::Off, ValueClip::Range(0.05)] {
        let cfg = PpoConfig {
            value_clip,
            ..design_entropy
        };
        check_gradients(&policy, &cfg, &input, &per_cell);
    }
}

/// `½·mean(max((V − R)², (V_old + clamp(V − V_old, ±c) − R)²))` with c the
/// surrogate's ε by default (the reference, bit for bit the same as naming
/// that range), a range of its own, or no clip (`½·mean((V − R)²)`); the
/// surrogate and entropy terms do not move.
#[test]
fn the_value_clip_sets_how_far_the_value_loss_lets_values_leave_the_rollouts() {
    let (policy, input, mut targets) = sampled_minibatch();
    let ev = policy.evaluate(&input, &targets.actions).unwrap();
    let v: Vec<f64> = ev
        .values
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|&x| f64::from(x))
        .collect();
    // Old values 0.3 away from the current ones, on alternating sides: a
    // range of 0.1 binds on every row, one of 1 on none.
    targets.old_values = v
        .iter()
        .enumerate()
        .map(|(i, x)| (x + if i % 2 == 0 { 0.3 } else { -0.3 }) as f32)
        .collect();
    let run = |value_clip: ValueClip| {
        let cfg = PpoConfig {
            value_clip,
            ..PpoConfig::default()
        };
        let (loss, stats) = ppo_loss(&policy, &cfg, &input, &targets).unwrap();
        let grads: Vec<f32> = gradients(&loss, policy.vars())
            .unwrap()
            .into_iter()
            .flatten()
            .collect();
        (loss.to_scalar::<f32>().unwrap().to_bits(), grads, stats)
    };
    let by_hand = |c: Option<f64>| {
        let rows = v.len() as f64;
        v.iter()
            .enumerate()
            .map(|(i, &x)| {
                let (old, r) = (
                    f64::from(targets.old_values[i]),
                    f64::from(targets.returns[i]),
                );
                let l1 = (x - r).powi(2);
                match c {
                    Some(c) => l1.max((old + (x - old).clamp(-c, c) - r).powi(2)),
                    None => l1,
                }
            })
            .sum::<f64>()
            * 0.5
            / rows
    };
    let (lb, gb, reference) = run(ValueClip::Surrogate);
    let (ln, gn, _) = run(ValueClip::Range(PpoConfig::default().clip));
    assert_eq!(
        (lb, &gb),
        (ln, &gn),
        "surrogate is the range ε, bit for bit"
    );
    let cases = [
        (ValueClip::Surrogate, Some(0.1)),
        (ValueClip::Range(0.1), Some(0.1)),
        (ValueClip::Range(1.0), Some(1.0)),
        (ValueClip::Off, None),
    ];
    for (value_clip, c) in cases {
        let (_, _, s) = run(value_clip);
        let expected = by_hand(c);
        assert!(
            (s.value_loss - expected).abs() < 1e-5,
            "{value_clip}: {} against {expected}",
            s.value_loss
        );
        assert_eq!(s.policy_loss, reference.policy_loss);
        assert_eq!(s.entropy, reference.entropy);
    }
    assert!(
        (by_hand(Some(0.1)) - by_hand(None)).abs() > 1e-3,
        "the 0.1 range binds on this minibatch"
    );
    // A range that binds on no row is the unclipped loss.
    let (_, g_wide, _) = run(ValueClip::Range(1.0));
    let (_, g_off, _) = run(ValueClip::Off);
    let gap = g_wide
        .iter()
        .zip(&g_off)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(gap < 1e-6, "gradients differ by {gap}");
    assert_ne!(gb, g_off, "clipping changes the gradient");
}

#[test]
fn a_value_clip_reads_and_writes_surrogate_off_or_a_positive_number() {
    for (text, clip) in [
        ("surrogate", ValueClip::Surrogate),
        ("off", ValueClip::Off),
        ("0.2", ValueClip::Range(0.2)),
    ] {
        assert_eq!(text.parse::<ValueClip>().unwrap(), clip);
        assert_eq!(clip.to_string(), text);
    }
    for bad in ["", "0", "-0.1", "inf", "NaN", "none", "0.1x"] {
        let err = bad.parse::<ValueClip>().unwrap_err();
        assert!(err.contains(&format!("{bad:?}")), "{err}");
    }
    // The reference's setting is not written, so configs from before D39
    // keep their bytes; the others are.
    let json = |c: ValueClip| {
        serde_json::to_string(&PpoConfig {
            value_clip: c,
            ..PpoConfig::default()
        })
        .unwrap()
    };
    assert!(!json(ValueClip::Surrogate).contains("value_clip"));
    for c in [ValueClip::Off, ValueClip::Range(0.25)] {
        let back: PpoConfig = serde_json::from_str(&json(c)).unwrap();
        assert_eq!(back.value_clip, c);
    }
    let old: PpoConfig = serde_json::from_str(&json(ValueClip::Surrogate)).unwrap();
    assert_eq!(old.value_clip, ValueClip::Surrogate);
    let bad = PpoConfig {
        value_clip: ValueClip::Range(-1.0),
        ..PpoConfig::default()
    };
    let err = bad.validate().unwrap_err().to_string();
    assert!(err.contains("ppo.value_clip = -1"), "{err}");
}

/// `L = value + surrogate − c·Σ_control H / rows − c_d·w·Σ_design H / rows`:
/// the design coefficient moves only the design rows' entropy term, at the
/// design weight's scale, and equal to the shared coefficient it is the
/// reference's loss (to rounding: the terms are summed in another order).
#[test]
fn a_design_entropy_coefficient_moves_only_the_design_rows_entropy_term() {
    let (policy, input, targets) = sampled_minibatch();
    let loss = |cfg: &PpoConfig| {
        let (loss, stats) = ppo_loss(&policy, cfg, &input, &targets).unwrap();
        (f64::from(loss.to_scalar::<f32>().unwrap()), stats)
    };
    let with = |w: f64, c: Option<f64>| {
        loss(&PpoConfig {
            design_weight: w,
            design_entropy_coef: c,
            ..PpoConfig::default()
        })
    };
    let ev = policy.evaluate(&input, &targets.actions).unwrap();
    let entropy: Vec<f32> = ev.entropy.to_vec1().unwrap();
    let nd = input.n_design;
    assert_eq!(nd, 3);
    let rows = entropy.len() as f64;
    let design_h: f64 = entropy[..nd].iter().map(|&h| f64::from(h)).sum::<f64>() / rows;
    assert!(design_h.abs() > 0.1, "design rows carry entropy {design_h}");
    let (reference, s_ref) = with(1.0, None);
    let (same, _) = with(1.0, Some(PpoConfig::default().entropy_coef));
    assert!(
        (same - reference).abs() < 1e-6,
        "{same} against {reference}"
    );
    for (w, c) in [(1.0, 0.5), (1.0, 0.0), (3.0, 0.2)] {
        let (l, s) = with(w, Some(c));
        let (l_shared, _) = with(w, None);
        let expected = -(c - PpoConfig::default().entropy_coef) * w * design_h;
        assert!(
            (l - l_shared - expected).abs() < 1e-5,
            "w {w}, c {c}: {l} − {l_shared} against {expected}"
        );
        // The value loss and the reported entropy do not move.
        assert_eq!(s.value_loss, s_ref.value_loss);
        assert_eq!(s.entropy, s_ref.entropy);
    }
}

/// The loss is `control terms + w · design terms`: linear in the design
/// weight, with the value loss untouched; at weight 1 it is the reference's
/// plain mean over rows, bit for bit.
#[test]
fn the_design_weight_scales_only_the_design_rows_policy_and_entropy_terms() {
    let (policy, input, targets) = sampled_minibatch();
    let run = |cfg: &PpoConfig| {
        let (loss, stats) = ppo_loss(&policy, cfg, &input, &targets).unwrap();
        let grads: Vec<f32> = gradients(&loss, policy.vars())
            .unwrap()
            .into_iter()
            .flatten()
            .collect();
        (f64::from(loss.to_scalar::<f32>().unwrap()), grads, stats)
    };
    let weighted = |w: f64| {
        run(&PpoConfig {
            design_weight: w,
            ..PpoConfig::default()
        })
    };
    let (l0, g0, s0) = weighted(0.0);
    let (l1, g1, s1) = weighted(1.0);
    let (l4, g4, s4) = weighted(4.0);
    let (lr, gr, _) = run(&PpoConfig::default());
    assert_eq!(
        (l1.to_bits(), &g1),
        (lr.to_bits(), &gr),
        "weight 1 is the reference"
    );
    // Linear in w: L(4) − L(0) = 4·(L(1) − L(0)), gradients likewise.
    let design_part = l1 - l0;
    assert!(
        design_part.abs() > 1e-3,
        "design rows carry loss {design_part}"
    );
    assert!((l4 - l0 - 4.0 * design_part).abs() < 1e-5, "{l0} {l1} {l4}");
    let norm = g1.iter().map(|g| g * g).sum::<f32>().sqrt();
    let off = g0
        .iter()
        .zip(&g1)
        .zip(&g4)
        .map(|((a, b), c)| (c - a - 4.0 * (b - a)).powi(2))
        .sum::<f32>()
        .sqrt();
    assert!(
        off <= 1e-5 * norm.max(1.0),
        "gradients not linear in w: {off}"
    );
    // The value loss and the reported (unweighted) entropy do not move.
    assert_eq!(s0.value_loss, s4.value_loss);
    assert_eq!(s0.entropy, s1.entropy);
    assert_eq!(s1.entropy, s4.entropy);
}

/// Backprop against central differences for the largest-gradient entry of
/// every parameter tensor.
fn check_gradients(policy: &Policy, cfg: &PpoConfig, input: &PolicyInput, targets: &Targets) {
    let (loss, _) = ppo_loss(policy, cfg, input, targets).unwrap();
    let grads = gradients(&loss, policy.vars()).unwrap();
    let base = policy.values().unwrap();
    let eval = |values: &[Vec<f32>]| -> f64 {
        policy.set_values(values).unwrap();
        let (l, _) = ppo_loss(policy, cfg, input, targets).unwrap();
        f64::from(l.to_scalar::<f32>().unwrap())
    };
    let mut checked = 0;
    for (k, name) in policy.names().iter().enumerate() {
        // The largest-gradient entry of every parameter tensor.
        let (i, g) = grads[k]
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            .map(|(i, g)| (i, f64::from(*g)))
            .unwrap();
        if g.abs() < 1e-3 {
            continue;
        }
        let h = 1e-3f32;
        let mut plus = base.clone();
        plus[k][i] += h;
        let mut minus = base.clone();
        minus[k][i] -= h;
        let fd = (eval(&plus) - eval(&minus)) / (2.0 * f64::from(h));
        // f32 network: central differences at h = 1e-3 (small enough that no ratio or value leaves its clip range) carry O(h²) curvature
        // error and ~1e-4 rounding; 5 % relative is far below any sign or
        // factor error a wrong backward pass would make.
        assert!(
            (fd - g).abs() <= 0.05 * g.abs() + 2e-4,
            "{name}[{i}]: backprop {g}, finite difference {fd}"
        );
        checked += 1;
    }
    policy.set_values(&base).unwrap();
    assert!(
        checked >= 15,
        "only {checked} parameters had a usable gradient"
    );
}

/// At ratio 1 the per-cell surrogates (design and control) have the joint
/// ones' value and gradient. Where a step's joint ratio has left the clip
/// range but none of its cells' ratios has, only the per-cell form still
/// moves the policy.
#[test]
fn per_cell_ratios_equal_joint_at_ratio_one_and_clip_each_cell() {
    let c = tiny(10, 4);
    let policy = Policy::new(c.clone(), 2, &Device::Cpu).unwrap();
    let mut rng = StdRng::seed_from_u64(6);
    let mut obs = ObsBatch::new(&c);
    for i in 0..8 {
        let tokens: Vec<f32> = (0..4 * 10).map(|_| rng.gen_range(-1.0..1.0)).collect();
        // Control rows: actuators (flag 0) at cells 1 and 3, and at cell 0
        // too in every other row.
        let act: Vec<u8> = (0..4)
            .map(|k| u8::from(i < 4 || !(k % 2 == 1 || (k == 0 && i % 2 == 0))))
            .collect();
        obs.push(ObsRow {
            design: i < 4,
            tokens: &tokens,
            other: &[0.1, 0.4],
            pad: &[0; 4],
            act_mask: &act,
        })
        .unwrap();
    }
    let acted = policy.act(&obs, ActMode::Sample, &mut rng).unwrap();
    let input = PolicyInput::new(&obs, None, &Device::Cpu).unwrap();
    assert_eq!(input.n_design, 4);
    let actions: Vec<f32> = input
        .order
        .iter()
        .flat_map(|&i| acted.actions[i].clone())
        .collect();
    let ev = policy.evaluate(&input, &actions).unwrap();
    let lp = ev.log_probs.to_vec1::<f32>().unwrap();
    let values = ev.values.to_vec1::<f32>().unwrap();
    let flat = |t: Option<candle_core::Tensor>| {
        t.unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    let design_cells = flat(ev.design_cell_log_probs);
    let control_cells = flat(ev.control_cell_log_probs);
    // Returns equal to the values: the value loss has no gradient, so what
    // is left is the surrogate's (the entropy bonus is switched off). The
    // old log-probabilities are lower than the current ones by `joint` per
    // step and by `cell` per cell that has a probability.
    let targets = |joint: f32, cell: f32| Targets {
        actions: actions.clone(),
        old_log_probs: lp.iter().map(|x| x - joint).collect(),
        old_values: values.clone(),
        returns: values.clone(),
        advantages: vec![1.0, 0.5, 2.0, 1.5, 0.8, 1.2, 0.3, 1.1],
        old_design_cell_log_probs: Some(design_cells.iter().map(|x| x - cell).collect()),
        old_control_cell_log_probs: Some(
            control_cells
                .iter()
                .map(|&x| if x == 0.0 { 0.0 } else { x - cell })
                .collect(),
        ),
    };
    let joint = PpoConfig {
        entropy_coef: 0.0,
        ..PpoConfig::default()
    };
    let per_cell = PpoConfig {
        design_ratio: ActionRatio::PerCell,
        control_ratio: ActionRatio::PerCell,
        ..joint.clone()
    };
    let run = |cfg: &PpoConfig, t: &Targets| {
        let (loss, _) = ppo_loss(&policy, cfg, &input, t).unwrap();
        let grads = gradients(&loss, policy.vars()).unwrap();
        let norm = grads.iter().flatten().map(|g| g * g).sum::<f32>().sqrt();
        (loss.to_scalar::<f32>().unwrap(), grads, norm)
    };
    let (lj, gj, nj) = run(&joint, &targets(0.0, 0.0));
    let (lc, gc, nc) = run(&per_cell, &targets(0.0, 0.0));
    assert!((lj - lc).abs() < 1e-5, "loss: joint {lj}, per cell {lc}");
    assert!(nj > 1e-3, "joint gradient norm {nj}");
    let diff = gj
        .iter()
        .flatten()
        .zip(gc.iter().flatten())
        .map(|(a, b)| (a - b) * (a - b))
        .sum::<f32>()
        .sqrt();
    // Same gradient up to f32 rounding of two summation orders.
    assert!(
        diff <= 1e-4 * nj,
        "gradients differ by {diff} (norm {nj}, {nc})"
    );
    // Joint ratio e^0.2 ≈ 1.22 > 1.1 with positive advantages: clipped, no
    // gradient. Each cell's ratio e^0.03 ≈ 1.03 is inside: still a gradient,
    // from the design rows and from the control rows alike.
    let (_, _, nj) = run(&joint, &targets(0.2, 0.03));
    assert!(
        nj == 0.0,
        "clipped joint ratio still has gradient norm {nj}"
    );
    for (design, control) in [
        (ActionRatio::PerCell, ActionRatio::Joint),
        (ActionRatio::Joint, ActionRatio::PerCell),
    ] {
        let cfg = PpoConfig {
            design_ratio: design,
            control_ratio: control,
            ..joint.clone()
        };
        let (_, _, n) = run(&cfg, &targets(0.2, 0.03));
        assert!(n > 1e-3, "{design:?}/{control:?}: gradient norm {n}");
    }
}

/// A small co-design problem with the MDP's shape: one design step picks a
/// material per cell of a 2×2 grid, then 10 control steps, where each
/// actuator cell (material 3 or 4) earns `1 − |a − 0.5·x|` for a random sign
/// x shown in its token. Best return ≈ 10·4·0.84 ≈ 34; a random policy gets
/// about 8.
struct ToyEnv {
    rng: StdRng,
    design: Vec<u8>,
    signs: Vec<f32>,
    t: usize,
    ret: f64,
}

impl ToyEnv {
    fn obs(&self, c: &PolicyConfig) -> (bool, Vec<f32>, Vec<u8>, Vec<u8>) {
        let n = c.n_cells;
        let mut tokens = vec![0.0f32; n * c.token_dim];
        let design = self.t == 0;
        for k in 0..n {
            if !design {
                tokens[k * c.token_dim] = self.signs[k];
                tokens[k * c.token_dim + 1 + self.design[k] as usize] = 1.0;
            }
        }
        let act: Vec<u8> = (0..n)
            .map(|k| u8::from(design || self.design[k] < 3))
            .collect();
        (design, tokens, vec![0; n], act)
    }

    fn step(&mut self, action: &[f32]) -> (f64, bool) {
        let n = self.signs.len();
        let r = if self.t == 0 {
            self.design = action.iter().map(|&a| a as u8).collect();
            0.0
        } else {
            (0..n)
                .filter(|&k| self.design[k] >= 3)
                .map(|k| 1.0 - f64::from((action[k] - 0.5 * self.signs[k]).abs()))
                .sum()
        };
        self.t += 1;
        self.signs = (0..n)
            .map(|_| if self.rng.gen::<bool>() { 1.0 } else { -1.0 })
            .collect();
        self.ret += r;
        (r, self.t == 11)
    }
}

fn collect(
    learner: &Learner,
    envs: &mut [ToyEnv],
    horizon: usize,
    rng: &mut StdRng,
) -> TrajectoryBatch {
    collect_floored(learner, envs, horizon, 0.0, rng)
}

/// [`collect`] with designs sampled under the empty-material floor `floor`.
fn collect_floored(
    learner: &Learner,
    envs: &mut [ToyEnv],
    horizon: usize,
    floor: f64,
    rng: &mut StdRng,
) -> TrajectoryBatch {
    let c = learner.policy.config().clone();
    let e = envs.len();
    let mut t = TrajectoryBatch {
        task: "toy".into(),
        policy_version: learner.version,
        n_envs: e,
        horizon,
        obs: ObsBatch::new(&c),
        actions: vec![],
        log_probs: vec![],
        values: vec![],
        rewards: vec![],
        masks: vec![],
        timeouts: vec![],
        last_values: vec![],
        episodes: vec![],
        shard: 0,
        report: Default::default(),
    };
    let rows = |envs: &[ToyEnv]| {
        let mut b = ObsBatch::new(&c);
        for env in envs {
            let (d, tok, pad, act) = env.obs(&c);
            b.push(ObsRow {
                design: d,
                tokens: &tok,
                other: &[0.0, 0.0],
                pad: &pad,
                act_mask: &act,
            })
            .unwrap();
        }
        b
    };
    for _ in 0..horizon {
        let b = rows(envs);
        let acted = learner
            .policy
            .act_floored(&b, ActMode::Sample, floor, rng)
            .unwrap();
        t.obs.extend(&b).unwrap();
        for (i, env) in envs.iter_mut().enumerate() {
            let (r, done) = env.step(&acted.actions[i]);
            t.actions.extend_from_slice(&acted.actions[i]);
            t.log_probs.push(acted.log_probs[i]);
            t.values.push(acted.values[i]);
            t.rewards.push(r as f32 * 0.1);
            t.masks.push(if done { 0.0 } else { 1.0 });
            t.timeouts.push(1.0);
            if done {
                t.episodes.push(EpisodeStats {
                    total_return: env.ret,
                    length: 11,
                    design_success: true,
                });
                env.t = 0;
                env.ret = 0.0;
            }
        }
    }
    t.last_values = learner
        .policy
        .act(&rows(envs), ActMode::Deterministic, rng)
        .unwrap()
        .values;
    t
}

/// `n` toy environments seeded 0..n, every actuator's target sign +1.
fn toy_envs(n: u64) -> Vec<ToyEnv> {
    (0..n)
        .map(|i| ToyEnv {
            rng: StdRng::seed_from_u64(i),
            design: vec![],
            signs: vec![1.0; 4],
            t: 0,
            ret: 0.0,
        })
        .collect()
}

fn deterministic_return(learner: &Learner) -> f64 {
    let mut env = ToyEnv {
        rng: StdRng::seed_from_u64(99),
        design: vec![],
        signs: vec![1.0, -1.0, 1.0, -1.0],
        t: 0,
        ret: 0.0,
    };
    let c = learner.policy.config().clone();
    let mut rng = StdRng::seed_from_u64(0);
    loop {
        let (d, tok, pad, act) = env.obs(&c);
        let mut b = ObsBatch::new(&c);
        b.push(ObsRow {
            design: d,
            tokens: &tok,
            other: &[0.0, 0.0],
            pad: &pad,
            act_mask: &act,
        })
        .unwrap();
        let a = learner
            .policy
            .act(&b, ActMode::Deterministic, &mut rng)
            .unwrap();
        if env.step(&a.actions[0]).1 {
            return env.ret;
        }
    }
}

#[test]
fn ppo_learns_a_small_codesign_problem() {
    let c = tiny(10, 4);
    let mut learner = Learner::new(
        Policy::new(c, 3, &Device::Cpu).unwrap(),
        PpoConfig {
            lr: 3e-3,
            entropy_coef: 0.0,
            ..PpoConfig::default()
        },
    );
    let mut rng = StdRng::seed_from_u64(4);
    let mut envs = toy_envs(8);
    let before = deterministic_return(&learner);
    let mut after = before;
    for _ in 0..150 {
        let t = collect(&learner, &mut envs, 64, &mut rng);
        let stats = learner.update(&[t], learner.config.lr, &mut rng).unwrap();
        assert!(stats.mean.loss.is_finite());
        after = deterministic_return(&learner);
        if after >= 28.0 {
            break;
        }
    }
    // 28 needs ≥ 3 actuators driven close to their targets.
    assert!(
        after >= 28.0,
        "deterministic return {before:.2} → {after:.2}"
    );
}

/// The learner's checkpoint namespace written, saved under a fresh
/// temporary folder named `name`, loaded and read back: (what was written,
/// where it was saved, the learner read back).
fn through_a_file(learner: &Learner, name: &str) -> (TensorFile, std::path::PathBuf, Learner) {
    let mut f = TensorFile::default();
    learner.write(&mut f).unwrap();
    let dir = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
    let path = dir.join("ckpt.safetensors");
    f.save(&path).unwrap();
    let back = Learner::read(&TensorFile::load(&path).unwrap(), &path, &Device::Cpu).unwrap();
    (f, path, back)
}

#[test]
fn learner_state_round_trips_exactly() {
    let c = tiny(10, 4);
    let mut learner = Learner::new(
        Policy::new(c, 8, &Device::Cpu).unwrap(),
        PpoConfig::default(),
    );
    let mut rng = StdRng::seed_from_u64(1);
    let mut envs = toy_envs(2);
    let t = collect(&learner, &mut envs, 32, &mut rng);
    learner
        .update(std::slice::from_ref(&t), 1e-3, &mut rng)
        .unwrap();
    let (_, path, back) = through_a_file(&learner, "preco-learner");
    assert_eq!(
        back.policy.values().unwrap(),
        learner.policy.values().unwrap()
    );
    assert_eq!(back.adam, learner.adam);
    assert_eq!(back.version, 1);
    // Both continue identically.
    let (mut a, mut b) = (learner, back);
    let mut r1 = StdRng::seed_from_u64(2);
    let mut r2 = StdRng::seed_from_u64(2);
    a.update(std::slice::from_ref(&t), 1e-3, &mut r1).unwrap();
    b.update(&[t], 1e-3, &mut r2).unwrap();
    assert_eq!(a.policy.values().unwrap(), b.policy.values().unwrap());
    std::fs::remove_dir_all(path.parent().unwrap()).ok();
}

/// Why `f`, saved at `path`, is not a learner checkpoint.
fn refused_read(f: &TensorFile, path: &std::path::Path) -> String {
    Learner::read(f, path, &Device::Cpu)
        .map(|_| ())
        .unwrap_err()
        .to_string()
}

#[test]
fn held_design_rows_round_trip_through_a_checkpoint_and_malformed_ones_are_refused_by_name() {
    let c = tiny(10, 4);
    let mut learner = Learner::new(
        Policy::new(c, 8, &Device::Cpu).unwrap(),
        PpoConfig {
            design_batch_iterations: Some(3),
            ..PpoConfig::default()
        },
    );
    let mut rng = StdRng::seed_from_u64(1);
    let mut envs = toy_envs(4);
    let t = collect(&learner, &mut envs, 32, &mut rng);
    let design_rows = t.obs.design.iter().filter(|&&d| d).count();
    assert!(design_rows > 0);
    learner.update(&[t], 1e-3, &mut rng).unwrap();
    assert_eq!(learner.held_design.iterations, 1);
    assert_eq!(learner.held_design.len(), design_rows);
    let (f, path, back) = through_a_file(&learner, "preco-held");
    assert_eq!(back.held_design, learner.held_design);

    let refused = |f: &TensorFile| refused_read(f, &path);
    let mut bad = f.clone();
    bad.insert(
        "learner/held_design/pad",
        vec![design_rows, 4],
        ArrayData::I64(vec![2; design_rows * 4]),
    );
    let e = refused(&bad);
    assert!(
        e.contains("learner/held_design/pad") && e.contains("holds 2"),
        "{e}"
    );
    let mut bad = f.clone();
    bad.insert(
        "learner/held_design/returns",
        vec![design_rows + 1],
        ArrayData::F32(vec![0.0; design_rows + 1]),
    );
    let e = refused(&bad);
    assert!(e.contains("learner/held_design/returns"), "{e}");
    let mut bad = f.clone();
    bad.metadata
        .insert("learner/held_design/rows".into(), "many".into());
    let e = refused(&bad);
    assert!(
        e.contains("learner/held_design/rows") && e.contains("many"),
        "{e}"
    );
    std::fs::remove_dir_all(path.parent().unwrap()).ok();
}

#[test]
fn cell_clip_fraction_is_a_share_when_only_one_kind_of_step_is_per_cell() {
    for (design_ratio, control_ratio) in [
        (ActionRatio::PerCell, ActionRatio::Joint),
        (ActionRatio::Joint, ActionRatio::PerCell),
    ] {
        let c = tiny(10, 4);
        let mut learner = Learner::new(
            Policy::new(c, 3, &Device::Cpu).unwrap(),
            PpoConfig {
                lr: 3e-3,
                design_ratio,
                control_ratio,
                // Small chunks, so some hold no design row at all.
                chunk_rows: 4,
                ..PpoConfig::default()
            },
        );
        let mut rng = StdRng::seed_from_u64(4);
        let mut envs = toy_envs(4);
        for _ in 0..2 {
            let t = collect(&learner, &mut envs, 32, &mut rng);
            let stats = learner.update(&[t], learner.config.lr, &mut rng).unwrap();
            let f = stats.mean.cell_clip_fraction;
            assert!(
                f.is_finite() && (0.0..=1.0).contains(&f),
                "{design_ratio:?}/{control_ratio:?}: cell_clip_fraction {f}"
            );
        }
    }
    // With joint ratios only there are no per-cell ratios to count.
    let mut learner = Learner::new(
        Policy::new(tiny(10, 4), 3, &Device::Cpu).unwrap(),
        PpoConfig::default(),
    );
    let mut rng = StdRng::seed_from_u64(5);
    let mut envs = toy_envs(4);
    let t = collect(&learner, &mut envs, 32, &mut rng);
    let stats = learner.update(&[t], learner.config.lr, &mut rng).unwrap();
    assert!(stats.mean.cell_clip_fraction.is_nan());
}

/// One PPO update with the design-only parameters' learning rate scaled
/// (D43): at scale 1 it is the reference's update bit for bit; at ¼ the
/// design head (and only it) moves a quarter as far in the first Adam step,
/// whose size is lr·|m̂|/(√v̂ + ε) ≈ lr per value whatever the gradient.
#[test]
fn a_design_learning_rate_scale_moves_only_the_design_head_by_its_factor() {
    let c = tiny(10, 4);
    let fresh = || Policy::new(c.clone(), 8, &Device::Cpu).unwrap();
    let t = collect(
        &Learner::new(fresh(), PpoConfig::default()),
        &mut toy_envs(2),
        32,
        &mut StdRng::seed_from_u64(1),
    );
    assert!(t.obs.design.iter().any(|&d| d), "the batch has design rows");
    // One epoch of one minibatch: one Adam step from the same start.
    let update = |design_lr_scale: Option<f64>| {
        let cfg = PpoConfig {
            epochs: 1,
            minibatches: 1,
            design_lr_scale,
            ..PpoConfig::default()
        };
        let mut learner = Learner::new(fresh(), cfg);
        learner
            .update(
                std::slice::from_ref(&t),
                1e-3,
                &mut StdRng::seed_from_u64(2),
            )
            .unwrap();
        learner.policy.values().unwrap()
    };
    let start = fresh().values().unwrap();
    let names = fresh().names().to_vec();
    let reference = update(None);
    assert_eq!(update(Some(1.0)), reference, "scale 1 is the reference");
    let scaled = update(Some(0.25));
    let mut design_params = 0;
    for (k, name) in names.iter().enumerate() {
        if !name.starts_with("design_head.") {
            assert_eq!(scaled[k], reference[k], "{name} moved");
            continue;
        }
        design_params += 1;
        let moved = |p: &[f32]| -> f64 {
            p.iter()
                .zip(&start[k])
                .map(|(a, b)| f64::from((a - b).abs()))
                .sum()
        };
        let (full, quarter) = (moved(&reference[k]), moved(&scaled[k]));
        assert!(full > 0.0, "{name} did not move");
        assert!(
            (quarter / full - 0.25).abs() < 1e-3,
            "{name}: moved {quarter} against {full}"
        );
    }
    assert_eq!(
        design_params, 4,
        "design_head.hidden and .out, weight and bias"
    );
}

#[test]
fn a_population_baseline_normalises_design_rows_among_themselves_and_leaves_control_rows_alone() {
    let raw = [0.9, -0.2, 0.4, 0.1, -0.7, 0.3];
    let design = [true, false, true, false, true, false];
    let joint: Vec<f32> = vec![1.5, -0.5, 0.25, 0.0, -1.25, 0.5];
    let mut adv = joint.clone();
    population_design_advantages(&raw, &design, &mut adv);
    for k in [1, 3, 5] {
        assert_eq!(adv[k].to_bits(), joint[k].to_bits(), "control row {k}");
    }
    let d: Vec<f64> = [0, 2, 4].iter().map(|&k| f64::from(adv[k])).collect();
    let mean = d.iter().sum::<f64>() / 3.0;
    let var = d.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / 2.0;
    assert!(mean.abs() < 1e-6, "mean {mean}");
    assert!((var.sqrt() - 1.0).abs() < 1e-4, "std {}", var.sqrt());
    // A critic error common to every body (here +5 on each design row's
    // R − V) changes nothing: bodies are judged against each other (D47).
    let shifted: Vec<f64> = raw
        .iter()
        .zip(&design)
        .map(|(&r, &d)| if d { r + 5.0 } else { r })
        .collect();
    let mut again = joint.clone();
    population_design_advantages(&shifted, &design, &mut again);
    for (a, b) in adv.iter().zip(&again) {
        assert!((a - b).abs() < 1e-5, "{a} against {b}");
    }
    // One body has no population to be compared with.
    let mut one = joint.clone();
    population_design_advantages(&raw, &[false, false, true, false, false, false], &mut one);
    assert_eq!(one[2], 0.0);
    assert_eq!(&one[..2], &joint[..2]);
}

#[test]
fn a_population_baseline_changes_only_updates_that_hold_design_rows() {
    let c = tiny(10, 4);
    let fresh = || Policy::new(c.clone(), 8, &Device::Cpu).unwrap();
    let with_design = collect(
        &Learner::new(fresh(), PpoConfig::default()),
        &mut toy_envs(4),
        32,
        &mut StdRng::seed_from_u64(1),
    );
    assert!(with_design.obs.design.iter().filter(|&&d| d).count() >= 2);
    // Environments one step past their design, for 10 steps: control rows
    // only.
    let mut envs = toy_envs(4);
    for env in &mut envs {
        env.design = vec![3, 4, 1, 3];
        env.t = 1;
    }
    let control_only = collect(
        &Learner::new(fresh(), PpoConfig::default()),
        &mut envs,
        10,
        &mut StdRng::seed_from_u64(1),
    );
    assert!(control_only.obs.design.iter().all(|&d| !d));
    let update = |t: &TrajectoryBatch, design_baseline: DesignBaseline| {
        let mut learner = Learner::new(
            fresh(),
            PpoConfig {
                design_baseline,
                ..PpoConfig::default()
            },
        );
        learner
            .update(std::slice::from_ref(t), 1e-3, &mut StdRng::seed_from_u64(2))
            .unwrap();
        learner.policy.values().unwrap()
    };
    assert_eq!(
        update(&control_only, DesignBaseline::Population),
        update(&control_only, DesignBaseline::Critic),
        "no design rows: the reference's update bit for bit"
    );
    let names = fresh().names().to_vec();
    let (population, critic) = (
        update(&with_design, DesignBaseline::Population),
        update(&with_design, DesignBaseline::Critic),
    );
    let k = names
        .iter()
        .position(|n| n.starts_with("design_head."))
        .unwrap();
    assert_ne!(
        population[k], critic[k],
        "{} did not see the baseline",
        names[k]
    );
}

#[test]
fn a_design_baseline_reads_and_writes_critic_population_or_episode_and_names_a_bad_one() {
    for b in [
        DesignBaseline::Critic,
        DesignBaseline::Population,
        DesignBaseline::Episode,
    ] {
        assert_eq!(b.name().parse::<DesignBaseline>(), Ok(b));
        assert_eq!(b.to_string(), b.name());
    }
    let e = "pop".parse::<DesignBaseline>().unwrap_err();
    assert!(
        e.contains("\"pop\"") && e.contains("critic, population, episode"),
        "{e}"
    );
    // The reference's setting stays out of a config's bytes.
    let text = serde_json::to_string(&PpoConfig::default()).unwrap();
    assert!(!text.contains("design_baseline"), "{text}");
    let p = PpoConfig {
        design_baseline: DesignBaseline::Population,
        ..PpoConfig::default()
    };
    let text = serde_json::to_string(&p).unwrap();
    assert!(
        text.contains("\"design_baseline\":\"population\""),
        "{text}"
    );
    let back: PpoConfig = serde_json::from_str(&text).unwrap();
    assert_eq!(back.design_baseline, DesignBaseline::Population);
    // A body's episode ends in one update, not in a batch of K (D46, D51).
    let e = PpoConfig {
        design_baseline: DesignBaseline::Episode,
        design_batch_iterations: Some(2),
        ..PpoConfig::default()
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("ppo.design_batch_iterations = 2")
            && e.contains("does not combine with design_baseline = episode"),
        "{e}"
    );
}

/// The design head's parameters, in order.
fn design_head(learner: &Learner) -> Vec<Vec<f32>> {
    let values = learner.policy.values().unwrap();
    learner
        .policy
        .names()
        .iter()
        .zip(values)
        .filter(|(n, _)| n.starts_with("design_head."))
        .map(|(_, v)| v)
        .collect()
}

/// A learner judging bodies by their whole episodes, and two 8-step
/// batches of four toy environments: the first holds their design rows and
/// the first 7 control steps of each episode (11 steps long), the second
/// ends those episodes at its step 2 and designs again at step 3.
fn episode_learner_and_batches() -> (Learner, [TrajectoryBatch; 2]) {
    let c = tiny(10, 4);
    let learner = Learner::new(
        Policy::new(c, 8, &Device::Cpu).unwrap(),
        PpoConfig {
            design_baseline: DesignBaseline::Episode,
            ..PpoConfig::default()
        },
    );
    let mut rng = StdRng::seed_from_u64(1);
    let mut envs = toy_envs(4);
    let first = collect(&learner, &mut envs, 8, &mut rng);
    let second = collect(&learner, &mut envs, 8, &mut rng);
    (learner, [first, second])
}

/// The reward each of `t`'s columns earned from step `from` on, summed in
/// step order.
fn column_earnings(t: &TrajectoryBatch, from: usize) -> Vec<f32> {
    (0..t.n_envs)
        .map(|env| {
            (from..t.horizon)
                .map(|step| t.rewards[step * t.n_envs + env])
                .fold(0.0f32, |a, r| a + r)
        })
        .collect()
}

#[test]
fn an_episode_baseline_trains_each_design_row_in_the_update_its_episode_ends_in() {
    let (mut learner, [first, second]) = episode_learner_and_batches();
    assert_eq!(first.obs.design.iter().filter(|&&d| d).count(), 4);
    let initial = design_head(&learner);
    let mut rng = StdRng::seed_from_u64(2);

    // The first update's episodes go on: its design rows wait, and the
    // design head gets no gradient (Adam has no momentum yet).
    let s = learner
        .update(std::slice::from_ref(&first), 1e-3, &mut rng)
        .unwrap();
    assert_eq!((s.samples, s.design_samples), (28, 0));
    assert_eq!(design_head(&learner), initial);
    let open = &learner.open_episodes;
    assert_eq!(open.len(), 4);
    assert_eq!(open.earned, column_earnings(&first, 0));
    let envs: Vec<(String, usize, usize)> = open
        .columns
        .iter()
        .map(|c| (c.task.clone(), c.shard, c.env))
        .collect();
    assert_eq!(
        envs,
        (0..4)
            .map(|e| ("toy".to_string(), 0, e))
            .collect::<Vec<_>>()
    );

    // The second ends them: the four carried rows train (the batch's own
    // four new design rows wait in their turn), and the design moves.
    let s = learner
        .update(std::slice::from_ref(&second), 1e-3, &mut rng)
        .unwrap();
    assert_eq!((s.samples, s.design_samples), (32, 4));
    assert_ne!(design_head(&learner), initial);
    assert_eq!(learner.open_episodes.len(), 4);
    assert_eq!(learner.open_episodes.earned, column_earnings(&second, 3));

    // The reference's baseline trains the first batch's design rows at once.
    let (reference, _) = episode_learner_and_batches();
    let mut reference = Learner {
        config: PpoConfig::default(),
        ..reference
    };
    let s = reference
        .update(&[first], 1e-3, &mut StdRng::seed_from_u64(2))
        .unwrap();
    assert_eq!((s.samples, s.design_samples), (32, 4));
    assert_ne!(design_head(&reference), initial);
}

#[test]
fn open_episodes_round_trip_through_a_checkpoint_and_a_resumed_learner_follows_them_to_the_same_weights(
) {
    let (mut learner, [first, second]) = episode_learner_and_batches();
    learner
        .update(&[first], 1e-3, &mut StdRng::seed_from_u64(2))
        .unwrap();
    let (f, path, back) = through_a_file(&learner, "preco-open-episodes");
    assert_eq!(back.open_episodes, learner.open_episodes);
    let (mut a, mut b) = (learner, back);
    a.update(
        std::slice::from_ref(&second),
        1e-3,
        &mut StdRng::seed_from_u64(3),
    )
    .unwrap();
    b.update(&[second], 1e-3, &mut StdRng::seed_from_u64(3))
        .unwrap();
    assert_eq!(a.policy.values().unwrap(), b.policy.values().unwrap());
    assert_eq!(a.open_episodes, b.open_episodes);

    let refused = |f: &TensorFile| refused_read(f, &path);
    let mut bad = f.clone();
    bad.metadata
        .insert("learner/open_episodes/columns".into(), "[]".into());
    let e = refused(&bad);
    assert!(
        e.contains("learner/open_episodes/columns") && e.contains("0 columns for 4 open rows"),
        "{e}"
    );
    let mut bad = f.clone();
    bad.metadata
        .insert("learner/open_episodes/columns".into(), "{".into());
    assert!(refused(&bad).contains("learner/open_episodes/columns"));
    let mut bad = f;
    bad.insert(
        "learner/open_episodes/earned",
        vec![3],
        ArrayData::F32(vec![0.0; 3]),
    );
    assert!(refused(&bad).contains("learner/open_episodes/earned"));
    std::fs::remove_dir_all(path.parent().unwrap()).ok();
}

#[test]
fn a_held_body_keeps_its_design_row_open_through_its_earlier_episodes_and_a_checkpoint() {
    let (learner, [first, mut second]) = episode_learner_and_batches();
    let mut learner = Learner {
        config: PpoConfig {
            body_episodes: Some(2),
            ..learner.config.clone()
        },
        ..learner
    };
    // Held bodies start their second episode (step 3 of the second batch)
    // without a design step.
    for env in 0..second.n_envs {
        second.obs.design[3 * second.n_envs + env] = false;
    }
    let mut rng = StdRng::seed_from_u64(2);
    learner.update(&[first], 1e-3, &mut rng).unwrap();
    let s = learner
        .update(std::slice::from_ref(&second), 1e-3, &mut rng)
        .unwrap();
    // The first episodes ended, the bodies live on: no design row trains,
    // and each open row counts one episode and earns from step 3 again.
    assert_eq!(s.design_samples, 0);
    let open = &learner.open_episodes;
    assert_eq!(open.len(), 4);
    assert_eq!(open.ended, [1; 4]);
    assert_eq!(open.earned, column_earnings(&second, 3));
    let (mut f, path, back) = through_a_file(&learner, "preco-held-bodies");
    assert_eq!(back.open_episodes, learner.open_episodes);
    f.insert(
        "learner/open_episodes/ended",
        vec![4],
        ArrayData::I64(vec![1, 1, -1, 1]),
    );
    let e = refused_read(&f, &path);
    assert!(
        e.contains("learner/open_episodes/ended") && e.contains("-1"),
        "{e}"
    );
    std::fs::remove_dir_all(path.parent().unwrap()).ok();

    // Without following episodes nothing knows when a body's last one ends.
    for (baseline, n, why) in [
        (DesignBaseline::Critic, 2, "needs design_baseline = episode"),
        (DesignBaseline::Episode, 0, "must be at least 1"),
    ] {
        let e = PpoConfig {
            design_baseline: baseline,
            body_episodes: Some(n),
            ..PpoConfig::default()
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(
            e.contains(&format!("ppo.body_episodes = {n}")) && e.contains(why),
            "{e}"
        );
    }
}

#[test]
fn an_update_under_the_empty_floor_its_designs_were_sampled_with_reads_them_as_on_policy() {
    let floor = 0.4;
    let (policy, input, targets) = sampled_minibatch_with(floor, 0.0);
    let c = policy.config().clone();
    let cfg = PpoConfig {
        design_ratio: ActionRatio::Joint,
        control_ratio: ActionRatio::Joint,
        ..PpoConfig::default()
    };
    // D60: the floor the actors sampled under gives ratio 1 on every row.
    let (_, under) = ppo_loss_floored(&policy, &cfg, &input, &targets, floor).unwrap();
    assert!(under.approx_kl.abs() < 1e-5, "{}", under.approx_kl);
    assert_eq!(under.clip_fraction, 0.0);
    // Read without it, the same designs look off-policy.
    let (_, without) = ppo_loss(&policy, &cfg, &input, &targets).unwrap();
    assert!(without.approx_kl.abs() > 1e-3, "{}", without.approx_kl);

    // A learner's plain update reads its config's floor at its version.
    let schedule = EmptyFloor {
        probability: floor,
        iterations: 10,
    };
    let mut t = collect_floored(
        &Learner::new(
            Policy::new(c.clone(), 3, &Device::Cpu).unwrap(),
            cfg.clone(),
        ),
        &mut toy_envs(4),
        32,
        floor,
        &mut StdRng::seed_from_u64(6),
    );
    t.policy_version = 0;
    let floored_cfg = PpoConfig {
        empty_floor: Some(schedule),
        ..cfg.clone()
    };
    let mut a = Learner::new(
        Policy::new(c.clone(), 3, &Device::Cpu).unwrap(),
        floored_cfg,
    );
    let mut b = Learner::new(
        Policy::new(c.clone(), 3, &Device::Cpu).unwrap(),
        cfg.clone(),
    );
    let mut n = Learner::new(Policy::new(c, 3, &Device::Cpu).unwrap(), cfg);
    a.update(
        std::slice::from_ref(&t),
        1e-3,
        &mut StdRng::seed_from_u64(2),
    )
    .unwrap();
    b.update_weighted(
        std::slice::from_ref(&t),
        1e-3,
        1.0,
        floor,
        &mut StdRng::seed_from_u64(2),
    )
    .unwrap();
    n.update(&[t], 1e-3, &mut StdRng::seed_from_u64(2)).unwrap();
    let weights = |l: &Learner| l.policy.values().unwrap();
    assert_eq!(weights(&a), weights(&b));
    assert_ne!(weights(&a), weights(&n));
}

#[test]
fn an_empty_floor_outside_zero_and_one_or_over_no_iterations_is_refused_by_name() {
    for (probability, iterations, field) in [
        (1.0, 10, "ppo.empty_floor.probability"),
        (0.0, 10, "ppo.empty_floor.probability"),
        (f64::NAN, 10, "ppo.empty_floor.probability"),
        (0.2, 0, "ppo.empty_floor.iterations"),
    ] {
        let cfg = PpoConfig {
            empty_floor: Some(EmptyFloor {
                probability,
                iterations,
            }),
            ..PpoConfig::default()
        };
        let e = cfg.validate().expect_err("refused").to_string();
        assert!(e.contains(field), "{e}");
    }
}
