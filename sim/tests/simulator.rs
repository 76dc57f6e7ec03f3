//! Behaviour of the simulator API: bad input gives typed errors, runs are
//! deterministic, reset and clone reproduce trajectories bit for bit, the
//! instability abort follows EvoGym, and both instruction-set builds agree.

use preco_sim::bench::{bench25, sine_action, walker_bench25};
use preco_sim::{Body, BodyError, Material, SimError, Simulator, StepOutcome, World, WorldError};

fn positions(sim: &Simulator, t: usize) -> Vec<u64> {
    let s = sim.snapshot(t).expect("snapshot exists");
    s.x.iter()
        .chain(s.y)
        .chain(s.vx)
        .chain(s.vy)
        .map(|v| v.to_bits())
        .collect()
}

fn run(sim: &mut Simulator, robot: usize, steps: usize) {
    let n = sim.model().objects[robot].actuators.len();
    for _ in 0..steps {
        let t = sim.time();
        let a: Vec<f64> = (0..n).map(|i| sine_action(t, i)).collect();
        sim.set_action(robot, &a).unwrap();
        assert!(sim.step().is_stable());
    }
}

#[test]
fn body_errors_name_the_cell() {
    let e = Body::from_codes(&[vec![1, 1], vec![1]]).unwrap_err();
    assert_eq!(
        e,
        BodyError::NotRectangular {
            row: 1,
            len: 1,
            expected: 2
        }
    );
    let e = Body::from_codes(&[vec![1, 9]]).unwrap_err();
    assert_eq!(
        e,
        BodyError::UnknownMaterial {
            row: 0,
            col: 1,
            code: 9
        }
    );
    assert!(e
        .to_string()
        .contains("unknown material code 9 at row 0, column 1"));
    assert!(matches!(
        Body::from_codes(&[]),
        Err(BodyError::EmptyGrid { .. })
    ));
    let body = Body::from_codes(&[vec![3, 3], vec![0, 3]]).unwrap();
    // 0 and 3 are diagonal, 1 and 2 are not neighbours, 2 is empty.
    assert!(matches!(
        body.validate_connections(&[(0, 3)]),
        Err(BodyError::ConnectionNotAdjacent {
            index: 0,
            a: 0,
            b: 3
        })
    ));
    assert!(matches!(
        body.validate_connections(&[(0, 1), (0, 2)]),
        Err(BodyError::ConnectionToEmpty { index: 1, .. })
    ));
    assert!(matches!(
        body.validate_connections(&[(0, 7)]),
        Err(BodyError::ConnectionOutOfRange { .. })
    ));
    assert!(matches!(
        body.validate_connections(&[(-1, 0)]),
        Err(BodyError::ConnectionOutOfRange { .. })
    ));
}

#[test]
fn world_rejects_overlap_disconnection_and_duplicates() {
    let mut w = World::builtin("Walker-v0").unwrap();
    let e = w.add_object("robot", bench25(), None, 1, 0).unwrap_err();
    match &e {
        WorldError::Overlap {
            name,
            other,
            cell_y,
            ..
        } => {
            assert_eq!(name, "robot");
            assert_eq!(other, "ground");
            assert_eq!(*cell_y, 0);
        }
        other => panic!("expected an overlap, got {other}"),
    }
    assert!(e.to_string().contains("overlaps object \"ground\""));
    let split = Body::from_codes(&[vec![3, 0, 3]]).unwrap();
    assert!(matches!(
        w.add_object("robot", split, None, 1, 1),
        Err(WorldError::NotConnected { .. })
    ));
    let body = Body::from_codes(&[vec![3, 3]]).unwrap();
    // Without the connection the two voxels are two pieces.
    assert!(matches!(
        w.add_object("robot", body.clone(), Some(vec![]), 1, 1),
        Err(WorldError::NotConnected { .. })
    ));
    w.add_object("robot", body.clone(), None, 1, 1).unwrap();
    assert!(matches!(
        w.add_object("robot", body, None, 5, 1),
        Err(WorldError::DuplicateName { .. })
    ));
    let e = World::builtin("Walker-v9").unwrap_err();
    assert!(
        e.to_string().contains("Walker-v0"),
        "lists valid names: {e}"
    );
    assert!(matches!(
        w.add_object("empty", Body::empty(2, 2), None, 10, 1),
        Err(WorldError::EmptyObject { .. })
    ));
}

#[test]
fn actions_are_checked() {
    let (mut sim, robot) = walker_bench25();
    let ground = sim.object_index("ground").unwrap();
    assert_eq!(
        sim.set_action(robot, &[1.0; 3]),
        Err(SimError::ActionLength {
            robot: "robot".into(),
            expected: 10,
            got: 3
        })
    );
    let mut a = vec![1.0; 10];
    a[4] = f64::NAN;
    assert!(matches!(
        sim.set_action(robot, &a),
        Err(SimError::NonFiniteAction { index: 4, .. })
    ));
    a[4] = f64::INFINITY;
    assert!(matches!(
        sim.set_action(robot, &a),
        Err(SimError::NonFiniteAction { index: 4, .. })
    ));
    assert_eq!(
        sim.set_action(ground, &[1.0]),
        Err(SimError::NotARobot("ground".into()))
    );
    assert_eq!(sim.set_action(7, &[1.0]), Err(SimError::UnknownObject(7)));
    assert!(matches!(
        sim.snapshot(1),
        Err(SimError::NoSnapshot {
            requested: 1,
            current: 0
        })
    ));
    assert!(matches!(
        sim.object_com(9, 0),
        Err(SimError::UnknownObject(9))
    ));
}

#[test]
fn runs_are_deterministic_and_reset_replays_exactly() {
    let (mut a, robot) = walker_bench25();
    let (mut b, _) = walker_bench25();
    run(&mut a, robot, 40);
    run(&mut b, robot, 40);
    assert_eq!(positions(&a, 40), positions(&b, 40));
    // A clone continues exactly like the original.
    let mut c = a.clone();
    run(&mut a, robot, 10);
    run(&mut c, robot, 10);
    assert_eq!(positions(&a, 50), positions(&c, 50));
    // Reset returns to step 0 and the same actions replay the same states.
    let first: Vec<Vec<u64>> = (0..=20).map(|t| positions(&a, t)).collect();
    a.reset();
    assert_eq!(a.time(), 0);
    assert!(a.snapshot(1).is_err());
    run(&mut a, robot, 20);
    for (t, s) in first.iter().enumerate() {
        assert_eq!(&positions(&a, t), s, "step {t} differs after reset");
    }
    // revert(t) continues like the original run from step t.
    let mut d = b.clone();
    d.revert(30).unwrap();
    run(&mut d, robot, 10);
    assert_eq!(positions(&d, 40), positions(&b, 40));
}

#[test]
fn baseline_and_wide_builds_agree_bit_for_bit() {
    let (mut wide, robot) = walker_bench25();
    let (mut base, _) = walker_bench25();
    base.set_wide_kernels(false);
    run(&mut wide, robot, 60);
    run(&mut base, robot, 60);
    for t in [1, 10, 60] {
        assert_eq!(positions(&wide, t), positions(&base, t), "step {t}");
    }
}

#[test]
fn self_overlap_aborts_the_step_like_evogym() {
    // The reference `cut` robot: all materials with two connections removed; its
    // unconnected touching voxels push apart and it becomes unstable at step 5.
    let body = Body::from_codes(&[
        vec![1, 2, 3, 4, 2],
        vec![4, 3, 2, 1, 3],
        vec![2, 0, 4, 0, 1],
        vec![3, 0, 2, 0, 4],
        vec![4, 0, 1, 0, 3],
    ])
    .unwrap();
    let mut conn = body.full_connectivity();
    conn.retain(|&p| p != (0, 1) && p != (3, 8));
    let mut w = World::builtin("Walker-v0").unwrap();
    w.add_object("robot", body, Some(conn), 1, 1).unwrap();
    let mut sim = Simulator::new(&w).unwrap();
    let robot = sim.object_index("robot").unwrap();
    let n = sim.model().objects[robot].actuators.len();
    let mut outcome = StepOutcome::Stable;
    for _ in 0..10 {
        sim.set_action(robot, &vec![1.0; n]).unwrap();
        outcome = sim.step();
        if !outcome.is_stable() {
            break;
        }
    }
    assert!(
        matches!(outcome, StepOutcome::Unstable { .. }),
        "cut robot must become unstable"
    );
    assert_eq!(
        sim.time(),
        4,
        "the reference run becomes unstable in step 5"
    );
    // Time did not advance past the last stable step and no snapshot was saved.
    let t = sim.time();
    assert!(sim.snapshot(t + 1).is_err());
    assert!(sim.object_com(robot, t).is_ok());
}

#[test]
fn queries_have_evogym_shapes() {
    let (sim, robot) = walker_bench25();
    let ground = sim.object_index("ground").unwrap();
    let n = sim.model().objects[robot].points.len();
    let rel = sim.relative_positions(robot, 0).unwrap();
    assert_eq!(rel.len(), 2 * n);
    let (xs, ys) = rel.split_at(n);
    assert!(xs.iter().sum::<f64>().abs() < 1e-12 && ys.iter().sum::<f64>().abs() < 1e-12);
    let com = sim.object_com(robot, 0).unwrap();
    assert!((com.x - 0.35).abs() < 1e-12 && (com.y - 0.35).abs() < 1e-12);
    assert_eq!(sim.object_com_velocity(robot, 0).unwrap().norm(), 0.0);
    let floor = sim.floor_observation(robot, &[ground], 0, 5, 5.0).unwrap();
    assert_eq!(floor.len(), 11);
    assert!(floor.iter().all(|&f| (0.0..=0.5).contains(&f)));
    // The robot's COM is 2.5 voxels above the ground's top: where a bin sees
    // ground vertices, the distance is 0.25 m.
    assert!(floor.iter().any(|&f| (f - 0.25).abs() < 1e-9), "{floor:?}");
    let theta = sim.object_orientation(robot, 0).unwrap();
    assert!(
        (0.0..0.005).contains(&theta),
        "time-0 orientation is rounding noise: {theta}"
    );
    assert_eq!(
        sim.model().objects[robot]
            .voxels
            .iter()
            .filter(|v| v.material == Material::Rigid)
            .count(),
        5
    );
}
