//! Policy network: shapes, masking, distributions, determinism, weights files.

use candle_core::Device;
use preco_policy::config::{DESIGN_DIM, MODULAR_DIM};
use preco_policy::{
    dist, ActMode, Acted, Evaluation, ObsBatch, ObsRow, Policy, PolicyConfig, PolicyInput,
    PolicyOutput, Variant,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn tiny(variant: Variant) -> PolicyConfig {
    PolicyConfig {
        variant,
        layers: 2,
        d_model: 16,
        d_ff: 24,
        decoder_hidden: 8,
        heads: 2,
        ..PolicyConfig::paper(9, 3)
    }
}

/// A random control row: 3×3 body with `empty` cells padded.
fn control_row(
    rng: &mut StdRng,
    c: &PolicyConfig,
    empty: &[usize],
) -> (Vec<f32>, Vec<f32>, Vec<u8>, Vec<u8>) {
    let n = c.n_cells;
    let tokens: Vec<f32> = (0..n * c.token_dim)
        .map(|_| rng.gen_range(-1.0..1.0))
        .collect();
    let other: Vec<f32> = (0..c.other_dim).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let pad: Vec<u8> = (0..n).map(|i| u8::from(empty.contains(&i))).collect();
    let act: Vec<u8> = (0..n)
        .map(|i| u8::from(empty.contains(&i) || i % 2 == 1))
        .collect();
    (tokens, other, pad, act)
}

/// One row: design flag, tokens, task vector, padding, actuator mask.
type Row = (bool, Vec<f32>, Vec<f32>, Vec<u8>, Vec<u8>);

fn batch_of(c: &PolicyConfig, rows: &[Row]) -> ObsBatch {
    let mut b = ObsBatch::new(c);
    for (design, t, o, p, a) in rows {
        b.push(ObsRow {
            design: *design,
            tokens: t,
            other: o,
            pad: p,
            act_mask: a,
        })
        .unwrap();
    }
    b
}

/// A tensor's values, flattened.
fn flat(t: &candle_core::Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// Samples actions for `batch`, then re-evaluates them with the graph
/// recorded; also the input (rows in network order) and the forward pass.
fn act_and_evaluate(
    policy: &Policy,
    batch: &ObsBatch,
    rng: &mut StdRng,
) -> (Acted, PolicyInput, PolicyOutput, Evaluation) {
    let acted = policy.act(batch, ActMode::Sample, rng).unwrap();
    let input = PolicyInput::new(batch, None, policy.device()).unwrap();
    let out = policy.forward_detached(&input).unwrap();
    let actions: Vec<f32> = input
        .order
        .iter()
        .flat_map(|&r| acted.actions[r].clone())
        .collect();
    let ev = policy.evaluate(&input, &actions).unwrap();
    (acted, input, out, ev)
}

/// A control row's log-probability and entropy in closed form: the actuator
/// cells (`act_mask` 0) of `actions` under N(`means`, σ(cell)²).
fn gaussian_row(
    act_mask: &[u8],
    actions: &[f32],
    means: &[f32],
    std: impl Fn(usize) -> f64,
) -> (f64, f64) {
    let (mut lp, mut ent) = (0.0, 0.0);
    for (cell, &m) in act_mask.iter().enumerate() {
        if m == 0 {
            let (mu, s) = (f64::from(means[cell]), std(cell));
            lp += dist::gaussian_log_prob(f64::from(actions[cell]), mu, s);
            ent += dist::gaussian_entropy(s);
        }
    }
    (lp, ent)
}

/// f32 network arithmetic against f64 closed forms: the re-evaluated
/// log-probability and entropy, and the rollout's stored log-probability.
fn assert_closed_form(
    what: &str,
    (lp, ent, stored): (f32, f32, f32),
    (want_lp, want_ent): (f64, f64),
) {
    let close = |x: f64, y: f64| (x - y).abs() < 1e-4 * (1.0 + y.abs());
    assert!(close(f64::from(lp), want_lp), "{what}: {lp} vs {want_lp}");
    assert!(
        close(f64::from(ent), want_ent),
        "{what}: entropy {ent} vs {want_ent}"
    );
    assert!(
        close(f64::from(stored), f64::from(lp)),
        "{what}: stored {stored} vs {lp}"
    );
}

#[test]
fn critic_matches_reference_parameter_count() {
    // ModularEvoGym's TransformerModel at d = 64, 1 layer, F = 9, N = 25,
    // k = 2 has 40,641 parameters (modular-codesign.md §2.2). Our critic is
    // that network; the actor adds the design head.
    let c = PolicyConfig {
        token_dim: MODULAR_DIM,
        ..PolicyConfig::reference_small(25, 2)
    };
    let p = Policy::new(c, 0, &Device::Cpu).unwrap();
    let critic: usize = p
        .names()
        .iter()
        .zip(p.vars())
        .filter(|(n, _)| n.starts_with("critic") || n.starts_with("value_head"))
        .map(|(_, v)| v.elem_count())
        .sum();
    assert_eq!(critic, 40_641);
    let control: usize = p
        .names()
        .iter()
        .zip(p.vars())
        .filter(|(n, _)| n.starts_with("actor") || n.starts_with("control_head"))
        .map(|(_, v)| v.elem_count())
        .sum();
    assert_eq!(control, 40_641);
    // The paper's network with PreCo tokens.
    let paper = Policy::new(PolicyConfig::paper(25, 14), 0, &Device::Cpu).unwrap();
    assert_eq!(paper.config().token_dim, DESIGN_DIM + MODULAR_DIM);
    assert!(paper.n_params() > 800_000, "{}", paper.n_params());
}

#[test]
fn same_seed_same_weights_and_layers_start_identical() {
    let c = tiny(Variant::Shared);
    let a = Policy::new(c.clone(), 3, &Device::Cpu).unwrap();
    let b = Policy::new(c.clone(), 3, &Device::Cpu).unwrap();
    let d = Policy::new(c, 4, &Device::Cpu).unwrap();
    assert_eq!(a.values().unwrap(), b.values().unwrap());
    assert_ne!(a.values().unwrap(), d.values().unwrap());
    let vals = a.values().unwrap();
    let get = |name: &str| &vals[a.names().iter().position(|n| n == name).unwrap()];
    assert_eq!(
        get("actor.layer0.ff1.weight"),
        get("actor.layer1.ff1.weight")
    );
}

#[test]
fn masked_tokens_change_no_output() {
    for variant in [Variant::Shared, Variant::Separate] {
        let c = tiny(variant);
        let policy = Policy::new(c.clone(), 1, &Device::Cpu).unwrap();
        let mut rng = StdRng::seed_from_u64(2);
        let empty = [0usize, 4, 8];
        let (t, o, p, a) = control_row(&mut rng, &c, &empty);
        let mut t2 = t.clone();
        for &cell in &empty {
            for x in &mut t2[cell * c.token_dim..(cell + 1) * c.token_dim] {
                *x = rng.gen_range(-5.0..5.0);
            }
        }
        let b1 = batch_of(&c, &[(false, t, o.clone(), p.clone(), a.clone())]);
        let b2 = batch_of(&c, &[(false, t2, o, p, a.clone())]);
        let dev = Device::Cpu;
        let o1 = policy
            .forward_detached(&PolicyInput::new(&b1, None, &dev).unwrap())
            .unwrap();
        let o2 = policy
            .forward_detached(&PolicyInput::new(&b2, None, &dev).unwrap())
            .unwrap();
        assert_eq!(
            o1.values.to_vec1::<f32>().unwrap(),
            o2.values.to_vec1::<f32>().unwrap(),
            "{variant:?}"
        );
        let m1 = flat(&o1.control_mean);
        let m2 = flat(&o2.control_mean);
        for cell in 0..c.n_cells {
            if !empty.contains(&cell) {
                assert_eq!(m1[cell], m2[cell], "{variant:?} cell {cell}");
            }
        }
        // And the action log-probability (actuators only) is unchanged.
        let mut r1 = StdRng::seed_from_u64(9);
        let mut r2 = StdRng::seed_from_u64(9);
        let a1 = policy.act(&b1, ActMode::Sample, &mut r1).unwrap();
        let a2 = policy.act(&b2, ActMode::Sample, &mut r2).unwrap();
        assert_eq!(a1.log_probs, a2.log_probs);
        assert_eq!(a1.values, a2.values);
        // Unmasked tokens do change outputs (the test can fail).
        let (t3, o3, p3, a3) = control_row(&mut rng, &c, &empty);
        let b3 = batch_of(&c, &[(false, t3, o3, p3, a3)]);
        let o3 = policy
            .forward_detached(&PolicyInput::new(&b3, None, &dev).unwrap())
            .unwrap();
        assert_ne!(
            o1.values.to_vec1::<f32>().unwrap(),
            o3.values.to_vec1::<f32>().unwrap()
        );
    }
}

#[test]
fn log_probs_and_entropies_match_closed_forms() {
    for variant in [Variant::Shared, Variant::Separate] {
        let c = tiny(variant);
        let policy = Policy::new(c.clone(), 5, &Device::Cpu).unwrap();
        let mut rng = StdRng::seed_from_u64(3);
        let mut rows = Vec::new();
        for i in 0..6 {
            let (t, o, p, a) = control_row(&mut rng, &c, &[i % 3, 7]);
            rows.push((i % 3 == 0, t, o, p, a));
        }
        let batch = batch_of(&c, &rows);
        let (acted, input, out, ev) = act_and_evaluate(&policy, &batch, &mut rng);
        let lp = ev.log_probs.to_vec1::<f32>().unwrap();
        let ent = ev.entropy.to_vec1::<f32>().unwrap();
        let logits = flat(&out.design_logits);
        let means = flat(&out.control_mean);
        let n = c.n_cells;
        let std = f64::from(c.action_std);
        for (j, &row) in input.order.iter().enumerate() {
            let act = &acted.actions[row];
            let (mut want_lp, mut want_ent) = (0.0, 0.0);
            if j < input.n_design {
                for cell in 0..n {
                    let l = &logits[(j * n + cell) * 5..][..5];
                    want_lp += dist::log_softmax(l)[act[cell] as usize];
                    want_ent += dist::categorical_entropy(l);
                }
            } else {
                let jc = j - input.n_design;
                let mask = batch.row(row).act_mask;
                (want_lp, want_ent) = gaussian_row(mask, act, &means[jc * n..], |_| std);
            }
            let what = format!("{variant:?} row {row}");
            assert_closed_form(
                &what,
                (lp[j], ent[j], acted.log_probs[row]),
                (want_lp, want_ent),
            );
        }
        // Deterministic mode: argmax designs and mean actions.
        let det = policy
            .act(&batch, ActMode::Deterministic, &mut rng)
            .unwrap();
        for (j, &row) in input.order.iter().enumerate() {
            if j >= input.n_design {
                let jc = j - input.n_design;
                assert_eq!(det.actions[row], means[jc * n..(jc + 1) * n].to_vec());
            } else {
                for cell in 0..n {
                    let l = &logits[(j * n + cell) * 5..][..5];
                    assert_eq!(det.actions[row][cell] as usize, dist::argmax(l));
                }
            }
        }
    }
}

#[test]
fn weights_round_trip_and_wrong_shapes_are_named() {
    let dir = std::env::temp_dir().join(format!("preco-policy-test-{}", std::process::id()));
    let path = dir.join("policy.safetensors");
    let c = tiny(Variant::Shared);
    let p = Policy::new(c.clone(), 11, &Device::Cpu).unwrap();
    p.save(&path, serde_json::json!({"test": true})).unwrap();
    assert!(dir.join("policy.json").exists());
    let q = Policy::load(&path, &Device::Cpu).unwrap();
    assert_eq!(p.values().unwrap(), q.values().unwrap());
    assert_eq!(q.config(), &c);
    // A policy of another width cannot take these weights.
    let other = Policy::new(PolicyConfig { d_model: 32, ..c }, 0, &Device::Cpu).unwrap();
    let f = preco_policy::TensorFile::load(&path).unwrap();
    let e = other.load_tensor_file(&f, &path).unwrap_err().to_string();
    assert!(
        e.contains("policy.safetensors") && e.contains("actor.embed.weight") && e.contains("shape"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn zero_or_huge_sizes_and_widths_not_divisible_by_the_heads_are_errors_naming_the_field() {
    type Spoil = fn(&mut PolicyConfig);
    let cases: [(&str, &str, Spoil); 10] = [
        (
            "layers, d_model, d_ff",
            "layers, d_model, d_ff: 2 × (1048576 d_model",
            |c| c.d_model = 1 << 20,
        ),
        (
            "layers, d_model, d_ff",
            "layers, d_model, d_ff: 18446744073709551615 ×",
            |c| c.layers = usize::MAX,
        ),
        ("layers", "layers: 0 (must be ≥ 1)", |c| c.layers = 0),
        ("heads", "heads: 0 (must be ≥ 1)", |c| c.heads = 0),
        ("d_model", "d_model: 0 (must be ≥ 1)", |c| c.d_model = 0),
        (
            "d_model",
            "d_model: 15 (must be a multiple of heads = 2)",
            |c| c.d_model = 15,
        ),
        ("d_ff", "d_ff: 0 (must be ≥ 1)", |c| c.d_ff = 0),
        ("decoder_hidden", "decoder_hidden: 0 (must be ≥ 1)", |c| {
            c.decoder_hidden = 0
        }),
        ("n_cells", "n_cells: 0 (must be ≥ 1)", |c| c.n_cells = 0),
        ("action_std", "action_std: NaN", |c| c.action_std = f32::NAN),
    ];
    for variant in [Variant::Shared, Variant::Separate] {
        for (field, message, spoil) in cases {
            let mut c = tiny(variant);
            spoil(&mut c);
            assert_eq!(c.validate().unwrap_err().field, field);
            match Policy::new(c, 0, &Device::Cpu) {
                Err(preco_policy::PolicyError::InvalidConfig(e)) => {
                    assert_eq!(e.field, field);
                    assert!(e.to_string().starts_with(message), "{field}: {e}");
                }
                other => panic!("{field}: expected a config error, got {other:?}"),
            }
        }
    }
}

#[test]
fn a_weights_file_with_zero_sizes_in_its_metadata_is_an_error_naming_the_file_and_field() {
    let dir = std::env::temp_dir().join(format!("preco-policy-zero-{}", std::process::id()));
    let good = dir.join("policy.safetensors");
    let c = tiny(Variant::Shared);
    Policy::new(c.clone(), 1, &Device::Cpu)
        .unwrap()
        .save(&good, serde_json::Value::Null)
        .unwrap();
    for (field, value) in [("layers", 0), ("d_model", 0), ("d_ff", 0), ("heads", 0)] {
        let mut f = preco_policy::TensorFile::load(&good).unwrap();
        let mut config: serde_json::Value = serde_json::from_str(&f.metadata["config"]).unwrap();
        config[field] = value.into();
        f.metadata.insert("config".into(), config.to_string());
        let crafted = dir.join(format!("crafted-{field}.safetensors"));
        f.save(&crafted).unwrap();
        let e = Policy::load(&crafted, &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&format!("crafted-{field}.safetensors"))
                && e.contains(&format!("{field}: 0 (must be ≥ 1)")),
            "{e}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// CuCo's Jumper-v0 and Thrower-v0 settings (decisions D49): a learned σ per
/// position and task encoders are parameters drawn after all the others,
/// acting and re-evaluation use σᵢ = exp(log σᵢ), and the loss's gradient
/// reaches both.
#[test]
fn a_learned_sigma_and_task_encoders_are_parameters_the_loss_trains() {
    for variant in [Variant::Shared, Variant::Separate, Variant::Cuco] {
        let plain = match variant {
            Variant::Cuco => PolicyConfig {
                layers: 1,
                d_model: 16,
                d_ff: 24,
                decoder_hidden: 8,
                ..PolicyConfig::cuco(9, 3)
            },
            v => tiny(v),
        };
        let text = serde_json::to_string(&plain).unwrap();
        assert!(!text.contains("learned_action_std") && !text.contains("other_encoder"));
        let c = PolicyConfig {
            learned_action_std: true,
            other_encoder: true,
            ..plain.clone()
        };
        let base = Policy::new(plain.clone(), 5, &Device::Cpu).unwrap();
        let policy = Policy::new(c.clone(), 5, &Device::Cpu).unwrap();
        let extra: Vec<&String> = policy.names()[base.names().len()..].iter().collect();
        assert_eq!(
            extra,
            [
                "actor_task_encoder.l1.weight",
                "actor_task_encoder.l1.bias",
                "actor_task_encoder.l2.weight",
                "actor_task_encoder.l2.bias",
                "critic_task_encoder.l1.weight",
                "critic_task_encoder.l1.bias",
                "critic_task_encoder.l2.weight",
                "critic_task_encoder.l2.bias",
                "control_log_std",
            ]
        );
        let (old, new) = (base.values().unwrap(), policy.values().unwrap());
        assert_eq!(
            old[..],
            new[..old.len()],
            "{variant:?}: other parameters changed"
        );
        assert_eq!(policy.shapes()[old.len()], vec![32, 3]);
        assert_eq!(new.last().unwrap(), &vec![0.0f32; 9], "log σ starts at 0");
        assert!(Policy::depends_on_sequence_length("control_log_std"));
        // Give σ a spread so a constant would be caught.
        let mut values = new.clone();
        let last = values.len() - 1;
        values[last] = (0..9).map(|i| -1.5 + 0.3 * i as f32).collect();
        policy.set_values(&values).unwrap();
        let log_std = values[last].clone();

        let mut rng = StdRng::seed_from_u64(3);
        let mut rows = Vec::new();
        for i in 0..6 {
            let (mut t, o, p, a) = control_row(&mut rng, &c, &[i % 3, 7]);
            if variant == Variant::Cuco {
                // Raw window codes in the design part.
                for cell in 0..9 {
                    for k in 0..9 {
                        t[cell * c.token_dim + k] = f32::from(rng.gen_range(0u8..5));
                    }
                }
            }
            rows.push((i % 3 == 0, t, o, p, a));
        }
        let batch = batch_of(&c, &rows);
        let (acted, input, out, ev) = act_and_evaluate(&policy, &batch, &mut rng);
        let means = flat(&out.control_mean);
        let lp = ev.log_probs.to_vec1::<f32>().unwrap();
        let ent = ev.entropy.to_vec1::<f32>().unwrap();
        for (j, &row) in input.order.iter().enumerate().skip(input.n_design) {
            let jc = j - input.n_design;
            let want = gaussian_row(
                batch.row(row).act_mask,
                &acted.actions[row],
                &means[jc * 9..],
                |cell| f64::from(log_std[cell]).exp(),
            );
            let what = format!("{variant:?} row {row}");
            assert_closed_form(&what, (lp[j], ent[j], acted.log_probs[row]), want);
        }
        let loss = (ev.log_probs.sum_all().unwrap() + ev.entropy.sum_all().unwrap()).unwrap();
        let loss = (loss + ev.values.sum_all().unwrap()).unwrap();
        let grads = loss.backward().unwrap();
        for (name, var) in policy.names().iter().zip(policy.vars()) {
            if name.contains("task_encoder.l2.weight") || name == "control_log_std" {
                let g = grads.get(var.as_tensor()).expect(name);
                let g = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert!(
                    g.iter().any(|&x| x != 0.0),
                    "{variant:?}: no gradient reaches {name}"
                );
            }
        }
    }
}

#[test]
fn a_floor_on_the_empty_material_is_the_distribution_sampled_evaluated_and_no_floor_is_the_policys_own(
) {
    let c = tiny(Variant::Shared);
    let policy = Policy::new(c.clone(), 11, &Device::Cpu).unwrap();
    let mut rng = StdRng::seed_from_u64(4);
    let mut rows = Vec::new();
    for i in 0..40 {
        let (t, o, p, a) = control_row(&mut rng, &c, &[]);
        rows.push((i % 4 != 3, t, o, p, a));
    }
    let batch = batch_of(&c, &rows);
    // No floor: the policy's own distribution, draw for draw (D60).
    let own = policy
        .act(&batch, ActMode::Sample, &mut StdRng::seed_from_u64(9))
        .unwrap();
    let unfloored = policy
        .act_floored(&batch, ActMode::Sample, 0.0, &mut StdRng::seed_from_u64(9))
        .unwrap();
    assert_eq!(own, unfloored);

    let floor = 0.4;
    let acted = policy
        .act_floored(
            &batch,
            ActMode::Sample,
            floor,
            &mut StdRng::seed_from_u64(9),
        )
        .unwrap();
    let input = PolicyInput::new(&batch, None, policy.device()).unwrap();
    let out = policy.forward_detached(&input).unwrap();
    let logits = flat(&out.design_logits);
    let actions: Vec<f32> = input
        .order
        .iter()
        .flat_map(|&r| acted.actions[r].clone())
        .collect();
    let ev = policy.evaluate_floored(&input, &actions, floor).unwrap();
    let plain = policy.evaluate(&input, &actions).unwrap();
    let (lp, plain_lp) = (
        ev.log_probs.to_vec1::<f32>().unwrap(),
        plain.log_probs.to_vec1::<f32>().unwrap(),
    );
    let ent = ev.entropy.to_vec1::<f32>().unwrap();
    let n = c.n_cells;
    let (mut empty, mut own_empty) = (0.0, 0.0);
    for (j, &row) in input.order.iter().enumerate() {
        let act = &acted.actions[row];
        if j < input.n_design {
            let (mut want_lp, mut want_ent) = (0.0, 0.0);
            for cell in 0..n {
                let l = &logits[(j * n + cell) * 5..][..5];
                let q = dist::floored_log_probs(l, floor);
                want_lp += q[act[cell] as usize];
                want_ent -= q.iter().map(|x| x.exp() * x).sum::<f64>();
                empty += q[0].exp();
                own_empty += dist::log_softmax(l)[0].exp();
            }
            // What the actor stored is what the update reads.
            assert!((f64::from(acted.log_probs[row]) - want_lp).abs() < 1e-4);
            assert!((f64::from(lp[j]) - want_lp).abs() < 1e-4, "row {row}");
            assert!((f64::from(ent[j]) - want_ent).abs() < 1e-4, "row {row}");
            assert!((lp[j] - plain_lp[j]).abs() > 1e-3, "row {row}");
        } else {
            // Control rows are the policy's own with or without a floor.
            assert_eq!(act, &own.actions[row]);
            assert!((lp[j] - plain_lp[j]).abs() < 1e-6);
        }
    }
    // The floor lifts the empty material's share of the cells.
    let cells = (input.n_design * n) as f64;
    let sampled = input.order[..input.n_design]
        .iter()
        .flat_map(|&r| acted.actions[r].iter())
        .filter(|&&m| m == 0.0)
        .count() as f64;
    assert!(empty / cells >= floor && empty > own_empty);
    let se = (0.25 / cells).sqrt();
    assert!(
        (sampled / cells - empty / cells).abs() < 5.0 * se,
        "{sampled} of {cells} cells empty, expected {empty:.1}"
    );
}
