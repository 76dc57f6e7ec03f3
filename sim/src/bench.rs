//! The standard simulator workload used by `preco bench sim` and the criterion
//! benchmark: the reference `bench25` robot in Walker-v0 under the reference
//! sine schedule (offset 1.1, amplitude 0.5, period 20, phase 1 per actuator).

use crate::{Body, Simulator, World};

/// The 5×5 `bench25` robot of the reference data (25 voxels, 10 actuators).
pub fn bench25() -> Body {
    Body::from_codes(&[
        vec![1, 3, 2, 3, 1],
        vec![2, 4, 2, 4, 2],
        vec![3, 2, 1, 2, 3],
        vec![2, 4, 2, 4, 2],
        vec![1, 3, 2, 3, 1],
    ])
    .expect("bench25 is a valid body")
}

/// The reference sine schedule: action of actuator `i` at step `t`.
pub fn sine_action(t: usize, i: usize) -> f64 {
    let x = (2.0 * std::f64::consts::PI * t as f64) / 20.0 + 1.0 * i as f64 + 0.0;
    (1.1 + 0.5 * x.sin()).clamp(0.6, 1.6)
}

/// A simulator of `bench25` placed at (1, 1) in Walker-v0, and the robot's index.
pub fn walker_bench25() -> (Simulator, usize) {
    let mut world = World::builtin("Walker-v0").expect("Walker-v0 is built in");
    world
        .add_object("robot", bench25(), None, 1, 1)
        .expect("bench25 fits Walker-v0 at (1, 1)");
    let sim = Simulator::new(&world).expect("Walker-v0 with bench25 builds");
    let robot = sim.object_index("robot").expect("robot was added");
    (sim, robot)
}

/// Runs `steps` environment steps of the sine schedule, resetting after
/// `episode` steps or an unstable step, as an episodic rollout would.
/// Returns the number of unstable steps seen.
pub fn run_sine(sim: &mut Simulator, robot: usize, steps: usize, episode: usize) -> usize {
    let n_act = sim.model().objects[robot].actuators.len();
    let mut actions = vec![0.0; n_act];
    let mut unstable = 0;
    for _ in 0..steps {
        let t = sim.time();
        for (i, a) in actions.iter_mut().enumerate() {
            *a = sine_action(t, i);
        }
        sim.set_action(robot, &actions)
            .expect("action length matches");
        let ok = sim.step().is_stable();
        if !ok {
            unstable += 1;
        }
        if !ok || sim.time() >= episode {
            sim.reset();
        }
    }
    unstable
}
