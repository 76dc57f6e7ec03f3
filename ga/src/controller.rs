//! A GA run's best robot read back from its `policy.safetensors` (written
//! by the run when a robot beats the best so far): its body and the MLP
//! controller that earned its fitness, to run and draw that episode again.

use crate::mlp::{Mlp, PARAM_NAMES};
use crate::ppo::{evaluate_watched, RunningMeanStd};
use crate::GaError;
use preco_envs::{TaskEnv, TaskId};
use preco_policy::store::TensorFile;
use preco_render::caption::episode_caption;
use preco_render::EpisodeGif;
use preco_sim::Body;
use std::path::Path;

/// The file a GA run keeps its best controller in.
pub const POLICY_FILE: &str = "policy.safetensors";
/// Metadata key naming the file's format ([`FORMAT`]).
pub(crate) const FORMAT_KEY: &str = "format/ga_policy";
/// Metadata key of the episode limit the fitness was measured under.
pub(crate) const EPISODE_STEPS_KEY: &str = "episode_steps";

/// The best robot of a GA run.
#[derive(Debug)]
pub struct GaController {
    task: TaskId,
    body: Body,
    net: Mlp,
    obs_rms: RunningMeanStd,
    episode_steps: usize,
    fitness: f64,
}

/// A GA controller's episode drawn as a GIF.
#[derive(Clone, Debug)]
pub struct RenderedGaEpisode {
    /// The episode.
    pub episode: GaEpisode,
    /// The GIF's bytes.
    pub gif: Vec<u8>,
    /// Frames in it.
    pub frames: usize,
}

/// One deterministic episode of a GA controller.
#[derive(Clone, Debug, PartialEq)]
pub struct GaEpisode {
    /// Raw return.
    pub total_return: f64,
    /// Steps.
    pub steps: usize,
}

impl GaController {
    /// Whether `path` is a GA controller file (and not, say, a PreCo
    /// checkpoint); an unreadable file is an error naming it.
    pub fn is_ga_policy(path: &Path) -> Result<bool, GaError> {
        Ok(TensorFile::load(path)?.metadata.contains_key(FORMAT_KEY))
    }

    /// Reads a GA run's controller, checking every tensor's shape against
    /// the network its body and task need.
    pub fn load(path: &Path) -> Result<GaController, GaError> {
        let f = TensorFile::load(path)?;
        let bad = |why: String| GaError::Checkpoint {
            path: path.to_path_buf(),
            why,
        };
        let format = f.meta(FORMAT_KEY, path)?;
        if format != crate::run::FORMAT {
            return Err(bad(format!(
                "metadata `{FORMAT_KEY}` is {format:?}, expected {:?}",
                crate::run::FORMAT
            )));
        }
        let task = TaskId::from_name(f.meta("task", path)?)?;
        let codes: Vec<Vec<i64>> = serde_json::from_str(f.meta("body", path)?)
            .map_err(|e| bad(format!("metadata `body`: {e}")))?;
        let body = Body::from_codes(&codes).map_err(|e| bad(format!("metadata `body`: {e}")))?;
        let fitness: f64 = f
            .meta("fitness", path)?
            .parse()
            .map_err(|e| bad(format!("metadata `fitness`: {e}")))?;
        // Files from before the key was written used the task's own limit
        // unless the run set one; they are read with the task's.
        let episode_steps = match f.metadata.get(EPISODE_STEPS_KEY) {
            None => task.max_episode_steps(),
            Some(v) => match v.parse::<usize>() {
                Ok(n) if n > 0 => n,
                _ => {
                    return Err(bad(format!(
                        "metadata `{EPISODE_STEPS_KEY}` is {v:?}, expected a step count ≥ 1"
                    )))
                }
            },
        };
        let env = TaskEnv::new(task, body.clone(), None)?;
        let (obs_dim, act_dim) = (env.observation_len(), env.n_actuators());
        let hidden = match f.array(PARAM_NAMES[0], path)?.shape.as_slice() {
            [o, h] if *o == obs_dim => *h,
            other => {
                return Err(bad(format!(
                    "tensor `{}` has shape {other:?}; the body on {} needs [{obs_dim}, hidden]",
                    PARAM_NAMES[0],
                    task.name()
                )))
            }
        };
        let mut rng = rand::rngs::mock::StepRng::new(0, 1);
        let net = Mlp::new(obs_dim, act_dim, hidden, &mut rng);
        let params = PARAM_NAMES
            .iter()
            .zip(net.shapes())
            .map(|(name, shape)| Ok(f.f32(name, &shape, path)?.to_vec()))
            .collect::<Result<Vec<_>, GaError>>()?;
        net.set_params(&params)?;
        let obs_rms = RunningMeanStd::read(&f, "obs_rms", obs_dim, path)?;
        Ok(GaController {
            task,
            body,
            net,
            obs_rms,
            episode_steps,
            fitness,
        })
    }

    /// The task it was evolved on.
    pub fn task(&self) -> TaskId {
        self.task
    }

    /// Its body.
    pub fn body(&self) -> &Body {
        &self.body
    }

    /// The fitness the run recorded for it.
    pub fn fitness(&self) -> f64 {
        self.fitness
    }

    /// Its deterministic episode (the one its fitness was measured on),
    /// showing `watch` the environment, the steps taken and the return so
    /// far at the first state and after every step.
    pub fn evaluate_watched(
        &self,
        watch: impl FnMut(&TaskEnv, usize, f64),
    ) -> Result<GaEpisode, GaError> {
        let (total_return, steps) = evaluate_watched(
            &self.net,
            &self.obs_rms,
            self.task,
            &self.body,
            Some(self.episode_steps),
            watch,
        )?;
        Ok(GaEpisode {
            total_return,
            steps,
        })
    }

    /// Its deterministic episode drawn into `gif`, with the same captions as
    /// a PreCo checkpoint's episode (decisions D53).
    pub fn render_episode(&self, mut gif: EpisodeGif) -> Result<RenderedGaEpisode, GaError> {
        let task = self.task.name();
        let episode = self.evaluate_watched(|env, steps, total| {
            gif.watch(env.sim(), env.robot(), &episode_caption(task, steps, total));
        })?;
        let (gif, frames) = gif.finish()?;
        Ok(RenderedGaEpisode {
            episode,
            gif,
            frames,
        })
    }
}
