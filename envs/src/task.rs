//! The 13 EvoGym tasks (`evogym/envs/{walk,traverse,climb,manipulate}.py`).

use preco_sim::query::{numpy_row_mean, voxel_round_trip};
use preco_sim::{
    builtin_robot_placement, Body, SimError, Simulator, World, WorldError, VOXEL_SIZE,
};
use std::f64::consts::PI;
use thiserror::Error;

/// Errors of task construction and stepping.
#[derive(Debug, Error)]
pub enum EnvError {
    /// No task of that name.
    #[error("unknown task {name:?}; valid tasks: {valid}")]
    UnknownTask {
        /// The name asked for.
        name: String,
        /// Comma-separated valid names.
        valid: String,
    },
    /// The robot cannot be placed in the task's world.
    #[error(transparent)]
    World(#[from] WorldError),
    /// The robot has no actuator.
    #[error("the robot has no actuator, so it is not a robot")]
    NoActuator,
    /// A robot larger or smaller than the design space.
    #[error(
        "the robot is {width}x{height} voxels but the design space is {space_width}x{space_height}"
    )]
    RobotDoesNotFit {
        /// Robot width.
        width: usize,
        /// Robot height.
        height: usize,
        /// Design-space width.
        space_width: usize,
        /// Design-space height.
        space_height: usize,
    },
    /// A design action naming no buildable material (valid: 0..=4).
    #[error("design action {index} is {value}, not a material code 0..=4")]
    UnknownMaterial {
        /// Cell index in grid order.
        index: usize,
        /// The value given.
        value: f64,
    },
    /// A body that breaks EvoGym's validity rule.
    #[error(
        "invalid design: the voxels must form one 4-connected piece with at least one actuator"
    )]
    InvalidDesign,
    /// A bad action (wrong length, NaN or infinite value).
    #[error(transparent)]
    Action(#[from] SimError),
}

/// One of EvoGym's 13 benchmark tasks used by PreCo.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TaskId {
    /// Walker-v0: walk right on flat ground.
    Walker,
    /// BridgeWalker-v0: walk over a soft rope bridge.
    BridgeWalker,
    /// UpStepper-v0: climb stairs.
    UpStepper,
    /// DownStepper-v0: walk down stairs.
    DownStepper,
    /// ObstacleTraverser-v0: cross bumpy ground.
    ObstacleTraverser0,
    /// ObstacleTraverser-v1: cross very bumpy ground.
    ObstacleTraverser1,
    /// Hurdler-v0: jump hurdles.
    Hurdler,
    /// GapJumper-v0: jump gaps between platforms.
    GapJumper,
    /// PlatformJumper-v0: jump between floating platforms.
    PlatformJumper,
    /// Climber-v0: climb a vertical pipe.
    Climber,
    /// Pusher-v0: push a box right.
    Pusher,
    /// Carrier-v0: carry a box right.
    Carrier,
    /// Thrower-v0: throw a box right.
    Thrower,
}

/// What the observation vector is made of.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Layout {
    /// COM velocity, relative positions.
    Walk,
    /// COM velocity, orientation, relative positions.
    Oriented,
    /// COM velocity, orientation, relative positions, floor of the terrain objects.
    Terrain,
    /// Package observation (6), relative positions.
    Package,
}

impl TaskId {
    /// All tasks, in EvoGym's listing order.
    pub const ALL: [TaskId; 13] = [
        TaskId::Walker,
        TaskId::BridgeWalker,
        TaskId::UpStepper,
        TaskId::DownStepper,
        TaskId::ObstacleTraverser0,
        TaskId::ObstacleTraverser1,
        TaskId::Hurdler,
        TaskId::GapJumper,
        TaskId::PlatformJumper,
        TaskId::Climber,
        TaskId::Pusher,
        TaskId::Carrier,
        TaskId::Thrower,
    ];

    /// EvoGym's environment id, e.g. `"Walker-v0"`.
    pub fn name(self) -> &'static str {
        match self {
            TaskId::Walker => "Walker-v0",
            TaskId::BridgeWalker => "BridgeWalker-v0",
            TaskId::UpStepper => "UpStepper-v0",
            TaskId::DownStepper => "DownStepper-v0",
            TaskId::ObstacleTraverser0 => "ObstacleTraverser-v0",
            TaskId::ObstacleTraverser1 => "ObstacleTraverser-v1",
            TaskId::Hurdler => "Hurdler-v0",
            TaskId::GapJumper => "GapJumper-v0",
            TaskId::PlatformJumper => "PlatformJumper-v0",
            TaskId::Climber => "Climber-v0",
            TaskId::Pusher => "Pusher-v0",
            TaskId::Carrier => "Carrier-v0",
            TaskId::Thrower => "Thrower-v0",
        }
    }

    /// The task with EvoGym id `name`.
    pub fn from_name(name: &str) -> Result<TaskId, EnvError> {
        TaskId::ALL
            .into_iter()
            .find(|t| t.name() == name)
            .ok_or_else(|| EnvError::UnknownTask {
                name: name.to_string(),
                valid: TaskId::ALL.map(TaskId::name).join(", "),
            })
    }

    /// Episode length (gymnasium's `max_episode_steps` in EvoGym's registration).
    pub fn max_episode_steps(self) -> usize {
        match self {
            TaskId::UpStepper => 600,
            TaskId::ObstacleTraverser0
            | TaskId::ObstacleTraverser1
            | TaskId::Hurdler
            | TaskId::GapJumper
            | TaskId::PlatformJumper => 1000,
            TaskId::Climber => 400,
            TaskId::Thrower => 300,
            _ => 500,
        }
    }

    /// Length of the task part of the observation ([`TaskEnv::task_observation`]).
    pub fn task_observation_len(self) -> usize {
        match self.layout() {
            Layout::Walk => 2,
            Layout::Oriented => 3,
            Layout::Terrain => 3 + 2 * SIGHT_DIST + 1,
            Layout::Package => 6,
        }
    }

    /// True for the tasks whose observation describes a package (Pusher,
    /// Carrier, Thrower) rather than the terrain.
    pub fn has_package(self) -> bool {
        self.layout() == Layout::Package
    }

    fn layout(self) -> Layout {
        match self {
            TaskId::Walker | TaskId::Climber => Layout::Walk,
            TaskId::BridgeWalker => Layout::Oriented,
            TaskId::Pusher | TaskId::Carrier | TaskId::Thrower => Layout::Package,
            _ => Layout::Terrain,
        }
    }

    /// Objects the floor observation looks at.
    fn terrain_objects(self) -> &'static [&'static str] {
        match self {
            TaskId::GapJumper => &[
                "platform_1",
                "platform_2",
                "platform_3",
                "platform_4",
                "platform_5",
            ],
            TaskId::PlatformJumper => &[
                "platform_1",
                "platform_2",
                "platform_3",
                "platform_4",
                "platform_5",
                "platform_6",
                "platform_7",
            ],
            t if t.layout() == Layout::Terrain => &["ground"],
            _ => &[],
        }
    }
}

/// Floor observation: columns each side of the COM, and how far down it sees (voxels).
const SIGHT_DIST: usize = 5;
const SIGHT_RANGE: f64 = 5.0;

/// What one step returned.
#[derive(Clone, Debug, PartialEq)]
pub struct StepResult {
    /// Observation after the step.
    pub obs: Vec<f64>,
    /// Reward of the step.
    pub reward: f64,
    /// The task ended (goal, failure or an unstable simulation).
    pub terminated: bool,
    /// The episode reached the task's step limit.
    pub truncated: bool,
}

/// Which variant of EvoGym's task rules applies.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TaskRules {
    /// EvoGym's own environments (the default).
    #[default]
    EvoGym,
    /// ModularEvoGym's modular mode (CuCo, PreCo): identical except that
    /// UpStepper-v0's "rotated past 90°" termination and −3 are disabled.
    Modular,
}

/// A task with a robot in it: EvoGym's `gym.make(id, body=…)` with the
/// gymnasium time limit.
#[derive(Clone, Debug)]
pub struct TaskEnv {
    task: TaskId,
    rules: TaskRules,
    sim: Simulator,
    robot: usize,
    package: Option<usize>,
    terrain: Vec<usize>,
    steps: usize,
}

/// Centre of mass as EvoGym's tasks compute it: numpy's mean of
/// `BenchmarkBase.object_pos_at_time` (voxel units and back).
fn task_com(sim: &Simulator, object: usize, t: usize) -> [f64; 2] {
    let (x, y) = sim
        .object_positions(object, t)
        .expect("object and step exist");
    [
        numpy_row_mean(&voxel_round_trip(x)),
        numpy_row_mean(&voxel_round_trip(y)),
    ]
}

fn task_com_velocity(sim: &Simulator, object: usize, t: usize) -> [f64; 2] {
    let (x, y) = sim
        .object_velocities(object, t)
        .expect("object and step exist");
    [
        numpy_row_mean(&voxel_round_trip(x)),
        numpy_row_mean(&voxel_round_trip(y)),
    ]
}

impl TaskEnv {
    /// Places `body` (top row first; `connections` None = full) at the task's
    /// robot position in its built-in world.
    pub fn new(
        task: TaskId,
        body: Body,
        connections: Option<Vec<(usize, usize)>>,
    ) -> Result<TaskEnv, EnvError> {
        if !body.is_robot() {
            return Err(EnvError::NoActuator);
        }
        let mut world = World::builtin(task.name())?;
        let (x, y) = builtin_robot_placement(task.name()).expect("every task has a placement");
        world.add_object("robot", body, connections, x, y)?;
        let sim = Simulator::new(&world)?;
        let robot = sim.object_index("robot").expect("robot was added");
        let package = sim.object_index("package");
        let terrain = task
            .terrain_objects()
            .iter()
            .map(|n| sim.object_index(n).expect("terrain object exists"))
            .collect();
        Ok(TaskEnv {
            task,
            rules: TaskRules::EvoGym,
            sim,
            robot,
            package,
            terrain,
            steps: 0,
        })
    }

    /// The same task under another rule variant.
    pub fn with_rules(mut self, rules: TaskRules) -> TaskEnv {
        self.rules = rules;
        self
    }

    /// Index of the robot object in the simulator.
    pub fn robot(&self) -> usize {
        self.robot
    }

    /// The task part of the observation without the relative positions
    /// (ModularEvoGym's `get_other_obs`): COM velocity, then orientation and
    /// floor, or the package observation, as the task has them.
    pub fn task_observation(&self) -> Vec<f64> {
        let n = 2 * self.sim.model().objects[self.robot].points.len();
        let full = self.observation();
        match self.task.layout() {
            Layout::Walk => full[..2].to_vec(),
            Layout::Oriented => full[..3].to_vec(),
            Layout::Terrain => [&full[..3], &full[3 + n..]].concat(),
            Layout::Package => full[..6].to_vec(),
        }
    }

    /// The task.
    pub fn task(&self) -> TaskId {
        self.task
    }

    /// The simulator (read-only).
    pub fn sim(&self) -> &Simulator {
        &self.sim
    }

    /// Number of actuators = action length.
    pub fn n_actuators(&self) -> usize {
        self.sim.model().objects[self.robot].actuators.len()
    }

    /// Observation length.
    pub fn observation_len(&self) -> usize {
        let n = 2 * self.sim.model().objects[self.robot].points.len();
        match self.task.layout() {
            Layout::Walk => 2 + n,
            Layout::Oriented => 3 + n,
            Layout::Terrain => 3 + n + 2 * SIGHT_DIST + 1,
            Layout::Package => 6 + n,
        }
    }

    /// Back to the initial state (EvoGym's `reset`); returns the observation.
    pub fn reset(&mut self) -> Vec<f64> {
        self.sim.reset();
        self.steps = 0;
        self.observation()
    }

    /// The observation at the current step.
    pub fn observation(&self) -> Vec<f64> {
        let (sim, r, t) = (&self.sim, self.robot, self.sim.time());
        let rel = || {
            sim.relative_position_observation(r, t)
                .expect("robot exists")
        };
        let vel = || sim.com_velocity_observation(r, t).expect("robot exists");
        let ort = || sim.object_orientation(r, t).expect("robot exists");
        let mut obs = Vec::with_capacity(self.observation_len());
        match self.task.layout() {
            Layout::Walk => {
                obs.extend(vel());
                obs.extend(rel());
            }
            Layout::Oriented => {
                obs.extend(vel());
                obs.push(ort());
                obs.extend(rel());
            }
            Layout::Terrain => {
                obs.extend(vel());
                obs.push(ort());
                obs.extend(rel());
                obs.extend(
                    sim.floor_observation(r, &self.terrain, t, SIGHT_DIST, SIGHT_RANGE)
                        .expect("objects exist"),
                );
            }
            Layout::Package => {
                let p = self.package.expect("package tasks have a package");
                let (rc, rv) = (task_com(sim, r, t), task_com_velocity(sim, r, t));
                let (pc, pv) = (task_com(sim, p, t), task_com_velocity(sim, p, t));
                obs.extend([rv[0], rv[1], pc[0] - rc[0], pc[1] - rc[1], pv[0], pv[1]]);
                obs.extend(rel());
            }
        }
        obs
    }

    /// One step: the action (one value per actuator, clipped to [0.6, 1.6];
    /// NaN, infinite or a wrong length is an error and never reaches the
    /// physics), 30 physics substeps, then EvoGym's reward and termination.
    pub fn step(&mut self, action: &[f64]) -> Result<StepResult, EnvError> {
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(SimError::NonFiniteAction { index, value }.into());
        }
        let clipped: Vec<f64> = action.iter().map(|a| a.clamp(0.6, 1.6)).collect();
        let (r, t0) = (self.robot, self.sim.time());
        let r0 = task_com(&self.sim, r, t0);
        let p0 = self.package.map(|p| task_com(&self.sim, p, t0));
        self.sim.set_action(r, &clipped)?;
        let unstable = !self.sim.step().is_stable();
        self.steps += 1;
        let t1 = self.sim.time();
        let r1 = task_com(&self.sim, r, t1);
        let p1 = self.package.map(|p| task_com(&self.sim, p, t1));
        let theta = self.sim.object_orientation(r, t1).expect("robot exists");
        let obs = self.observation();
        let (reward, terminated) = self.reward(r0, r1, p0.zip(p1), theta, unstable);
        Ok(StepResult {
            obs,
            reward,
            terminated,
            truncated: self.steps >= self.task.max_episode_steps(),
        })
    }

    /// EvoGym's reward and termination rules, evaluated in its order.
    fn reward(
        &self,
        r0: [f64; 2],
        r1: [f64; 2],
        package: Option<([f64; 2], [f64; 2])>,
        theta: f64,
        unstable: bool,
    ) -> (f64, bool) {
        let v = VOXEL_SIZE;
        let upright = |lo: f64, hi: f64| theta > lo && theta < hi;
        let mut done = unstable;
        let mut reward = match self.task {
            TaskId::Climber => r1[1] - r0[1],
            TaskId::Pusher | TaskId::Carrier | TaskId::Thrower => {
                let (p0, p1) = package.expect("package tasks have a package");
                match self.task {
                    TaskId::Pusher => {
                        let mut rw = (p1[0] - p0[0]) * 0.75;
                        rw += (r1[0] - r0[0]) * 0.5;
                        rw += (r0[0] - p0[0]).abs() - (r1[0] - p1[0]).abs();
                        if p1[1] < 0.0 {
                            rw += 10.0 * (p1[1] - p0[1]);
                        }
                        rw
                    }
                    TaskId::Carrier => {
                        let mut rw = (p1[0] - p0[0]) * 0.5;
                        rw += (r1[0] - r0[0]) * 0.5;
                        if p1[1] < 3.0 * v {
                            rw += 10.0 * (p1[1] - p0[1]);
                        }
                        rw
                    }
                    _ => {
                        let mut penalty = (r0[0] - r1[0]) * 0.25;
                        if r1[0] < 0.0 {
                            penalty *= -1.0;
                        }
                        p1[0] - p0[0] + penalty
                    }
                }
            }
            _ => r1[0] - r0[0],
        };
        if unstable {
            reward -= 3.0;
        }
        let goal = |reward: &mut f64, done: &mut bool, x: f64, bonus: f64| {
            if r1[0] > x * v {
                *done = true;
                *reward += bonus;
            }
        };
        let fail = |reward: &mut f64, done: &mut bool, cond: bool| {
            if cond {
                *done = true;
                *reward -= 3.0;
            }
        };
        let half_turn = upright(PI / 2.0, 3.0 * PI / 2.0);
        match self.task {
            TaskId::Walker | TaskId::Pusher | TaskId::Carrier => {
                goal(&mut reward, &mut done, 99.0, 1.0)
            }
            TaskId::BridgeWalker => goal(&mut reward, &mut done, 60.0, 1.0),
            TaskId::UpStepper => {
                goal(&mut reward, &mut done, 69.0, 2.0);
                if self.rules == TaskRules::EvoGym {
                    fail(
                        &mut reward,
                        &mut done,
                        upright(PI / 2.0 - PI / 12.0, 3.0 * PI / 2.0 + PI / 12.0),
                    );
                }
            }
            TaskId::DownStepper => {
                goal(&mut reward, &mut done, 74.0, 2.0);
                fail(&mut reward, &mut done, half_turn);
            }
            TaskId::ObstacleTraverser0 => {
                goal(&mut reward, &mut done, 79.0, 2.0);
                fail(&mut reward, &mut done, half_turn);
            }
            TaskId::ObstacleTraverser1 => goal(&mut reward, &mut done, 59.0, 2.0),
            TaskId::Hurdler => fail(&mut reward, &mut done, half_turn),
            TaskId::GapJumper => fail(&mut reward, &mut done, r1[1] < 4.0 * v),
            TaskId::PlatformJumper => {
                fail(&mut reward, &mut done, r1[1] < 4.0 * v);
                fail(&mut reward, &mut done, half_turn);
            }
            TaskId::Climber => {
                if r1[1] > 86.0 * v {
                    done = true;
                    reward += 1.0;
                }
            }
            TaskId::Thrower => {}
        }
        (reward, done)
    }
}
