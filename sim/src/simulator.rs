//! The simulator: a [`Model`], its moving state, the substep pipeline and the
//! per-step snapshots that every query reads (EvoGym's `Sim` + `Environment`).

use crate::bbtree::Aabb;
use crate::model::Model;
use crate::physics::constraints::{self, ConstraintScratch};
use crate::physics::contact::{self, TreeBoxes};
use crate::physics::forces::{self, ForceModel, Incidence};
use crate::physics::integrate::{rk4_step, Rk4Scratch};
use crate::physics::{actuation, DT, SUBSTEPS_PER_STEP};
use crate::state::{PointState, SpringState};
use crate::world::{World, WorldError};
use crate::Material;
use nalgebra::Vector2;
use std::ops::Range;
use std::sync::Arc;
use thiserror::Error;

/// Errors of simulator calls whose arguments come from a user or a peer.
#[derive(Debug, Error, PartialEq)]
pub enum SimError {
    /// No object with that index.
    #[error("no object with index {0}")]
    UnknownObject(usize),
    /// The object has no actuators.
    #[error("object {0:?} is not a robot (it has no actuators)")]
    NotARobot(String),
    /// Wrong number of actuation values.
    #[error("robot {robot:?} has {expected} actuators but the action has {got} values")]
    ActionLength {
        /// The robot.
        robot: String,
        /// Number of actuators.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// A NaN or infinite actuation value.
    #[error("action value {index} is {value}, not a finite number")]
    NonFiniteAction {
        /// Position in the action vector.
        index: usize,
        /// The value.
        value: f64,
    },
    /// No snapshot was saved for that step.
    #[error("no snapshot for step {requested} (the simulation is at step {current})")]
    NoSnapshot {
        /// Step asked for.
        requested: usize,
        /// Current step.
        current: usize,
    },
}

/// Result of one environment step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepOutcome {
    /// All 30 substeps ran; time advanced and a snapshot was saved.
    Stable,
    /// A robot overlapped itself too much after substep `substep` (1-based): the
    /// step was aborted, time did not advance and no snapshot was saved (EvoGym's
    /// semantics; the internal state keeps the substeps already done).
    Unstable {
        /// The substep that raised the flag.
        substep: usize,
    },
}

impl StepOutcome {
    /// True for [`StepOutcome::Stable`].
    pub fn is_stable(self) -> bool {
        self == StepOutcome::Stable
    }
}

/// Positions and velocities of every point at one saved step.
#[derive(Clone, Copy, Debug)]
pub struct SnapshotView<'a> {
    /// Positions x.
    pub x: &'a [f64],
    /// Positions y.
    pub y: &'a [f64],
    /// Velocities x.
    pub vx: &'a [f64],
    /// Velocities y.
    pub vy: &'a [f64],
}

/// A running simulation.
///
/// Cloning a simulator copies its whole state (a full save point).
#[derive(Clone, Debug)]
pub struct Simulator {
    model: Arc<Model>,
    points: PointState,
    springs: SpringState,
    contact_x: Vec<f64>,
    contact_y: Vec<f64>,
    boxes: TreeBoxes,
    rk4: Rk4Scratch,
    constraint: ConstraintScratch,
    goal_count: Vec<u32>,
    /// Points and springs of objects that can move; the rest never change.
    point_ranges: Vec<Range<usize>>,
    edge_ranges: Vec<Range<usize>>,
    /// Axis springs of RIGID voxels of moving objects, in the rigid pass order.
    rigid_sides: Vec<usize>,
    /// Springs incident to each moving point, in summation order.
    incidence: Incidence,
    /// True when the force scratch holds the spring geometry at the current positions.
    geometry_current: bool,
    /// Use AVX2 kernels when the CPU has them.
    wide_kernels: bool,
    /// Every point mass is 1.0 (EvoGym's only value), so F / m is F.
    unit_mass: bool,
    /// Saved steps, `4 * n_points` values each: x, y, vx, vy.
    history: Vec<f64>,
    time: usize,
}

fn merge_ranges(mut v: Vec<Range<usize>>) -> Vec<Range<usize>> {
    v.retain(|r| !r.is_empty());
    let mut out: Vec<Range<usize>> = Vec::new();
    for r in v {
        match out.last_mut() {
            Some(last) if last.end == r.start => last.end = r.end,
            _ => out.push(r),
        }
    }
    out
}

impl Simulator {
    /// Builds the simulation of `world` (robots first, then other objects by name).
    pub fn new(world: &World) -> Result<Simulator, WorldError> {
        Ok(Simulator::from_model(Arc::new(Model::build(world)?)))
    }

    /// Builds a simulator from an already built model (shared between copies).
    ///
    /// # Panics
    /// If the model is inconsistent (a spring or voxel naming a point that does
    /// not exist, or per-point / per-spring arrays of different lengths). Models
    /// from [`Model::build`] always pass; the hot loops rely on this check.
    pub fn from_model(model: Arc<Model>) -> Simulator {
        let n = model.n_points();
        let e = model.n_edges();
        assert!(
            [model.initial_y.len(), model.mass.len(), model.fixed.len()]
                .iter()
                .all(|&l| l == n)
                && [
                    model.spring_b.len(),
                    model.rest_length.len(),
                    model.stiffness.len(),
                    model.on_surface.len()
                ]
                .iter()
                .all(|&l| l == e)
                && model.spring_a.iter().chain(&model.spring_b).all(|&p| p < n)
                && model.objects.iter().flat_map(|o| &o.voxels).all(|v| v
                    .points
                    .iter()
                    .all(|&p| p < n)
                    && v.edges.iter().all(|&s| s < e)),
            "inconsistent simulator model"
        );
        let points = PointState::at_rest(&model.initial_x, &model.initial_y);
        let springs = SpringState {
            rest: model.rest_length.clone(),
            goal: model.rest_length.clone(),
        };
        let moving: Vec<_> = model.objects.iter().filter(|o| o.moves).collect();
        let point_ranges = merge_ranges(moving.iter().map(|o| o.points.clone()).collect());
        let edge_ranges = merge_ranges(moving.iter().map(|o| o.edges.clone()).collect());
        let mut rigid_sides = Vec::new();
        for o in &moving {
            for v in o.voxels.iter().filter(|v| v.material == Material::Rigid) {
                rigid_sides.extend_from_slice(&v.edges);
            }
        }
        let boxes = TreeBoxes::new(&model, &points.x, &points.y);
        let incidence = Incidence::new(&model.spring_a, &model.spring_b, &edge_ranges, n);
        let mut sim = Simulator {
            points,
            springs,
            contact_x: vec![0.0; n],
            contact_y: vec![0.0; n],
            boxes,
            rk4: Rk4Scratch::new(n, e),
            constraint: ConstraintScratch::new(e),
            goal_count: Vec::new(),
            point_ranges,
            edge_ranges,
            rigid_sides,
            incidence,
            geometry_current: false,
            wide_kernels: true,
            unit_mass: model.mass.iter().all(|&m| m == 1.0),
            history: Vec::new(),
            time: 0,
            model,
        };
        sim.save_snapshot();
        sim
    }

    /// Chooses whether steps may use the AVX2 build of the pipeline (the default)
    /// or always the baseline one. Both give identical bits; this exists to test
    /// that and to measure the difference.
    pub fn set_wide_kernels(&mut self, allowed: bool) {
        self.wide_kernels = allowed;
    }

    /// The static model (points, springs, objects, orders).
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// The shared model, for building more simulators of the same world cheaply.
    pub fn shared_model(&self) -> Arc<Model> {
        Arc::clone(&self.model)
    }

    /// Index of the object called `name`, in load order.
    pub fn object_index(&self, name: &str) -> Option<usize> {
        self.model.objects.iter().position(|o| o.name == name)
    }

    /// Current step counter (number of completed environment steps since reset).
    pub fn time(&self) -> usize {
        self.time
    }

    /// Current internal point state (may be mid-step after an unstable step).
    pub fn point_state(&self) -> &PointState {
        &self.points
    }

    /// Sets a robot's actuation targets (one value per actuator, in action order).
    /// Values are used as given; tasks clip them to [0.6, 1.6] first.
    pub fn set_action(&mut self, object: usize, actions: &[f64]) -> Result<(), SimError> {
        let obj = self
            .model
            .objects
            .get(object)
            .ok_or(SimError::UnknownObject(object))?;
        if obj.actuators.is_empty() {
            return Err(SimError::NotARobot(obj.name.clone()));
        }
        if actions.len() != obj.actuators.len() {
            return Err(SimError::ActionLength {
                robot: obj.name.clone(),
                expected: obj.actuators.len(),
                got: actions.len(),
            });
        }
        if let Some((index, &value)) = actions.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(SimError::NonFiniteAction { index, value });
        }
        actuation::set_goals(
            &self.model,
            object,
            actions,
            &mut self.springs,
            &mut self.goal_count,
        );
        Ok(())
    }

    /// How voxel `voxel` (an index into the object's `voxels`) is actuated
    /// now: the mean, over the two edges it drives, of their goal length
    /// over their natural one. That is its last action where it drives its
    /// edges alone, and the mean of the actions sharing an edge otherwise;
    /// 1 is neutral (no action yet), and a task's actions lie in
    /// [0.6, 1.6]. `None` for a voxel that is not an actuator, or an unknown
    /// object or voxel. For drawing: the physics never reads it.
    pub fn actuation_level(&self, object: usize, voxel: usize) -> Option<f64> {
        let vox = self.model.objects.get(object)?.voxels.get(voxel)?;
        if !vox.material.is_actuator() {
            return None;
        }
        let [a, b] = actuation::driven_edges(vox);
        let ratio = |e: usize| self.springs.goal[e] / self.model.rest_length[e];
        Some(0.5 * (ratio(a) + ratio(b)))
    }

    /// One environment step: up to 30 substeps, then a snapshot.
    pub fn step(&mut self) -> StepOutcome {
        #[cfg(target_arch = "x86_64")]
        {
            if self.wide_kernels && std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2 (checked just above).
                return unsafe { self.step_avx2() };
            }
        }
        self.step_impl()
    }

    /// [`Simulator::step`] compiled with AVX2 (see `physics::simd`).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn step_avx2(&mut self) -> StepOutcome {
        self.step_impl()
    }

    #[inline(always)]
    fn step_impl(&mut self) -> StepOutcome {
        for k in 0..SUBSTEPS_PER_STEP {
            if self.substep() {
                return StepOutcome::Unstable { substep: k + 1 };
            }
        }
        self.time += 1;
        self.save_snapshot();
        StepOutcome::Stable
    }

    /// One physics substep (EvoGym `Environment::step`); returns the instability flag.
    #[inline(always)]
    fn substep(&mut self) -> bool {
        let model = &*self.model;
        let unstable = contact::resolve_contacts(
            model,
            &self.points,
            &mut self.boxes,
            &mut self.contact_x,
            &mut self.contact_y,
        );
        // The spring geometry at the substep start serves both the rest-length
        // update and the first RK4 stage.
        let g = &mut self.rk4.forces;
        for r in &self.edge_ranges {
            let r = r.clone();
            if !self.geometry_current {
                forces::spring_vectors(
                    &model.spring_a[r.clone()],
                    &model.spring_b[r.clone()],
                    &self.points.x,
                    &self.points.y,
                    &mut g.wx[r.clone()],
                    &mut g.wy[r.clone()],
                );
            }
            actuation::relax_rest_lengths(!self.geometry_current, g, &mut self.springs, r);
        }
        let fm = ForceModel {
            spring_a: &model.spring_a,
            spring_b: &model.spring_b,
            stiffness: &model.stiffness,
            rest: &self.springs.rest,
            mass: &model.mass,
            unit_mass: self.unit_mass,
            contact_x: &self.contact_x,
            contact_y: &self.contact_y,
            edge_ranges: &self.edge_ranges,
            point_ranges: &self.point_ranges,
            incidence: &self.incidence,
        };
        rk4_step(&fm, &model.fixed, &mut self.points, DT, &mut self.rk4, true);
        let moved = constraints::limit_all_springs(
            model,
            &mut self.points,
            &self.edge_ranges,
            &mut self.constraint,
            &mut self.rk4.forces,
        );
        let lengths = (!moved).then_some(&self.rk4.forces.dist[..]);
        let moved_rigid =
            constraints::limit_rigid_voxels(model, &mut self.points, &self.rigid_sides, lengths);
        // Pass (a) left the geometry of the post-RK4 positions in the scratch; if
        // no pass moved a point it is the geometry the next substep starts from.
        self.geometry_current = !moved && !moved_rigid;
        crate::physics::integrate::update_true_velocity(&mut self.points, &self.point_ranges, DT);
        unstable
    }

    fn save_snapshot(&mut self) {
        let p = &self.points;
        self.history.extend_from_slice(&p.x);
        self.history.extend_from_slice(&p.y);
        self.history.extend_from_slice(&p.vx);
        self.history.extend_from_slice(&p.vy);
    }

    /// The snapshot saved after step `t` (0 = initial state).
    pub fn snapshot(&self, t: usize) -> Result<SnapshotView<'_>, SimError> {
        if t > self.time {
            return Err(SimError::NoSnapshot {
                requested: t,
                current: self.time,
            });
        }
        let n = self.model.n_points();
        let s = &self.history[4 * n * t..4 * n * (t + 1)];
        Ok(SnapshotView {
            x: &s[..n],
            y: &s[n..2 * n],
            vx: &s[2 * n..3 * n],
            vy: &s[3 * n..],
        })
    }

    /// Returns to the snapshot of step `t`: positions and velocities from it, true
    /// velocity = velocity, later snapshots erased (EvoGym `revert`). Actuation
    /// goals are kept, as in EvoGym; the next `set_action` overwrites them.
    pub fn revert(&mut self, t: usize) -> Result<(), SimError> {
        let snap = self.snapshot(t)?;
        let (x, y, vx, vy) = (
            snap.x.to_vec(),
            snap.y.to_vec(),
            snap.vx.to_vec(),
            snap.vy.to_vec(),
        );
        let p = &mut self.points;
        p.x_last.clone_from(&x);
        p.y_last.clone_from(&y);
        p.ux.clone_from(&vx);
        p.uy.clone_from(&vy);
        p.x = x;
        p.y = y;
        p.vx = vx;
        p.vy = vy;
        self.time = t;
        self.geometry_current = false;
        self.history.truncate(4 * self.model.n_points() * (t + 1));
        Ok(())
    }

    /// `revert(0)`: back to the initial state.
    pub fn reset(&mut self) {
        self.revert(0).expect("snapshot 0 always exists");
    }

    fn object(&self, object: usize) -> Result<&crate::model::ObjectModel, SimError> {
        self.model
            .objects
            .get(object)
            .ok_or(SimError::UnknownObject(object))
    }

    /// An object's point positions at step `t` (xs, ys), in point order.
    pub fn object_positions(&self, object: usize, t: usize) -> Result<(&[f64], &[f64]), SimError> {
        let r = self.object(object)?.points.clone();
        let s = self.snapshot(t)?;
        Ok((&s.x[r.clone()], &s.y[r]))
    }

    /// An object's point velocities at step `t` (vxs, vys).
    pub fn object_velocities(&self, object: usize, t: usize) -> Result<(&[f64], &[f64]), SimError> {
        let r = self.object(object)?.points.clone();
        let s = self.snapshot(t)?;
        Ok((&s.vx[r.clone()], &s.vy[r]))
    }

    /// Unweighted mean of an object's point positions at step `t`.
    pub fn object_com(&self, object: usize, t: usize) -> Result<Vector2<f64>, SimError> {
        let (x, y) = self.object_positions(object, t)?;
        Ok(Vector2::new(mean(x), mean(y)))
    }

    /// Mean of an object's point velocities at step `t`.
    pub fn object_com_velocity(&self, object: usize, t: usize) -> Result<Vector2<f64>, SimError> {
        let (x, y) = self.object_velocities(object, t)?;
        Ok(Vector2::new(mean(x), mean(y)))
    }

    /// Point positions relative to the object's centre of mass at step `t`,
    /// all xs then all ys (EvoGym's `get_relative_pos_obs` layout, simulator units).
    pub fn relative_positions(&self, object: usize, t: usize) -> Result<Vec<f64>, SimError> {
        let (x, y) = self.object_positions(object, t)?;
        let c = self.object_com(object, t)?;
        Ok(x.iter()
            .map(|v| v - c.x)
            .chain(y.iter().map(|v| v - c.y))
            .collect())
    }

    /// The centre-of-mass velocity observation of EvoGym's tasks
    /// (`get_vel_com_obs`): computed in voxel units and scaled back, which can
    /// differ from [`Simulator::object_com_velocity`] in the last bits.
    pub fn com_velocity_observation(&self, object: usize, t: usize) -> Result<[f64; 2], SimError> {
        let (x, y) = self.object_velocities(object, t)?;
        Ok(crate::query::com_observation(x, y))
    }

    /// The centre-of-mass position observation of EvoGym's tasks (`get_pos_com_obs`).
    pub fn com_position_observation(&self, object: usize, t: usize) -> Result<[f64; 2], SimError> {
        let (x, y) = self.object_positions(object, t)?;
        Ok(crate::query::com_observation(x, y))
    }

    /// The relative-position observation of EvoGym's tasks
    /// (`get_relative_pos_obs`): every point minus the centre of mass, all xs
    /// then all ys, computed in voxel units and scaled back.
    pub fn relative_position_observation(
        &self,
        object: usize,
        t: usize,
    ) -> Result<Vec<f64>, SimError> {
        let (x, y) = self.object_positions(object, t)?;
        Ok(crate::query::relative_observation(x, y))
    }

    /// Orientation of an object at step `t` relative to step 0, in [0, 2π),
    /// counter-clockwise, exactly as EvoGym computes it
    /// (`Environment::object_orientation_at_time`, including its 0.99999 clamps
    /// and its π = 3.1415926).
    pub fn object_orientation(&self, object: usize, t: usize) -> Result<f64, SimError> {
        let (nx, ny) = self.object_positions(object, t)?;
        let (ox, oy) = self.object_positions(object, 0)?;
        Ok(crate::query::orientation(nx, ny, ox, oy))
    }

    /// The floor (elevation) observation: for `2 D + 1` one-voxel-wide columns centred
    /// on the object's COM, the distance down to the highest point of the `terrain`
    /// objects in that column, clipped to [0, R] voxels, in simulator units
    /// (EvoGym's `get_floor_obs`, with `BenchmarkBase`'s scaling).
    pub fn floor_observation(
        &self,
        object: usize,
        terrain: &[usize],
        t: usize,
        sight_dist: usize,
        sight_range: f64,
    ) -> Result<Vec<f64>, SimError> {
        let (x, y) = self.object_positions(object, t)?;
        let mut tx = Vec::new();
        let mut ty = Vec::new();
        for &o in terrain {
            let (a, b) = self.object_positions(o, t)?;
            tx.extend_from_slice(a);
            ty.extend_from_slice(b);
        }
        Ok(crate::query::floor_observation(
            x,
            y,
            &tx,
            &ty,
            sight_dist,
            sight_range,
        ))
    }

    /// Bounding boxes of every surface voxel of `object` at the start of the last
    /// substep, as (min_x, min_y, max_x, max_y) per tree leaf (for renderers and tests).
    pub fn surface_boxes(&self, object: usize) -> Result<Vec<(f64, f64, f64, f64)>, SimError> {
        let o = self.object(object)?;
        let boxes: &[Aabb] = &self.boxes.per_object[object];
        Ok(o.tree
            .nodes
            .iter()
            .zip(boxes)
            .filter(|(n, _)| matches!(n, crate::bbtree::Node::Leaf(_)))
            .map(|(_, b)| (b.min_x, b.min_y, b.max_x, b.max_y))
            .collect())
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}
