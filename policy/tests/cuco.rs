//! CuCo's network (decisions D30): the NCA designer's shapes and rule, the
//! design rows' log-probabilities and values, and the curriculum's new
//! position embeddings.

use candle_core::Device;
use preco_policy::{dist, ActMode, ObsBatch, ObsRow, Policy, PolicyConfig, PolicyInput, Variant};
use rand::rngs::StdRng;
use rand::SeedableRng;

const F: usize = 18;

/// A design row: the raw 3×3 windows of `canvas` (n×n codes, outside = 0).
fn design_tokens(canvas: &[Vec<u8>]) -> Vec<f32> {
    let n = canvas.len();
    let mut t = vec![0.0f32; n * n * F];
    for r in 0..n {
        for c in 0..n {
            let mut k = 0;
            for dr in -1i64..=1 {
                for dc in -1i64..=1 {
                    let (rr, cc) = (r as i64 + dr, c as i64 + dc);
                    if rr >= 0 && cc >= 0 && rr < n as i64 && cc < n as i64 {
                        t[(r * n + c) * F + k] = f32::from(canvas[rr as usize][cc as usize]);
                    }
                    k += 1;
                }
            }
        }
    }
    t
}

fn seed_canvas(n: usize) -> Vec<Vec<u8>> {
    let mut c = vec![vec![0u8; n]; n];
    c[n / 2][n / 2] = 1;
    c
}

#[test]
fn the_nca_has_morphfcnets_shapes_and_5125_parameters() {
    let config = PolicyConfig::cuco(25, 2);
    assert_eq!(config.variant, Variant::Cuco);
    assert_eq!(config.token_dim, 18);
    let p = Policy::new(config, 0, &Device::Cpu).unwrap();
    let shapes: Vec<(String, Vec<usize>)> = p
        .names()
        .iter()
        .cloned()
        .zip(p.shapes())
        .filter(|(n, _)| n.starts_with("nca."))
        .collect();
    let expect = [
        ("nca.l1.weight", vec![64, 9]),
        ("nca.l1.bias", vec![64]),
        ("nca.l2.weight", vec![64, 64]),
        ("nca.l2.bias", vec![64]),
        ("nca.l3.weight", vec![5, 64]),
        ("nca.l3.bias", vec![5]),
    ];
    assert_eq!(shapes.len(), expect.len());
    for ((name, shape), (en, es)) in shapes.iter().zip(expect) {
        assert_eq!((name.as_str(), shape), (en, &es));
    }
    let nca: usize = shapes
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    assert_eq!(nca, 5125);
    // Controller and critic are the reference's 40,641 each (§2.2).
    assert_eq!(p.n_params(), 2 * 40_641 + 5125);
    // No transformer design head.
    assert!(!p.names().iter().any(|n| n.starts_with("design")));
}

#[test]
fn the_nca_is_one_local_rule_on_raw_windows() {
    let config = PolicyConfig::cuco(25, 2);
    let p = Policy::new(config.clone(), 3, &Device::Cpu).unwrap();
    let canvas = seed_canvas(5);
    let tokens = design_tokens(&canvas);
    let mut batch = ObsBatch::new(&config);
    let row = ObsRow {
        design: true,
        tokens: &tokens,
        other: &[0.0; 2],
        pad: &[0; 25],
        act_mask: &[1; 25],
    };
    batch.push(row).unwrap();
    let input = PolicyInput::new(&batch, None, &Device::Cpu).unwrap();
    let out = p.forward_detached(&input).unwrap();
    let logits = out
        .design_logits
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    // The MLP by hand from the weights: raw codes (no /3), tanh, tanh.
    let names = p.names();
    let values = p.values().unwrap();
    let get = |n: &str| &values[names.iter().position(|x| x == n).unwrap()];
    let layer = |x: &[f64], w: &[f32], b: &[f32], out: usize, tanh: bool| -> Vec<f64> {
        (0..out)
            .map(|o| {
                let s = f64::from(b[o])
                    + x.iter()
                        .enumerate()
                        .map(|(i, v)| f64::from(w[o * x.len() + i]) * v)
                        .sum::<f64>();
                if tanh {
                    s.tanh()
                } else {
                    s
                }
            })
            .collect()
    };
    for cell in [0, 7, 12] {
        let x: Vec<f64> = tokens[cell * F..cell * F + 9]
            .iter()
            .map(|&v| f64::from(v))
            .collect();
        let h = layer(&x, get("nca.l1.weight"), get("nca.l1.bias"), 64, true);
        let h = layer(&h, get("nca.l2.weight"), get("nca.l2.bias"), 64, true);
        let l = layer(&h, get("nca.l3.weight"), get("nca.l3.bias"), 5, false);
        for m in 0..5 {
            let got = f64::from(logits[cell * 5 + m]);
            assert!(
                (got - l[m]).abs() < 1e-4,
                "cell {cell} material {m}: {got} vs {}",
                l[m]
            );
        }
    }
    // Cells with the same window get the same logits (all-empty corners).
    assert_eq!(logits[0..5], logits[4 * 5..5 * 5]);
    // The control half of a design token is not the NCA's input.
    let mut noisy = tokens.clone();
    for cell in 0..25 {
        noisy[cell * F + 9..cell * F + 18].fill(0.7);
    }
    let mut b2 = ObsBatch::new(&config);
    b2.push(ObsRow {
        tokens: &noisy,
        ..row
    })
    .unwrap();
    let out2 = p
        .forward_detached(&PolicyInput::new(&b2, None, &Device::Cpu).unwrap())
        .unwrap();
    assert_eq!(
        logits,
        out2.design_logits
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    );
}

#[test]
fn a_design_action_is_scored_over_all_cells_and_valued_with_a_zero_task_vector() {
    let config = PolicyConfig::cuco(9, 2);
    let p = Policy::new(config.clone(), 5, &Device::Cpu).unwrap();
    let tokens = design_tokens(&seed_canvas(3));
    let mut batch = ObsBatch::new(&config);
    batch
        .push(ObsRow {
            design: true,
            tokens: &tokens,
            other: &[0.0; 2],
            pad: &[0; 9],
            act_mask: &[1; 9],
        })
        .unwrap();
    let mut rng = StdRng::seed_from_u64(2);
    let acted = p.act(&batch, ActMode::Sample, &mut rng).unwrap();
    let input = PolicyInput::new(&batch, None, &Device::Cpu).unwrap();
    let out = p.forward_detached(&input).unwrap();
    let logits = out
        .design_logits
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    // Sum over all 9 cells, gated or not.
    let by_hand: f64 = (0..9)
        .map(|c| dist::log_softmax(&logits[c * 5..c * 5 + 5])[acted.actions[0][c] as usize])
        .sum();
    assert!((f64::from(acted.log_probs[0]) - by_hand).abs() < 1e-4);
    let ev = p.evaluate(&input, &acted.actions[0]).unwrap();
    let lp = ev.log_probs.to_vec1::<f32>().unwrap()[0];
    assert!((f64::from(lp) - by_hand).abs() < 1e-4);
    let ent = ev.entropy.to_vec1::<f32>().unwrap()[0];
    let ent_by_hand: f64 = (0..9)
        .map(|c| dist::categorical_entropy(&logits[c * 5..c * 5 + 5]))
        .sum();
    assert!((f64::from(ent) - ent_by_hand).abs() < 1e-4);
    // A design row's value ignores the task vector (zero, as in CuCo) and
    // the padding flags (all N cells count).
    let value = out.values.to_vec1::<f32>().unwrap()[0];
    let mut b2 = ObsBatch::new(&config);
    b2.push(ObsRow {
        design: true,
        tokens: &tokens,
        other: &[3.0, -2.0],
        pad: &[1; 9],
        act_mask: &[1; 9],
    })
    .unwrap();
    let out2 = p
        .forward_detached(&PolicyInput::new(&b2, None, &Device::Cpu).unwrap())
        .unwrap();
    assert_eq!(value, out2.values.to_vec1::<f32>().unwrap()[0]);
}

#[test]
fn a_cuco_batch_mixes_design_and_control_rows() {
    let config = PolicyConfig::cuco(9, 2);
    let p = Policy::new(config.clone(), 1, &Device::Cpu).unwrap();
    let design = design_tokens(&seed_canvas(3));
    let mut control = design.clone();
    for (i, v) in control.iter_mut().enumerate() {
        if i % F >= 9 {
            *v = ((i % 7) as f32 - 3.0) * 0.1;
        }
    }
    let mut batch = ObsBatch::new(&config);
    for (d, t) in [(false, &control), (true, &design), (false, &control)] {
        batch
            .push(ObsRow {
                design: d,
                tokens: t,
                other: &[0.1, 0.2],
                pad: &[0, 0, 0, 0, 0, 0, 0, 1, 0],
                act_mask: &[0, 0, 1, 1, 1, 1, 1, 1, 0],
            })
            .unwrap();
    }
    let mut rng = StdRng::seed_from_u64(2);
    let acted = p.act(&batch, ActMode::Sample, &mut rng).unwrap();
    assert!(acted.actions[1]
        .iter()
        .all(|m| m.fract() == 0.0 && *m < 5.0));
    assert_eq!(acted.values[0], acted.values[2]);
    let input = PolicyInput::new(&batch, None, &Device::Cpu).unwrap();
    let actions: Vec<f32> = input
        .order
        .iter()
        .flat_map(|&r| acted.actions[r].clone())
        .collect();
    let ev = p.evaluate(&input, &actions).unwrap();
    let lp = ev.log_probs.to_vec1::<f32>().unwrap();
    for (j, &r) in input.order.iter().enumerate() {
        assert!((lp[j] - acted.log_probs[r]).abs() < 1e-3, "row {r}");
    }
    // Gradients reach the NCA, the controller and the critic.
    let loss = (ev.log_probs.sum_all().unwrap() + ev.values.sum_all().unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    for prefix in [
        "nca.l1",
        "control.embed",
        "critic.embed",
        "control_head.out",
    ] {
        let i = p
            .names()
            .iter()
            .position(|n| n.starts_with(prefix))
            .unwrap();
        let g = grads.get(p.vars()[i].as_tensor()).expect(prefix);
        let norm: f32 = g.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(norm > 0.0, "{prefix} has no gradient");
    }
}

#[test]
fn a_new_sequence_length_keeps_every_weight_but_the_position_embeddings() {
    let small = PolicyConfig::cuco(9, 2);
    let big = PolicyConfig::cuco(25, 2);
    let p = Policy::new(small, 4, &Device::Cpu).unwrap();
    let q = p.with_new_sequence_length(big.clone(), 11).unwrap();
    let fresh = Policy::new(big, 11, &Device::Cpu).unwrap();
    assert_eq!(q.names(), p.names());
    let (pv, qv, fv) = (
        p.values().unwrap(),
        q.values().unwrap(),
        fresh.values().unwrap(),
    );
    let mut positions = 0;
    for (i, name) in q.names().iter().enumerate() {
        if Policy::depends_on_sequence_length(name) {
            positions += 1;
            assert_eq!(q.shapes()[i], vec![25, 64], "{name}");
            assert_eq!(qv[i], fv[i], "{name}: drawn afresh from the new seed");
        } else {
            assert_eq!(qv[i], pv[i], "{name} is kept");
        }
    }
    assert_eq!(positions, 2, "the controller's and the critic's");
    // Another network (a PreCo one) cannot take the weights.
    assert!(p
        .with_new_sequence_length(PolicyConfig::reference_small(25, 2), 1)
        .is_err());
}
