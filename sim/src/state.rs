//! The moving state of a simulation, as flat arrays (structure of arrays).

/// Per-point dynamic state. Index = global point index.
#[derive(Clone, Debug, PartialEq)]
pub struct PointState {
    /// Position x.
    pub x: Vec<f64>,
    /// Position y.
    pub y: Vec<f64>,
    /// Integrator velocity x (the velocity EvoGym stores and reports).
    pub vx: Vec<f64>,
    /// Integrator velocity y.
    pub vy: Vec<f64>,
    /// Position at the end of the previous substep, x.
    pub x_last: Vec<f64>,
    /// Position at the end of the previous substep, y.
    pub y_last: Vec<f64>,
    /// "True" finite-difference velocity of the last substep, x (used by contact).
    pub ux: Vec<f64>,
    /// "True" finite-difference velocity of the last substep, y.
    pub uy: Vec<f64>,
}

impl PointState {
    /// State at rest at the given positions.
    pub fn at_rest(x: &[f64], y: &[f64]) -> PointState {
        let n = x.len();
        PointState {
            x: x.to_vec(),
            y: y.to_vec(),
            vx: vec![0.0; n],
            vy: vec![0.0; n],
            x_last: x.to_vec(),
            y_last: y.to_vec(),
            ux: vec![0.0; n],
            uy: vec![0.0; n],
        }
    }
}

/// Per-spring dynamic state. Index = global spring index.
#[derive(Clone, Debug, PartialEq)]
pub struct SpringState {
    /// Current rest length L, reset every substep toward the goal.
    pub rest: Vec<f64>,
    /// Actuation goal length G (material rest length unless actuated).
    pub goal: Vec<f64>,
}

/// Positions and velocities of every point after one environment step.
#[derive(Clone, Debug, PartialEq)]
pub struct Snapshot {
    /// Positions x.
    pub x: Vec<f64>,
    /// Positions y.
    pub y: Vec<f64>,
    /// Velocities x.
    pub vx: Vec<f64>,
    /// Velocities y.
    pub vy: Vec<f64>,
}
