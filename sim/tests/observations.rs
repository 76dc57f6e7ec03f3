//! Observation queries against whole EvoGym env episodes (`env/*.json`): the
//! velocity, orientation, relative-position and floor observations rebuilt from
//! our snapshots must hash (SHA-256 of every observation at full precision) to
//! EvoGym's `obs_sha256`, i.e. agree bit for bit. Only tasks whose
//! observation is made of these pieces are checked here; rewards and the
//! other tasks belong to the tasks crate.

use preco_sim::query::{numpy_row_mean, voxel_round_trip};
use preco_sim::{Body, Simulator, World};
use serde_json::Value;
use sha2::{Digest, Sha256};
use std::path::PathBuf;

fn case(name: &str) -> Value {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/reference/evogym/env")
        .join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).expect("case is JSON")
}

/// Observation layout pieces, in order.
#[derive(Clone, Copy)]
enum Piece {
    Velocity,
    Orientation,
    Relative,
    Floor,
    /// `PackageBase.get_obs`: robot COM velocity, package COM minus robot COM,
    /// package COM velocity, from `BenchmarkBase.object_*_at_time` values.
    Package,
}

fn observation(
    sim: &Simulator,
    robot: usize,
    terrain: &[usize],
    t: usize,
    pieces: &[Piece],
) -> Vec<f64> {
    let mut obs = Vec::new();
    for p in pieces {
        match p {
            Piece::Velocity => {
                let v = sim.com_velocity_observation(robot, t).unwrap();
                obs.extend_from_slice(&v);
            }
            Piece::Orientation => obs.push(sim.object_orientation(robot, t).unwrap()),
            Piece::Relative => obs.extend(sim.relative_position_observation(robot, t).unwrap()),
            Piece::Floor => obs.extend(sim.floor_observation(robot, terrain, t, 5, 5.0).unwrap()),
            Piece::Package => {
                let package = terrain[0];
                let mean = |v: &[f64]| numpy_row_mean(&voxel_round_trip(v));
                let (rx, ry) = sim.object_positions(robot, t).unwrap();
                let (rvx, rvy) = sim.object_velocities(robot, t).unwrap();
                let (px, py) = sim.object_positions(package, t).unwrap();
                let (pvx, pvy) = sim.object_velocities(package, t).unwrap();
                obs.extend([
                    mean(rvx),
                    mean(rvy),
                    mean(px) - mean(rx),
                    mean(py) - mean(ry),
                    mean(pvx),
                    mean(pvy),
                ]);
            }
        }
    }
    obs
}

fn check(file: &str, terrain_names: &[&str], pieces: &[Piece]) {
    let c = case(file);
    let env_id = c["env_id"].as_str().unwrap();
    let rows: Vec<Vec<i64>> = serde_json::from_value(c["robot"]["body"].clone()).unwrap();
    let body = Body::from_codes(&rows).unwrap();
    let (x, y) = (
        c["robot"]["placement_voxels"]["x"].as_u64().unwrap() as usize,
        c["robot"]["placement_voxels"]["y"].as_u64().unwrap() as usize,
    );
    let mut world = World::builtin(env_id).unwrap();
    let connections: Option<Vec<(usize, usize)>> =
        serde_json::from_value(c["robot"]["connections"].clone()).unwrap();
    world.add_object("robot", body, connections, x, y).unwrap();
    let mut sim = Simulator::new(&world).unwrap();
    let robot = sim.object_index("robot").unwrap();
    let terrain: Vec<usize> = terrain_names
        .iter()
        .map(|n| sim.object_index(n).unwrap())
        .collect();
    let mut h = Sha256::new();
    let mut push = |o: &[f64]| o.iter().for_each(|v| h.update(v.to_le_bytes()));
    let first = observation(&sim, robot, &terrain, 0, pieces);
    assert_eq!(first.len() as u64, c["obs_dim"].as_u64().unwrap());
    push(&first);
    let actions: Vec<Vec<f64>> = serde_json::from_value(c["actions"].clone()).unwrap();
    for a in &actions {
        let a: Vec<f64> = a.iter().map(|v| v.clamp(0.6, 1.6)).collect();
        sim.set_action(robot, &a).unwrap();
        sim.step();
        // After an unstable step the time has not advanced: the observation is
        // the previous one, as in EvoGym.
        push(&observation(&sim, robot, &terrain, sim.time(), pieces));
    }
    let ours: String = h.finalize().iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!(
        ours,
        c["obs_sha256"].as_str().unwrap(),
        "{file}: observations differ from EvoGym's"
    );
}

#[test]
fn walker_observations_are_bit_exact() {
    check(
        "env_Walker-v0_speed_bot.json",
        &[],
        &[Piece::Velocity, Piece::Relative],
    );
    check(
        "env_Walker-v0_cut.json",
        &[],
        &[Piece::Velocity, Piece::Relative],
    );
}

#[test]
fn climber_and_package_observations_are_bit_exact() {
    use Piece::*;
    check("env_Climber-v0_speed_bot.json", &[], &[Velocity, Relative]);
    check(
        "env_Climber-v0_all_materials.json",
        &[],
        &[Velocity, Relative],
    );
    for f in [
        "env_Pusher-v0_speed_bot.json",
        "env_Carrier-v0_speed_bot.json",
        "env_Carrier-v0_all_materials.json",
        "env_Thrower-v0_speed_bot.json",
        "env_Thrower-v0_all_materials.json",
    ] {
        check(f, &["package"], &[Package, Relative]);
    }
}

#[test]
fn stepper_and_jumper_observations_are_bit_exact() {
    use Piece::*;
    let full = [Velocity, Orientation, Relative, Floor];
    for f in [
        "env_UpStepper-v0_all_materials.json",
        "env_DownStepper-v0_speed_bot.json",
        "env_ObstacleTraverser-v0_speed_bot.json",
        "env_ObstacleTraverser-v1_speed_bot.json",
        "env_Hurdler-v0_speed_bot.json",
        "env_Hurdler-v0_vbot.json",
    ] {
        check(f, &["ground"], &full);
    }
    check(
        "env_GapJumper-v0_all_materials.json",
        &[
            "platform_1",
            "platform_2",
            "platform_3",
            "platform_4",
            "platform_5",
        ],
        &full,
    );
    let platforms = [
        "platform_1",
        "platform_2",
        "platform_3",
        "platform_4",
        "platform_5",
        "platform_6",
        "platform_7",
    ];
    check("env_PlatformJumper-v0_speed_bot.json", &platforms, &full);
    check("env_PlatformJumper-v0_vbot.json", &platforms, &full);
}

#[test]
fn orientation_and_floor_observations_are_bit_exact() {
    check(
        "env_UpStepper-v0_speed_bot.json",
        &["ground"],
        &[
            Piece::Velocity,
            Piece::Orientation,
            Piece::Relative,
            Piece::Floor,
        ],
    );
    check(
        "env_BridgeWalker-v0_speed_bot.json",
        &[],
        &[Piece::Velocity, Piece::Orientation, Piece::Relative],
    );
    check(
        "env_GapJumper-v0_speed_bot.json",
        &[
            "platform_1",
            "platform_2",
            "platform_3",
            "platform_4",
            "platform_5",
        ],
        &[
            Piece::Velocity,
            Piece::Orientation,
            Piece::Relative,
            Piece::Floor,
        ],
    );
}
