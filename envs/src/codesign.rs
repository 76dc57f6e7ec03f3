//! The unified design-and-control MDP of PreCo / ModularEvoGym
//! (`shared/docs/modular-codesign.md` §1): an episode is `design_steps` design
//! steps (one material per cell of a W×H grid) followed by control steps (one
//! real value per cell), both through [`CodesignEnv::step`].

use crate::robot::{is_valid_design, largest_actuated_part};
use crate::task::{EnvError, TaskEnv, TaskId, TaskRules};
use preco_sim::{Body, Material, SimError};

/// Order of the per-voxel control tokens.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TokenOrder {
    /// Token k is grid cell k; empty cells are padding (masked). The default:
    /// each actuator is driven by its own voxel's token (docs/decisions.md D9).
    #[default]
    Grid,
    /// ModularEvoGym's order: non-empty cells first, then the empty ones,
    /// while actions are still read by grid index (its token/actuator mismatch).
    Compacted,
}

/// How a design cell's 3×3 neighbourhood is encoded.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DesignEncoding {
    /// PreCo: one-hot of 5 materials per neighbour, 45 values per cell.
    #[default]
    OneHot,
    /// ModularEvoGym / CuCo: the 9 raw material codes.
    Raw,
}

/// Configuration of the MDP.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CodesignConfig {
    /// Design grid width (3 to 7 in practice; any size that fits the task).
    pub width: usize,
    /// Design grid height.
    pub height: usize,
    /// Design steps per episode (PreCo: 1; CuCo: 10).
    pub design_steps: usize,
    /// With several design steps, CuCo's growth gate from a rigid centre seed:
    /// only cells next to a non-empty one take their sampled material.
    pub growth_gate: bool,
    /// Token order of the control observation.
    pub token_order: TokenOrder,
    /// Design observation encoding.
    pub design_encoding: DesignEncoding,
    /// What the last design step does with an invalid body (D44).
    pub invalid_design: InvalidDesign,
    /// Episodes a designed body lives (1, the reference: every episode
    /// designs). With N, the N − 1 episodes after a valid design start in
    /// the control stage with that body, as many steps into the time limit
    /// as its design took, and the episode after them designs again. A
    /// named option (D55).
    pub body_episodes: usize,
}

/// What becomes of a sampled design that breaks EvoGym's validity rule.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InvalidDesign {
    /// The reference: the episode ends with reward 0 (`design_success` false).
    #[default]
    End,
    /// The last design step keeps the body's largest part that holds an
    /// actuator and empties the rest ([`largest_actuated_part`]); the episode
    /// ends only when no part holds one. A named option (D44).
    KeepLargestPart,
}

impl InvalidDesign {
    /// The reference's rule (configs leave it out).
    pub fn is_end(&self) -> bool {
        *self == InvalidDesign::End
    }

    /// The rule's name in configs, job specs and on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            InvalidDesign::End => "end",
            InvalidDesign::KeepLargestPart => "keep-largest-part",
        }
    }
}

impl std::str::FromStr for InvalidDesign {
    type Err = String;
    fn from_str(s: &str) -> Result<InvalidDesign, String> {
        match s {
            "end" => Ok(InvalidDesign::End),
            "keep-largest-part" => Ok(InvalidDesign::KeepLargestPart),
            other => Err(format!(
                "{other:?} is not a rule for invalid designs (end, keep-largest-part)"
            )),
        }
    }
}

/// Width of a control token: 4 corner x, 4 corner y (relative to the COM)
/// and the material code of one voxel.
pub const CONTROL_TOKEN_DIM: usize = 9;

impl CodesignConfig {
    /// Cells of the design grid.
    pub fn n_cells(&self) -> usize {
        self.width * self.height
    }

    /// Width of one cell's design neighbourhood (45 one-hot, 9 raw).
    pub fn design_dim(&self) -> usize {
        match self.design_encoding {
            DesignEncoding::OneHot => 45,
            DesignEncoding::Raw => 9,
        }
    }

    /// Width of one cell's token: design neighbourhood, then control token.
    pub fn token_dim(&self) -> usize {
        self.design_dim() + CONTROL_TOKEN_DIM
    }

    /// Width of the raw control observation of `task` (all control tokens,
    /// then the task vector): what observation statistics cover.
    pub fn control_obs_len(&self, task: TaskId) -> usize {
        self.n_cells() * CONTROL_TOKEN_DIM + task.task_observation_len()
    }
}

impl Default for CodesignConfig {
    fn default() -> Self {
        CodesignConfig {
            width: 5,
            height: 5,
            design_steps: 1,
            growth_gate: false,
            token_order: TokenOrder::Grid,
            design_encoding: DesignEncoding::OneHot,
            invalid_design: InvalidDesign::End,
            body_episodes: 1,
        }
    }
}

/// Where an episode is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Choosing materials; observation flag 0.0.
    Design,
    /// Driving the actuators; observation flag 1.0.
    Control,
}

/// One observation of the MDP (ModularEvoGym's observation dictionary).
#[derive(Clone, Debug, PartialEq)]
pub struct CodesignObs {
    /// Design or control.
    pub stage: Stage,
    /// Per cell (grid order) its 3×3 neighbourhood in the canvas with an empty
    /// border, `N × 45` one-hot or `N × 9` raw.
    pub design: Vec<f32>,
    /// Per token: 4 corner x, 4 corner y (TL, TR, BL, BR, relative to the
    /// robot's COM), material code; `N × 9`. Zero during design.
    pub modular: Vec<f64>,
    /// The task part (COM velocity, orientation, floor or package); zeros of
    /// the same length during design.
    pub other: Vec<f64>,
    /// Per grid cell: 0 at actuators, 1 elsewhere.
    pub act_mask: Vec<u8>,
    /// Per token: 1 for padding (empty cells).
    pub obs_mask: Vec<u8>,
}

/// What one step returned.
#[derive(Clone, Debug, PartialEq)]
pub struct CodesignStep {
    /// Observation after the step.
    pub obs: CodesignObs,
    /// Reward (0 for design steps).
    pub reward: f64,
    /// The episode ended (task rule, or an invalid design).
    pub terminated: bool,
    /// The time limit (design steps included) was reached.
    pub truncated: bool,
    /// False when this design step produced an invalid body.
    pub design_success: bool,
}

/// The buildable material a design action value names (0..=4), if any.
fn material_of(code: f64) -> Option<Material> {
    if code.fract() != 0.0 {
        return None;
    }
    Material::from_code(code as i64).filter(|m| *m != Material::Fixed)
}

/// The MDP for one task.
#[derive(Clone, Debug)]
pub struct CodesignEnv {
    task: TaskId,
    config: CodesignConfig,
    canvas: Body,
    stage: Stage,
    design_done: usize,
    steps: usize,
    env: Option<TaskEnv>,
    /// Control-only mode: this fixed body, no design steps.
    fixed_body: Option<Body>,
    /// Its connections (`None`: full connectivity).
    fixed_connections: Option<Vec<(usize, usize)>>,
    /// The canvas every episode's design starts from, instead of the default
    /// (all empty, or the rigid centre seed with the growth gate): CuCo's
    /// later curriculum stages start from the previous stage's body
    /// (decisions D30).
    initial_design: Option<Body>,
    /// The designed body later episodes keep (D55), with how many episodes
    /// it still has after the current one.
    hold: Option<(Body, usize)>,
    /// The current episode started from `hold` rather than a design.
    episode_held: bool,
}

/// Checks that `body` has the design space's size.
fn fits(config: &CodesignConfig, body: &Body) -> Result<(), EnvError> {
    if (body.width(), body.height()) != (config.width, config.height) {
        return Err(EnvError::RobotDoesNotFit {
            width: body.width(),
            height: body.height(),
            space_width: config.width,
            space_height: config.height,
        });
    }
    Ok(())
}

/// The rigid centre seed of CuCo's NCA (`morphogens[0, c, c] = 1`): all empty
/// but the cell (height / 2, width / 2).
pub fn seed_canvas(width: usize, height: usize) -> Body {
    let mut b = Body::empty(width, height);
    if width > 0 && height > 0 {
        b.set(height / 2, width / 2, Material::Rigid);
    }
    b
}

/// CuCo's curriculum hand-over canvas (`new_design[0][2:stage, 2:stage] =
/// previous body`, decisions D30): the seed canvas of the new `width`×`height`
/// stage with `previous` pasted over its centre. The reference's slice is of
/// the new stage's bordered canvas (its 1-cell empty border is index 0), so
/// border rows 2..stage are interior rows 1..stage−1: for 3×3 → 5×5 the old
/// body fills interior rows and columns 1..=3, centred, replacing the seed
/// voxel. A previous body that does not fit, or is off-centre by an odd
/// difference, is placed at offset ⌊(new − old)/2⌋ and clipped. An empty
/// previous body (nothing to grow from) leaves the plain seed.
pub fn curriculum_canvas(previous: &Body, width: usize, height: usize) -> Body {
    let mut b = seed_canvas(width, height);
    if previous.voxel_count() == 0 {
        return b;
    }
    let off_r = height.saturating_sub(previous.height()) / 2;
    let off_c = width.saturating_sub(previous.width()) / 2;
    for r in 0..previous.height().min(height) {
        for c in 0..previous.width().min(width) {
            b.set(off_r + r, off_c + c, previous.get(r, c));
        }
    }
    b
}

impl CodesignEnv {
    /// Control-only mode (ModularEvoGym's fixed-robot `modular_reset`): every
    /// episode starts in the control stage with `body`, which must have the
    /// design space's size and be a valid design.
    pub fn control_only(
        task: TaskId,
        config: CodesignConfig,
        body: Body,
    ) -> Result<CodesignEnv, EnvError> {
        CodesignEnv::control_only_connected(task, config, body, None)
    }

    /// [`CodesignEnv::control_only`] with the body's voxels joined by
    /// `connections` (flat top-row-first index pairs, `None` for full
    /// connectivity), which must hold it together.
    pub fn control_only_connected(
        task: TaskId,
        config: CodesignConfig,
        body: Body,
        connections: Option<Vec<(usize, usize)>>,
    ) -> Result<CodesignEnv, EnvError> {
        fits(&config, &body)?;
        if !is_valid_design(&body) {
            return Err(EnvError::InvalidDesign);
        }
        let mut e = CodesignEnv {
            task,
            config,
            canvas: body.clone(),
            stage: Stage::Control,
            design_done: 0,
            steps: 0,
            env: None,
            fixed_body: Some(body),
            fixed_connections: connections,
            initial_design: None,
            hold: None,
            episode_held: false,
        };
        e.reset_checked()?;
        Ok(e)
    }

    /// A new episode-ready environment (in the design stage).
    pub fn new(task: TaskId, config: CodesignConfig) -> CodesignEnv {
        let mut e = CodesignEnv {
            task,
            config,
            canvas: Body::empty(config.width, config.height),
            stage: Stage::Design,
            design_done: 0,
            steps: 0,
            env: None,
            fixed_body: None,
            fixed_connections: None,
            initial_design: None,
            hold: None,
            episode_held: false,
        };
        e.reset();
        e
    }

    /// A designing environment whose episodes start from `initial` (a canvas
    /// of the design space's size; checked) instead of the default canvas.
    pub fn with_initial_design(
        task: TaskId,
        config: CodesignConfig,
        initial: Body,
    ) -> Result<CodesignEnv, EnvError> {
        fits(&config, &initial)?;
        let mut e = CodesignEnv::new(task, config);
        e.initial_design = Some(initial);
        e.reset();
        Ok(e)
    }

    /// Design steps taken in the current episode.
    pub fn design_steps_done(&self) -> usize {
        self.design_done
    }

    /// Number of cells N.
    pub fn n_cells(&self) -> usize {
        self.config.width * self.config.height
    }

    /// The task.
    pub fn task(&self) -> TaskId {
        self.task
    }

    /// The current design canvas.
    pub fn design(&self) -> &Body {
        &self.canvas
    }

    /// The task environment of the control stage (its simulator holds the
    /// robot as it moves); `None` while the body is being designed.
    pub fn task_env(&self) -> Option<&TaskEnv> {
        self.env.as_ref()
    }

    /// Back to the design stage with the initial canvas (all empty, or the
    /// rigid centre seed with the growth gate).
    pub fn reset(&mut self) -> CodesignObs {
        self.reset_checked()
            .expect("a body that was placed once can be placed again")
    }

    fn reset_checked(&mut self) -> Result<CodesignObs, EnvError> {
        self.steps = 0;
        if let Some(body) = &self.fixed_body {
            match &mut self.env {
                Some(env) => {
                    env.reset();
                }
                None => {
                    self.env = Some(
                        TaskEnv::new(self.task, body.clone(), self.fixed_connections.clone())?
                            .with_rules(TaskRules::Modular),
                    )
                }
            }
            self.stage = Stage::Control;
            return Ok(self.observation());
        }
        // D55: a held body starts the next episode in the control stage.
        if let Some((body, left)) = self.hold.take() {
            if left > 0 {
                return self.start_held(body, left - 1, true);
            }
        }
        self.episode_held = false;
        self.canvas = match &self.initial_design {
            Some(b) => b.clone(),
            None if self.config.growth_gate => seed_canvas(self.config.width, self.config.height),
            None => Body::empty(self.config.width, self.config.height),
        };
        self.stage = Stage::Design;
        self.design_done = 0;
        self.env = None;
        Ok(self.observation())
    }

    /// The body later episodes keep and the number of episodes it has after
    /// the current one (D55; `None` while no body is held).
    pub fn held_body(&self) -> Option<(&Body, usize)> {
        self.hold.as_ref().map(|(b, left)| (b, *left))
    }

    /// True when the current episode started with a held body instead of a
    /// design (D55).
    pub fn episode_held(&self) -> bool {
        self.episode_held
    }

    /// Starts the current episode again as a held one, with `body` and
    /// `left` episodes after it: how a resumed worker rebuilds a held
    /// episode before it replays its actions (D55). The body must fit the
    /// design space and be valid.
    pub fn resume_held(&mut self, body: Body, left: usize) -> Result<CodesignObs, EnvError> {
        fits(&self.config, &body)?;
        if !is_valid_design(&body) || self.fixed_body.is_some() {
            return Err(EnvError::InvalidDesign);
        }
        self.start_held(body, left, false)
    }

    /// An episode of the held `body` (D55): the control stage from the
    /// body's first state, `design_steps` steps into the time limit so that
    /// it lasts as long as a designed episode's control. `reuse` resets the
    /// task environment of the episode that just ended (the same body).
    fn start_held(
        &mut self,
        body: Body,
        left: usize,
        reuse: bool,
    ) -> Result<CodesignObs, EnvError> {
        match (&mut self.env, reuse) {
            (Some(env), true) => {
                env.reset();
            }
            _ => {
                self.env = Some(
                    TaskEnv::new(self.task, body.clone(), None)?.with_rules(TaskRules::Modular),
                );
            }
        }
        self.steps = self.config.design_steps;
        self.design_done = self.config.design_steps;
        self.canvas = body.clone();
        self.stage = Stage::Control;
        self.hold = Some((body, left));
        self.episode_held = true;
        Ok(self.observation())
    }

    /// Design stage: `action` holds one material code (0..=4) per cell in grid
    /// order. Control stage: one real value per cell; the values at actuator
    /// cells (grid order) plus 1 become the actuation targets, clipped to
    /// [0.6, 1.6].
    pub fn step(&mut self, action: &[f64]) -> Result<CodesignStep, EnvError> {
        let n = self.n_cells();
        if action.len() != n {
            return Err(SimError::ActionLength {
                robot: "design space".into(),
                expected: n,
                got: action.len(),
            }
            .into());
        }
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(SimError::NonFiniteAction { index, value }.into());
        }
        if self.stage == Stage::Design {
            if let Some((index, &value)) = action
                .iter()
                .enumerate()
                .find(|(_, &a)| material_of(a).is_none())
            {
                return Err(EnvError::UnknownMaterial { index, value });
            }
        }
        self.steps += 1;
        let truncated = self.steps >= self.task.max_episode_steps();
        match self.stage {
            Stage::Design => self.design_step(action, truncated),
            Stage::Control => {
                let env = self.env.as_mut().expect("control stage has a task");
                let body = &self.canvas;
                let actuation: Vec<f64> = action
                    .iter()
                    .zip(body.cells())
                    .filter(|(_, m)| m.is_actuator())
                    .map(|(a, _)| a + 1.0)
                    .collect();
                let s = env.step(&actuation)?;
                Ok(CodesignStep {
                    obs: self.observation(),
                    reward: s.reward,
                    terminated: s.terminated,
                    truncated,
                    design_success: true,
                })
            }
        }
    }

    fn design_step(&mut self, action: &[f64], truncated: bool) -> Result<CodesignStep, EnvError> {
        let (w, h) = (self.config.width, self.config.height);
        let mut next = self.canvas.clone();
        for r in 0..h {
            for c in 0..w {
                let code = action[r * w + c];
                let m = material_of(code).expect("checked in step");
                if self.config.growth_gate && !self.has_neighbour(r, c) {
                    continue;
                }
                next.set(r, c, m);
            }
        }
        self.design_done += 1;
        let last = self.design_done == self.config.design_steps;
        if last && self.config.invalid_design == InvalidDesign::KeepLargestPart {
            // D44: the sampled materials stay the action; the body is their
            // largest actuated part (unchanged when already valid).
            if let Some(part) = largest_actuated_part(&next) {
                next = part;
            }
        }
        self.canvas = next;
        if !is_valid_design(&self.canvas) {
            return Ok(CodesignStep {
                obs: self.observation(),
                reward: 0.0,
                terminated: true,
                truncated,
                design_success: false,
            });
        }
        if last {
            let env =
                TaskEnv::new(self.task, self.canvas.clone(), None)?.with_rules(TaskRules::Modular);
            self.env = Some(env);
            self.stage = Stage::Control;
            if self.config.body_episodes > 1 {
                self.hold = Some((self.canvas.clone(), self.config.body_episodes - 1));
            }
        }
        Ok(CodesignStep {
            obs: self.observation(),
            reward: 0.0,
            terminated: false,
            truncated,
            design_success: true,
        })
    }

    /// True if the 3×3 window around (r, c) holds a non-empty cell (CuCo's gate).
    fn has_neighbour(&self, r: usize, c: usize) -> bool {
        let (w, h) = (self.config.width as i64, self.config.height as i64);
        (-1..=1).any(|dr| {
            (-1..=1).any(|dc| {
                let (rr, cc) = (r as i64 + dr, c as i64 + dc);
                rr >= 0
                    && cc >= 0
                    && rr < h
                    && cc < w
                    && self.canvas.get(rr as usize, cc as usize) != Material::Empty
            })
        })
    }

    /// The observation of the current state.
    pub fn observation(&self) -> CodesignObs {
        let (w, h, n) = (self.config.width, self.config.height, self.n_cells());
        let cell = |r: i64, c: i64| -> u8 {
            if r < 0 || c < 0 || r >= h as i64 || c >= w as i64 {
                0
            } else {
                self.canvas.get(r as usize, c as usize).code()
            }
        };
        let per = self.config.design_dim();
        let mut design = vec![0.0f32; n * per];
        for r in 0..h {
            for c in 0..w {
                let base = (r * w + c) * per;
                for (k, (dr, dc)) in (-1..=1)
                    .flat_map(|dr| (-1..=1).map(move |dc| (dr, dc)))
                    .enumerate()
                {
                    let m = cell(r as i64 + dr, c as i64 + dc);
                    match self.config.design_encoding {
                        DesignEncoding::OneHot => design[base + 5 * k + m as usize] = 1.0,
                        DesignEncoding::Raw => design[base + k] = f32::from(m),
                    }
                }
            }
        }
        let act_mask: Vec<u8> = self
            .canvas
            .cells()
            .iter()
            .map(|m| u8::from(!m.is_actuator()))
            .collect();
        let (modular, other, obs_mask) = match (&self.env, self.stage) {
            (Some(env), Stage::Control) => self.control_tokens(env),
            _ => (
                vec![0.0; n * CONTROL_TOKEN_DIM],
                vec![0.0; self.task.task_observation_len()],
                self.canvas
                    .cells()
                    .iter()
                    .map(|m| u8::from(*m == Material::Empty))
                    .collect(),
            ),
        };
        CodesignObs {
            stage: self.stage,
            design,
            modular,
            other,
            act_mask,
            obs_mask,
        }
    }

    fn control_tokens(&self, env: &TaskEnv) -> (Vec<f64>, Vec<f64>, Vec<u8>) {
        let n = self.n_cells();
        let sim = env.sim();
        let robot = env.robot();
        let t = sim.time();
        let (x, y) = sim.object_positions(robot, t).expect("robot exists");
        let com = sim.object_com(robot, t).expect("robot exists");
        let obj = &sim.model().objects[robot];
        let p0 = obj.points.start;
        let mut tokens: Vec<[f64; 9]> = vec![[0.0; 9]; n];
        for v in &obj.voxels {
            // Voxel corners are stored TL, TR, BR, BL; tokens use TL, TR, BL, BR.
            let order = [v.points[0], v.points[1], v.points[3], v.points[2]];
            let tok = &mut tokens[v.grid_index];
            for (k, &p) in order.iter().enumerate() {
                tok[k] = x[p - p0] - com.x;
                tok[4 + k] = y[p - p0] - com.y;
            }
            tok[8] = f64::from(v.material.code());
        }
        let empty: Vec<bool> = self
            .canvas
            .cells()
            .iter()
            .map(|m| *m == Material::Empty)
            .collect();
        let order: Vec<usize> = match self.config.token_order {
            TokenOrder::Grid => (0..n).collect(),
            TokenOrder::Compacted => (0..n)
                .filter(|&i| !empty[i])
                .chain((0..n).filter(|&i| empty[i]))
                .collect(),
        };
        let modular = order.iter().flat_map(|&i| tokens[i]).collect();
        let obs_mask = order.iter().map(|&i| u8::from(empty[i])).collect();
        (modular, env.task_observation(), obs_mask)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body_action(rows: &[[u8; 5]; 5]) -> Vec<f64> {
        rows.iter().flatten().map(|&m| f64::from(m)).collect()
    }

    #[test]
    fn one_design_step_then_control() {
        let mut env = CodesignEnv::new(TaskId::Walker, CodesignConfig::default());
        let obs = env.reset();
        assert_eq!(obs.stage, Stage::Design);
        assert_eq!(obs.design.len(), 25 * 45);
        assert_eq!(obs.other, vec![0.0; 2]);
        // An empty canvas: every neighbour is material 0.
        assert!(obs
            .design
            .chunks(5)
            .all(|oh| oh == [1.0, 0.0, 0.0, 0.0, 0.0]));
        let a = body_action(&[
            [0, 0, 0, 0, 0],
            [2, 3, 3, 3, 1],
            [1, 3, 3, 3, 1],
            [3, 1, 0, 1, 3],
            [3, 0, 0, 0, 3],
        ]);
        let s = env.step(&a).unwrap();
        assert!(s.design_success && !s.terminated && s.reward == 0.0);
        assert_eq!(s.obs.stage, Stage::Control);
        assert_eq!(s.obs.act_mask.iter().filter(|&&m| m == 0).count(), 10);
        assert_eq!(s.obs.other.len(), 2);
        // Grid order: empty cells are padding tokens of zeros.
        assert_eq!(s.obs.obs_mask[0], 1);
        assert!(s.obs.modular[..9].iter().all(|&v| v == 0.0));
        assert_eq!(s.obs.modular[5 * 9 + 8], 2.0);
        let mut steps = 1;
        loop {
            let s = env.step(&[0.2; 25]).unwrap();
            steps += 1;
            if s.terminated || s.truncated {
                assert!(s.truncated, "flat walking for 499 steps does not end early");
                break;
            }
        }
        // The time limit counts the design step.
        assert_eq!(steps, TaskId::Walker.max_episode_steps());
    }

    #[test]
    fn a_repairing_design_step_controls_the_largest_actuated_part_and_ends_only_without_one() {
        let config = CodesignConfig {
            invalid_design: InvalidDesign::KeepLargestPart,
            ..CodesignConfig::default()
        };
        let mut env = CodesignEnv::new(TaskId::Walker, config);
        // Two parts: a 3-voxel actuated row and a lone actuator in a corner.
        let mut split = [[0u8; 5]; 5];
        split[0] = [3, 3, 1, 0, 0];
        split[4][4] = 4;
        let s = env.step(&body_action(&split)).unwrap();
        assert!(s.design_success && !s.terminated && s.obs.stage == Stage::Control);
        let mut kept = [[0u8; 5]; 5];
        kept[0] = [3, 3, 1, 0, 0];
        let want: Vec<Vec<i64>> = kept
            .iter()
            .map(|r| r.iter().map(|&m| m as i64).collect())
            .collect();
        assert_eq!(env.design().to_codes(), want);
        // Control runs on the kept part: three tokens are voxels.
        assert_eq!(s.obs.obs_mask.iter().filter(|&&m| m == 0).count(), 3);
        // No actuated part: the episode ends as the reference's would.
        env.reset();
        let passive = [[1u8; 5]; 5];
        let s = env.step(&body_action(&passive)).unwrap();
        assert!(s.terminated && !s.design_success && s.reward == 0.0);
    }

    /// Runs `env`'s episode to its end with a fixed actuation; returns the
    /// control steps taken and the raw return.
    fn run_out(env: &mut CodesignEnv) -> (usize, f64) {
        let (mut steps, mut total) = (0, 0.0);
        loop {
            let s = env.step(&[0.3; 25]).unwrap();
            steps += 1;
            total += s.reward;
            if s.terminated || s.truncated {
                return (steps, total);
            }
        }
    }

    #[test]
    fn a_held_body_starts_its_next_episodes_in_control_for_as_long_as_a_designed_one() {
        let config = CodesignConfig {
            body_episodes: 3,
            ..CodesignConfig::default()
        };
        let mut env = CodesignEnv::new(TaskId::Walker, config);
        let rows = [
            [0, 0, 0, 0, 0],
            [3, 3, 3, 3, 3],
            [3, 1, 1, 1, 3],
            [4, 0, 0, 0, 4],
            [4, 0, 0, 0, 4],
        ];
        let s = env.step(&body_action(&rows)).unwrap();
        assert!(s.design_success && s.obs.stage == Stage::Control);
        assert!(!env.episode_held());
        assert_eq!(env.held_body().map(|(_, left)| left), Some(2));
        let (designed_steps, designed_return) = run_out(&mut env);
        let body = env.design().clone();
        for left in [1, 0] {
            // The batch's auto-reset: the body stays and control starts at once.
            let obs = env.reset();
            assert_eq!(obs.stage, Stage::Control);
            assert!(env.episode_held());
            assert_eq!(env.design(), &body);
            assert_eq!(env.held_body().map(|(_, l)| l), Some(left));
            // Same control steps, and the same deterministic episode.
            assert_eq!(run_out(&mut env), (designed_steps, designed_return));
        }
        // The body has lived its three episodes: the next one designs.
        assert_eq!(env.reset().stage, Stage::Design);
        assert!(!env.episode_held() && env.held_body().is_none());
    }

    #[test]
    fn a_resumed_held_episode_is_the_episode_it_was_and_bad_bodies_are_refused() {
        let config = CodesignConfig {
            body_episodes: 2,
            ..CodesignConfig::default()
        };
        let mut env = CodesignEnv::new(TaskId::Walker, config);
        let mut rows = [[0u8; 5]; 5];
        rows[4] = [3, 3, 4, 3, 3];
        env.step(&body_action(&rows)).unwrap();
        run_out(&mut env);
        env.reset();
        let body = env.design().clone();
        let mut resumed = CodesignEnv::new(TaskId::Walker, config);
        let obs = resumed.resume_held(body.clone(), 0).unwrap();
        assert_eq!(obs, env.observation());
        assert!(resumed.episode_held());
        assert_eq!(run_out(&mut resumed), run_out(&mut env));
        // An invalid body, or one of another size, is refused.
        let passive = Body::from_codes(&vec![vec![1; 5]; 5]).unwrap();
        assert!(resumed.resume_held(passive, 0).is_err());
        let small = Body::from_codes(&vec![vec![3; 3]; 3]).unwrap();
        assert!(resumed.resume_held(small, 0).is_err());
    }

    #[test]
    fn an_invalid_design_is_not_held() {
        let config = CodesignConfig {
            body_episodes: 4,
            ..CodesignConfig::default()
        };
        let mut env = CodesignEnv::new(TaskId::Walker, config);
        let s = env.step(&body_action(&[[1u8; 5]; 5])).unwrap();
        assert!(s.terminated && !s.design_success);
        assert!(env.held_body().is_none());
        assert_eq!(env.reset().stage, Stage::Design);
    }

    #[test]
    fn invalid_design_terminates_with_zero_reward() {
        let mut env = CodesignEnv::new(TaskId::Walker, CodesignConfig::default());
        let passive = [[1u8; 5]; 5];
        let s = env.step(&body_action(&passive)).unwrap();
        assert!(s.terminated && !s.design_success && s.reward == 0.0);
        let mut split = [[0u8; 5]; 5];
        split[0][0] = 3;
        split[4][4] = 3;
        env.reset();
        assert!(!env.step(&body_action(&split)).unwrap().design_success);
        env.reset();
        assert!(
            matches!(
                env.step(&[7.0; 25]),
                Err(EnvError::UnknownMaterial { index: 0, .. })
            ),
            "material 7 does not exist"
        );
        assert!(env.step(&[1.0; 3]).is_err());
        assert!(env.step(&[f64::NAN; 25]).is_err());
    }

    #[test]
    fn compacted_order_puts_voxels_first() {
        let config = CodesignConfig {
            token_order: TokenOrder::Compacted,
            ..CodesignConfig::default()
        };
        let mut env = CodesignEnv::new(TaskId::Walker, config);
        let a = body_action(&[
            [0, 0, 0, 0, 0],
            [2, 3, 3, 3, 1],
            [1, 3, 3, 3, 1],
            [3, 1, 0, 1, 3],
            [3, 0, 0, 0, 3],
        ]);
        let s = env.step(&a).unwrap();
        let non_empty = 16;
        assert!(s.obs.obs_mask[..non_empty].iter().all(|&m| m == 0));
        assert!(s.obs.obs_mask[non_empty..].iter().all(|&m| m == 1));
        assert_eq!(
            s.obs.modular[8], 2.0,
            "first token is the first non-empty cell (soft)"
        );
    }

    #[test]
    fn growth_gate_grows_one_ring_per_step() {
        let config = CodesignConfig {
            design_steps: 2,
            growth_gate: true,
            width: 5,
            height: 5,
            ..CodesignConfig::default()
        };
        let mut env = CodesignEnv::new(TaskId::Walker, config);
        let s = env.step(&[3.0; 25]).unwrap();
        assert!(s.design_success);
        assert_eq!(
            env.design().voxel_count(),
            9,
            "only the centre's 3x3 window grows"
        );
        let s = env.step(&[3.0; 25]).unwrap();
        assert_eq!(env.design().voxel_count(), 25);
        assert_eq!(s.obs.stage, Stage::Control);
    }

    #[test]
    fn control_only_mode_checks_the_robot() {
        let body = Body::from_codes(&[vec![3, 3, 3], vec![3, 1, 3], vec![3, 0, 3]]).unwrap();
        let small = CodesignConfig {
            width: 3,
            height: 3,
            ..CodesignConfig::default()
        };
        let mut env = CodesignEnv::control_only(TaskId::Walker, small, body.clone()).unwrap();
        let obs = env.reset();
        assert_eq!(obs.stage, Stage::Control);
        let s = env.step(&[0.1; 9]).unwrap();
        assert!(s.reward != 0.0);
        let e =
            CodesignEnv::control_only(TaskId::Walker, CodesignConfig::default(), body).unwrap_err();
        assert!(
            matches!(
                e,
                EnvError::RobotDoesNotFit {
                    width: 3,
                    height: 3,
                    space_width: 5,
                    space_height: 5
                }
            ),
            "{e}"
        );
        let passive = Body::from_codes(&[vec![1, 1, 1], vec![1, 1, 1], vec![1, 1, 1]]).unwrap();
        assert!(matches!(
            CodesignEnv::control_only(TaskId::Walker, small, passive),
            Err(EnvError::InvalidDesign)
        ));
    }

    #[test]
    fn control_only_mode_uses_the_robots_connections() {
        let body = Body::from_codes(&[vec![3, 3, 3], vec![3, 1, 3], vec![3, 0, 3]]).unwrap();
        let small = CodesignConfig {
            width: 3,
            height: 3,
            ..CodesignConfig::default()
        };
        let full = body.full_connectivity();
        // Cut the top row's first link: still one piece, a different robot.
        let cut: Vec<(usize, usize)> = full.iter().copied().filter(|&p| p != (0, 1)).collect();
        let run = |connections: Option<Vec<(usize, usize)>>| {
            let mut env = CodesignEnv::control_only_connected(
                TaskId::Walker,
                small,
                body.clone(),
                connections,
            )
            .unwrap();
            env.reset();
            (0..20)
                .map(|t| env.step(&[0.6 + 0.05 * f64::from(t % 20); 9]).unwrap().obs)
                .last()
                .unwrap()
        };
        assert_eq!(run(None), run(Some(full)), "explicit full connectivity");
        assert_ne!(run(None), run(Some(cut)), "a cut link changes the robot");
        let e = CodesignEnv::control_only_connected(TaskId::Walker, small, body, Some(vec![]))
            .unwrap_err();
        assert!(matches!(e, EnvError::World(_)), "{e}");
    }

    #[test]
    fn design_sizes_from_3_to_7() {
        for size in 3..=7 {
            let config = CodesignConfig {
                width: size,
                height: size,
                ..CodesignConfig::default()
            };
            let mut env = CodesignEnv::new(TaskId::Walker, config);
            let s = env.step(&vec![3.0; size * size]).unwrap();
            assert!(s.design_success);
            assert_eq!(s.obs.modular.len(), size * size * 9);
        }
    }

    fn cuco(size: usize) -> CodesignConfig {
        CodesignConfig {
            width: size,
            height: size,
            design_steps: 10,
            growth_gate: true,
            design_encoding: DesignEncoding::Raw,
            ..CodesignConfig::default()
        }
    }

    #[test]
    fn a_cuco_design_episode_takes_ten_gated_design_steps() {
        let mut env = CodesignEnv::new(TaskId::Walker, cuco(5));
        let obs = env.reset();
        // The rigid centre seed; raw codes, the centre's own window position 4.
        assert_eq!(env.design().voxel_count(), 1);
        assert_eq!(obs.design.len(), 25 * 9);
        assert_eq!(obs.design[12 * 9 + 4], 1.0);
        // Step 1: only the centre's 3×3 window takes the sampled material.
        let s = env.step(&[3.0; 25]).unwrap();
        assert!(s.design_success && s.obs.stage == Stage::Design);
        assert_eq!(env.design().voxel_count(), 9);
        assert_eq!(env.design().get(0, 0), Material::Empty, "gated off");
        // Steps 2..=9 stay in the design stage; the body fills the grid.
        for step in 2..10 {
            let s = env.step(&[4.0; 25]).unwrap();
            assert_eq!(s.obs.stage, Stage::Design, "design step {step}");
            assert_eq!(env.design_steps_done(), step);
        }
        assert_eq!(env.design().voxel_count(), 25);
        let s = env.step(&[3.0; 25]).unwrap();
        assert_eq!(
            s.obs.stage,
            Stage::Control,
            "the 10th design step builds the robot"
        );
        assert_eq!(env.design_steps_done(), 10);
        assert!(s.obs.act_mask.iter().all(|&m| m == 0));
    }

    #[test]
    fn an_invalid_intermediate_cuco_design_ends_the_episode() {
        let mut env = CodesignEnv::new(TaskId::Walker, cuco(5));
        // From the rigid seed, a first step without an actuator is invalid.
        let s = env.step(&[2.0; 25]).unwrap();
        assert!(s.terminated && !s.design_success);
    }

    #[test]
    fn the_curriculum_canvas_pastes_the_old_body_into_the_centre() {
        let small = Body::from_codes(&[vec![3, 3, 0], vec![4, 1, 4], vec![2, 0, 3]]).unwrap();
        let c = curriculum_canvas(&small, 5, 5);
        assert_eq!(
            c.to_codes(),
            vec![
                vec![0, 0, 0, 0, 0],
                vec![0, 3, 3, 0, 0],
                vec![0, 4, 1, 4, 0],
                vec![0, 2, 0, 3, 0],
                vec![0, 0, 0, 0, 0],
            ]
        );
        // An empty previous body leaves the centre seed.
        assert_eq!(
            curriculum_canvas(&Body::empty(3, 3), 5, 5),
            seed_canvas(5, 5)
        );
        let mut env = CodesignEnv::with_initial_design(TaskId::Walker, cuco(5), c.clone()).unwrap();
        env.reset();
        assert_eq!(env.design(), &c);
        // The gate opens around the pasted body: every cell but the corner
        // (0, 4), whose window holds no voxel, takes its material.
        env.step(&[3.0; 25]).unwrap();
        assert_eq!(env.design().voxel_count(), 24);
        assert_eq!(env.design().get(0, 4), Material::Empty);
        assert!(CodesignEnv::with_initial_design(TaskId::Walker, cuco(5), small).is_err());
    }
}
