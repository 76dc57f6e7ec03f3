//! The transformer actor-critic: parameters, initialisation, forward pass.
//!
//! Modules are plain descriptors holding indices into one ordered parameter
//! list, so the same forward code runs on trainable variables (PPO update) or
//! on detached copies (rollouts), and the optimiser and checkpoints see one
//! flat, named list.

use crate::config::{
    PolicyConfig, Variant, MODULAR_DIM, NCA_HIDDEN, N_MATERIALS, OTHER_ENCODER_HIDDEN,
    RAW_DESIGN_DIM,
};
use crate::decoder_head::{decoder_heads, HeadActivation, HeadRows};
use crate::encoder_layer;
use crate::input::PolicyInput;
use crate::kernels;
use crate::PolicyError;
use candle_core::{DType, Device, Tensor, Var};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// LayerNorm epsilon (PyTorch's default).
const LN_EPS: f64 = 1e-5;

/// The learned log standard deviation's parameter (one per position).
const LOG_STD: &str = "control_log_std";

#[derive(Clone, Copy, Debug)]
struct Linear {
    w: usize,
    b: usize,
}

#[derive(Clone, Copy, Debug)]
struct Norm {
    g: usize,
    b: usize,
}

#[derive(Clone, Debug)]
struct EncoderLayer {
    ln1: Norm,
    in_proj: Linear,
    out_proj: Linear,
    ln2: Norm,
    ff1: Linear,
    ff2: Linear,
}

#[derive(Clone, Debug)]
struct Encoder {
    input: Linear,
    position: usize,
    layers: Vec<EncoderLayer>,
}

#[derive(Clone, Copy, Debug)]
struct Head {
    hidden: Linear,
    out: Linear,
}

/// CuCo's NCA designer (`MorphFCNet`): `Linear(9→64) → tanh → Linear(64→64)
/// → tanh → Linear(64→5)` on each cell's raw window.
#[derive(Clone, Copy, Debug)]
struct Nca {
    l1: Linear,
    l2: Linear,
    l3: Linear,
}

/// ModularEvoGym's `use_other_obs_encoder`: `Linear(k→32) → ReLU →
/// Linear(32→k) → ReLU` on the task vector (decisions D49).
#[derive(Clone, Copy, Debug)]
struct TaskEncoder {
    l1: Linear,
    l2: Linear,
}

/// What chooses the materials.
#[derive(Clone, Copy, Debug)]
enum Designer {
    /// A decoder head on a transformer encoder (PreCo, PreCo-Sep).
    Head(Head),
    /// CuCo's NCA.
    Nca(Nca),
}

#[derive(Clone, Debug)]
struct Layout {
    /// Shared encoder (PreCo), the design encoder (PreCo-Sep) or the control
    /// encoder (CuCo).
    actor: Encoder,
    /// PreCo-Sep only: the control encoder.
    control: Option<Encoder>,
    design: Designer,
    control_head: Head,
    critic: Encoder,
    value_head: Head,
    /// The task encoders of the actor's and the critic's decoders
    /// (`other_encoder`).
    task_encoders: Option<(TaskEncoder, TaskEncoder)>,
    /// The learned per-position log standard deviation
    /// (`learned_action_std`).
    log_std: Option<usize>,
}

impl Layout {
    fn actor_task_encoder(&self) -> Option<TaskEncoder> {
        self.task_encoders.map(|(a, _)| a)
    }

    fn critic_task_encoder(&self) -> Option<TaskEncoder> {
        self.task_encoders.map(|(_, c)| c)
    }
}

/// One named parameter's initial values.
struct InitParam {
    name: String,
    shape: Vec<usize>,
    values: Vec<f32>,
}

/// Builds parameters in a fixed order from one seeded generator, following
/// PyTorch's default initialisers where ModularEvoGym relies on them.
struct Initializer {
    rng: StdRng,
    params: Vec<InitParam>,
}

impl Initializer {
    fn push(&mut self, name: String, shape: Vec<usize>, values: Vec<f32>) -> usize {
        self.params.push(InitParam {
            name,
            shape,
            values,
        });
        self.params.len() - 1
    }

    fn uniform(&mut self, name: String, shape: Vec<usize>, bound: f64) -> usize {
        let n = shape.iter().product();
        let values = (0..n)
            .map(|_| self.rng.gen_range(-bound..=bound) as f32)
            .collect();
        self.push(name, shape, values)
    }

    fn constant(&mut self, name: String, shape: Vec<usize>, value: f32) -> usize {
        let n = shape.iter().product();
        self.push(name, shape, vec![value; n])
    }

    fn normal(&mut self, name: String, shape: Vec<usize>) -> usize {
        let n = shape.iter().product();
        let values = (0..n)
            .map(|_| crate::dist::standard_normal(&mut self.rng) as f32)
            .collect();
        self.push(name, shape, values)
    }

    /// `nn.Linear` default: weight and bias U(±1/√fan_in); `weight_bound`
    /// overrides the weight's bound and `bias` sets a constant bias.
    fn linear(
        &mut self,
        name: &str,
        fan_in: usize,
        fan_out: usize,
        weight_bound: Option<f64>,
        bias: Option<f32>,
    ) -> Linear {
        let default = 1.0 / (fan_in as f64).sqrt();
        let w = self.uniform(
            format!("{name}.weight"),
            vec![fan_out, fan_in],
            weight_bound.unwrap_or(default),
        );
        let b = match bias {
            Some(v) => self.constant(format!("{name}.bias"), vec![fan_out], v),
            None => self.uniform(format!("{name}.bias"), vec![fan_out], default),
        };
        Linear { w, b }
    }

    fn norm(&mut self, name: &str, d: usize) -> Norm {
        Norm {
            g: self.constant(format!("{name}.weight"), vec![d], 1.0),
            b: self.constant(format!("{name}.bias"), vec![d], 0.0),
        }
    }

    /// One pre-LN encoder layer: `nn.MultiheadAttention` (xavier-uniform
    /// packed input projection, zero biases) and the feed-forward block.
    fn layer(&mut self, name: &str, d: usize, ff: usize) -> EncoderLayer {
        let ln1 = self.norm(&format!("{name}.norm1"), d);
        let xavier = (6.0 / (d + 3 * d) as f64).sqrt();
        let in_proj = Linear {
            w: self.uniform(
                format!("{name}.attn.in_proj.weight"),
                vec![3 * d, d],
                xavier,
            ),
            b: self.constant(format!("{name}.attn.in_proj.bias"), vec![3 * d], 0.0),
        };
        let out_proj = self.linear(&format!("{name}.attn.out_proj"), d, d, None, Some(0.0));
        let ln2 = self.norm(&format!("{name}.norm2"), d);
        let ff1 = self.linear(&format!("{name}.ff1"), d, ff, None, None);
        let ff2 = self.linear(&format!("{name}.ff2"), ff, d, None, None);
        EncoderLayer {
            ln1,
            in_proj,
            out_proj,
            ln2,
            ff1,
            ff2,
        }
    }

    /// Copies the values of `src`'s parameters under a new prefix (the
    /// reference deep-copies one initialised layer L times).
    fn copy_layer(&mut self, src: &EncoderLayer, from: &str, to: &str) -> EncoderLayer {
        let mut copy = |i: usize| {
            let p = &self.params[i];
            let (name, shape, values) = (
                p.name.replacen(from, to, 1),
                p.shape.clone(),
                p.values.clone(),
            );
            self.push(name, shape, values)
        };
        EncoderLayer {
            ln1: Norm {
                g: copy(src.ln1.g),
                b: copy(src.ln1.b),
            },
            in_proj: Linear {
                w: copy(src.in_proj.w),
                b: copy(src.in_proj.b),
            },
            out_proj: Linear {
                w: copy(src.out_proj.w),
                b: copy(src.out_proj.b),
            },
            ln2: Norm {
                g: copy(src.ln2.g),
                b: copy(src.ln2.b),
            },
            ff1: Linear {
                w: copy(src.ff1.w),
                b: copy(src.ff1.b),
            },
            ff2: Linear {
                w: copy(src.ff2.w),
                b: copy(src.ff2.b),
            },
        }
    }

    fn encoder(&mut self, name: &str, c: &PolicyConfig) -> Encoder {
        let input = self.linear(
            &format!("{name}.embed"),
            c.encoder_token_dim(),
            c.d_model,
            Some(0.1),
            None,
        );
        let position = self.normal(format!("{name}.position"), vec![c.n_cells, c.d_model]);
        let first = self.layer(&format!("{name}.layer0"), c.d_model, c.d_ff);
        let mut layers = vec![first.clone()];
        for l in 1..c.layers {
            let copy = self.copy_layer(
                &first,
                &format!("{name}.layer0"),
                &format!("{name}.layer{l}"),
            );
            layers.push(copy);
        }
        Encoder {
            input,
            position,
            layers,
        }
    }

    /// Decoder `Linear(d+k+F → h) → act → Linear(h → out)`, the last layer
    /// U(±0.1) with zero bias.
    fn head(&mut self, name: &str, c: &PolicyConfig, out: usize) -> Head {
        let fan_in = c.d_model + c.other_dim + c.encoder_token_dim();
        Head {
            hidden: self.linear(
                &format!("{name}.hidden"),
                fan_in,
                c.decoder_hidden,
                None,
                None,
            ),
            out: self.linear(
                &format!("{name}.out"),
                c.decoder_hidden,
                out,
                Some(0.1),
                Some(0.0),
            ),
        }
    }
}

impl Initializer {
    /// The task encoder, PyTorch's default `nn.Linear` initialisation.
    fn task_encoder(&mut self, name: &str, k: usize) -> TaskEncoder {
        TaskEncoder {
            l1: self.linear(&format!("{name}.l1"), k, OTHER_ENCODER_HIDDEN, None, None),
            l2: self.linear(&format!("{name}.l2"), OTHER_ENCODER_HIDDEN, k, None, None),
        }
    }

    /// CuCo's `MorphFCNet`, PyTorch's default `nn.Linear` initialisation.
    fn nca(&mut self, name: &str) -> Nca {
        Nca {
            l1: self.linear(
                &format!("{name}.l1"),
                RAW_DESIGN_DIM,
                NCA_HIDDEN,
                None,
                None,
            ),
            l2: self.linear(&format!("{name}.l2"), NCA_HIDDEN, NCA_HIDDEN, None, None),
            l3: self.linear(&format!("{name}.l3"), NCA_HIDDEN, N_MATERIALS, None, None),
        }
    }
}

/// What one forward pass produced, rows in [`PolicyInput`] order.
#[derive(Debug)]
pub struct PolicyOutput {
    /// Design logits `[n_design, N, 5]`.
    pub design_logits: Tensor,
    /// Control means `[n_control, N]`, in [−1, 1].
    pub control_mean: Tensor,
    /// State values `[B]` (masked mean of the per-cell values).
    pub values: Tensor,
    /// The learned log standard deviation `[N]` (`learned_action_std`);
    /// `None`: the config's constant `action_std`.
    pub control_log_std: Option<Tensor>,
}

/// The actor-critic network with its parameters.
#[derive(Debug)]
pub struct Policy {
    config: PolicyConfig,
    layout: Layout,
    names: Vec<String>,
    vars: Vec<Var>,
    device: Device,
}

impl Policy {
    /// A freshly initialised policy; the same seed gives the same weights.
    pub fn new(config: PolicyConfig, seed: u64, device: &Device) -> Result<Policy, PolicyError> {
        config.validate()?;
        let mut init = Initializer {
            rng: StdRng::seed_from_u64(seed),
            params: Vec::new(),
        };
        let actor = init.encoder(
            match config.variant {
                Variant::Shared => "actor",
                Variant::Separate => "design",
                Variant::Cuco => "control",
            },
            &config,
        );
        let control = match config.variant {
            Variant::Shared | Variant::Cuco => None,
            Variant::Separate => Some(init.encoder("control", &config)),
        };
        let design = match config.variant {
            Variant::Shared | Variant::Separate => {
                Designer::Head(init.head("design_head", &config, N_MATERIALS))
            }
            Variant::Cuco => Designer::Nca(init.nca("nca")),
        };
        let control_head = init.head("control_head", &config, 1);
        let critic = init.encoder("critic", &config);
        let value_head = init.head("value_head", &config, 1);
        // Drawn after every other parameter, so a network without them keeps
        // its initial values (D49).
        let task_encoders = config.other_encoder.then(|| {
            (
                init.task_encoder("actor_task_encoder", config.other_dim),
                init.task_encoder("critic_task_encoder", config.other_dim),
            )
        });
        let log_std = config
            .learned_action_std
            .then(|| init.constant(LOG_STD.into(), vec![config.n_cells], 0.0));
        let layout = Layout {
            actor,
            control,
            design,
            control_head,
            critic,
            value_head,
            task_encoders,
            log_std,
        };
        let mut names = Vec::with_capacity(init.params.len());
        let mut vars = Vec::with_capacity(init.params.len());
        for p in init.params {
            let t = Tensor::from_vec(p.values, p.shape, device)?;
            vars.push(Var::from_tensor(&t)?);
            names.push(p.name);
        }
        Ok(Policy {
            config,
            layout,
            names,
            vars,
            device: device.clone(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    /// The device the parameters live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Parameter names, in the fixed order of [`Policy::vars`].
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// The trainable parameters.
    pub fn vars(&self) -> &[Var] {
        &self.vars
    }

    /// Total number of trainable values.
    pub fn n_params(&self) -> usize {
        self.vars.iter().map(|v| v.elem_count()).sum()
    }

    /// Parameter values as flat f32 vectors (for checkpoints and broadcasts).
    pub fn values(&self) -> Result<Vec<Vec<f32>>, PolicyError> {
        self.vars
            .iter()
            .map(|v| Ok(v.as_tensor().flatten_all()?.to_vec1::<f32>()?))
            .collect()
    }

    /// Replaces every parameter's values (same order and lengths as
    /// [`Policy::values`]).
    pub fn set_values(&self, values: &[Vec<f32>]) -> Result<(), PolicyError> {
        if values.len() != self.vars.len() {
            return Err(PolicyError::Input {
                field: "parameters",
                expected: self.vars.len(),
                got: values.len(),
            });
        }
        for (v, new) in self.vars.iter().zip(values) {
            if new.len() != v.elem_count() {
                return Err(PolicyError::Input {
                    field: "parameter values",
                    expected: v.elem_count(),
                    got: new.len(),
                });
            }
            v.set(&Tensor::from_slice(new, v.shape(), &self.device)?)?;
        }
        Ok(())
    }

    /// Shapes of the parameters, in order.
    pub fn shapes(&self) -> Vec<Vec<usize>> {
        self.vars.iter().map(|v| v.dims().to_vec()).collect()
    }

    /// Forward pass that records the graph (for the PPO update).
    pub fn forward(&self, input: &PolicyInput) -> Result<PolicyOutput, PolicyError> {
        let p: Vec<Tensor> = self.vars.iter().map(|v| v.as_tensor().clone()).collect();
        self.forward_with(&p, input)
    }

    /// Forward pass without gradient tracking (for acting).
    pub fn forward_detached(&self, input: &PolicyInput) -> Result<PolicyOutput, PolicyError> {
        let p: Vec<Tensor> = self.vars.iter().map(|v| v.as_detached_tensor()).collect();
        self.forward_with(&p, input)
    }

    fn forward_with(&self, p: &[Tensor], x: &PolicyInput) -> Result<PolicyOutput, PolicyError> {
        let c = &self.config;
        let l = &self.layout;
        let design_head = match l.design {
            Designer::Head(h) => h,
            Designer::Nca(nca) => return self.forward_cuco(p, x, nca),
        };
        let (nd, nc) = (x.n_design, x.n_control());
        let (b, n) = (x.len(), c.n_cells);

        // What every decoder reads beside the encoder output: the task
        // vector (through each side's task encoder, if any) and the raw token
        // of each cell.
        let ctx = head_context(
            &task_vector(p, l.actor_task_encoder(), &x.other)?,
            &x.tokens,
        )?;
        let critic_ctx = match l.critic_task_encoder() {
            None => ctx.clone(),
            e => head_context(&task_vector(p, e, &x.other)?, &x.tokens)?,
        };
        // Critic and actor are independent: run them side by side (candle's
        // CPU kernels are single-threaded, decisions D18).
        let critic = || -> candle_core::Result<Tensor> {
            let critic = encode(p, &l.critic, c, &x.tokens, &x.key_bias)?;
            let v = heads(p, &critic, &critic_ctx, &[(l.value_head, 0, b, Act::Relu)])?.remove(0);
            let mut v = v.reshape((b, n))?;
            if c.critic_output_relu {
                v = v.relu()?;
            }
            (v * &x.keep)?.sum(1)? / x.keep.sum(1)?
        };
        // Actor: the shared encoder once for all rows (PreCo), or one encoder
        // per kind of row (PreCo-Sep); then the design head on the design
        // rows and the control head on the control rows.
        let actor = || -> candle_core::Result<(Tensor, Tensor)> {
            let mut out = match &l.control {
                None => {
                    let e = encode(p, &l.actor, c, &x.tokens, &x.key_bias)?;
                    heads(
                        p,
                        &e,
                        &ctx,
                        &[
                            (design_head, 0, nd, Act::Tanh),
                            (l.control_head, nd, nc, Act::Tanh),
                        ],
                    )?
                }
                Some(control) => {
                    // Each encoder sees only its own rows (none is fine).
                    let part = |enc: &Encoder, hd: Head, start: usize, len: usize| {
                        if len == 0 {
                            let out = p[hd.out.b].elem_count();
                            return Tensor::zeros((0, out), DType::F32, &self.device);
                        }
                        let t = x.tokens.narrow(0, start, len)?;
                        let bias = x.key_bias.narrow(0, start, len)?;
                        let e = encode(p, enc, c, &t, &bias)?;
                        let ctx = ctx.narrow(0, start * n, len * n)?;
                        Ok(heads(p, &e, &ctx, &[(hd, 0, len, Act::Tanh)])?.remove(0))
                    };
                    vec![
                        part(&l.actor, design_head, 0, nd)?,
                        part(control, l.control_head, nd, nc)?,
                    ]
                }
            };
            let control = out.remove(1).tanh()?.reshape((nc, n))?;
            Ok((out.remove(0).reshape((nd, n, N_MATERIALS))?, control))
        };
        let (values, actor) = rayon::join(critic, actor);
        let values = values?;
        let (design_logits, control_mean) = actor?;
        Ok(PolicyOutput {
            design_logits,
            control_mean,
            values,
            control_log_std: l.log_std.map(|i| p[i].clone()),
        })
    }
}

impl Policy {
    /// CuCo (decisions D30): the NCA on the design rows' raw windows; the
    /// controller on the control rows' control tokens; the critic on both,
    /// design rows as windows / 3 with a zero task vector and no padding
    /// (`NCA.design_act`), so a design value is the mean over all N cells.
    fn forward_cuco(
        &self,
        p: &[Tensor],
        x: &PolicyInput,
        nca: Nca,
    ) -> Result<PolicyOutput, PolicyError> {
        let c = &self.config;
        let l = &self.layout;
        let (nd, nc) = (x.n_design, x.n_control());
        let (b, n) = (x.len(), c.n_cells);
        let (r, m) = (RAW_DESIGN_DIM, MODULAR_DIM);
        let dev = &self.device;
        let windows = x.tokens.narrow(0, 0, nd)?.narrow(2, 0, r)?.contiguous()?;
        let control = x.tokens.narrow(0, nd, nc)?.narrow(2, r, m)?.contiguous()?;
        let control_other = x.other.narrow(0, nd, nc)?.contiguous()?;
        let critic = || -> candle_core::Result<Tensor> {
            if b == 0 {
                return Tensor::zeros(0, DType::F32, dev);
            }
            let tokens = Tensor::cat(&[&(&windows / 3.0)?, &control], 0)?;
            let zeros = Tensor::zeros((nd, c.other_dim), DType::F32, dev)?;
            let other = Tensor::cat(&[&zeros, &control_other], 0)?;
            let other = task_vector(p, l.critic_task_encoder(), &other)?;
            let enc = encode(p, &l.critic, c, &tokens, &x.key_bias)?;
            let ctx = head_context(&other, &tokens)?;
            let v = heads(p, &enc, &ctx, &[(l.value_head, 0, b, Act::Relu)])?.remove(0);
            let mut v = v.reshape((b, n))?;
            if c.critic_output_relu {
                v = v.relu()?;
            }
            (v * &x.keep)?.sum(1)? / x.keep.sum(1)?
        };
        let actor = || -> candle_core::Result<(Tensor, Tensor)> {
            let logits = if nd > 0 {
                let h = windows.reshape((nd * n, r))?;
                let h = linear(p, nca.l1, &h)?.tanh()?;
                let h = linear(p, nca.l2, &h)?.tanh()?;
                linear(p, nca.l3, &h)?.reshape((nd, n, N_MATERIALS))?
            } else {
                Tensor::zeros((0, n, N_MATERIALS), DType::F32, dev)?
            };
            let mean = if nc > 0 {
                let bias = x.key_bias.narrow(0, nd, nc)?.contiguous()?;
                let enc = encode(p, &l.actor, c, &control, &bias)?;
                let other = task_vector(p, l.actor_task_encoder(), &control_other)?;
                let ctx = head_context(&other, &control)?;
                heads(p, &enc, &ctx, &[(l.control_head, 0, nc, Act::Tanh)])?
                    .remove(0)
                    .tanh()?
                    .reshape((nc, n))?
            } else {
                Tensor::zeros((0, n), DType::F32, dev)?
            };
            Ok((logits, mean))
        };
        let (values, actor) = rayon::join(critic, actor);
        let (design_logits, control_mean) = actor?;
        Ok(PolicyOutput {
            design_logits,
            control_mean,
            values: values?,
            control_log_std: l.log_std.map(|i| p[i].clone()),
        })
    }

    /// The parameters that depend on the sequence length N: each encoder's
    /// position embedding (`*.position`), and the learned per-position log
    /// standard deviation.
    pub fn depends_on_sequence_length(name: &str) -> bool {
        name.ends_with(".position") || name == LOG_STD
    }

    /// A policy for `config` (same network, another design space) that keeps
    /// `self`'s parameters but the position embeddings, which are drawn
    /// afresh from `seed` for the new sequence length: CuCo's curriculum
    /// hand-over (`reset_seq_size`; decisions D30). Every other parameter
    /// must have the same name and shape in both.
    pub fn with_new_sequence_length(
        &self,
        config: PolicyConfig,
        seed: u64,
    ) -> Result<Policy, PolicyError> {
        let fresh = Policy::new(config, seed, &self.device)?;
        let mut values = fresh.values()?;
        let old = self.values()?;
        if fresh.names != self.names {
            return Err(PolicyError::Config {
                field: "parameters".into(),
                value: "the new network's parameters differ from the old one's".into(),
            });
        }
        for (i, name) in fresh.names.iter().enumerate() {
            if Policy::depends_on_sequence_length(name) {
                continue;
            }
            if values[i].len() != old[i].len() {
                return Err(PolicyError::Input {
                    field: "parameter values",
                    expected: values[i].len(),
                    got: old[i].len(),
                });
            }
            values[i].clone_from(&old[i]);
        }
        fresh.set_values(&values)?;
        Ok(fresh)
    }
}

#[derive(Clone, Copy)]
enum Act {
    Tanh,
    Relu,
}

fn linear(p: &[Tensor], l: Linear, x: &Tensor) -> candle_core::Result<Tensor> {
    kernels::linear(x, &p[l.w], &p[l.b])
}

/// `x` `[B, k]` through a task encoder, or as it is.
fn task_vector(p: &[Tensor], e: Option<TaskEncoder>, x: &Tensor) -> candle_core::Result<Tensor> {
    match e {
        Some(e) if x.dim(0)? > 0 => linear(p, e.l2, &linear(p, e.l1, x)?.relu()?)?.relu(),
        _ => Ok(x.clone()),
    }
}

fn layer_norm(p: &[Tensor], nrm: Norm, x: &Tensor) -> candle_core::Result<Tensor> {
    kernels::layer_norm(x, &p[nrm.g], &p[nrm.b], LN_EPS)
}

/// Token embedding, position embedding and the pre-LN layers: `[B, N, d]`.
fn encode(
    p: &[Tensor],
    e: &Encoder,
    c: &PolicyConfig,
    tokens: &Tensor,
    key_bias: &Tensor,
) -> candle_core::Result<Tensor> {
    let (b, n, f) = tokens.dims3()?;
    let b_ = b;
    let d = c.d_model;
    let h = c.heads;
    let dh = d / h;
    let scale = (d as f64).sqrt();
    let tokens = tokens.reshape((b * n, f))?;
    if tokens.device().is_cpu() {
        // The embedding as one fused node (`kernels::embed`), then one fused
        // node per layer (`encoder_layer.rs`); same maths as below.
        let params = flat_params(p, &[e.input.w, e.input.b, e.position])?;
        let mut x = kernels::embed(&tokens, &params, d, scale)?;
        let bias = key_bias.reshape((b, n))?;
        for layer in &e.layers {
            x = encoder_layer::encoder_layer(
                &x,
                &layer_params(p, layer)?,
                &bias,
                h,
                c.d_ff,
                LN_EPS,
            )?;
        }
        return Ok(x);
    }
    let x = (linear(p, e.input, &tokens)? * scale)?.reshape((b, n, d))?;
    let mut x = kernels::add_repeated(&x, &p[e.position])?;
    let scale = 1.0 / (dh as f64).sqrt();
    for layer in &e.layers {
        let hdn = layer_norm(p, layer.ln1, &x)?.reshape((b * n, d))?;
        // Q, K and V from row blocks of the packed projection (contiguous
        // slices of the weight, so no strided copies of the activations).
        let project = |i: usize| -> candle_core::Result<Tensor> {
            let w = p[layer.in_proj.w].narrow(0, i * d, d)?;
            let b = p[layer.in_proj.b].narrow(0, i * d, d)?;
            let y = kernels::linear(&hdn, &w, &b)?;
            if h == 1 {
                y.reshape((b_, n, 1, dh))?.transpose(1, 2)
            } else {
                y.reshape((b_, n, h, dh))?.transpose(1, 2)?.contiguous()
            }
        };
        let (q, k, v) = (project(0)?, project(1)?, project(2)?);
        let attn = kernels::masked_softmax(&q.matmul(&k.t()?)?, key_bias, scale)?;
        let o = attn.matmul(&v)?.transpose(1, 2)?.reshape((b * n, d))?;
        let o = linear(p, layer.out_proj, &o)?.reshape((b, n, d))?;
        x = (x + o)?;
        let hdn = layer_norm(p, layer.ln2, &x)?.reshape((b * n, d))?;
        let ff = linear(p, layer.ff2, &linear(p, layer.ff1, &hdn)?.relu()?)?;
        x = (x + ff.reshape((b, n, d))?)?;
    }
    Ok(x)
}

/// A layer's parameters flattened and concatenated in the fused op's order.
fn layer_params(p: &[Tensor], l: &EncoderLayer) -> candle_core::Result<Tensor> {
    let ids = [
        l.ln1.g,
        l.ln1.b,
        l.in_proj.w,
        l.in_proj.b,
        l.out_proj.w,
        l.out_proj.b,
        l.ln2.g,
        l.ln2.b,
        l.ff1.w,
        l.ff1.b,
        l.ff2.w,
        l.ff2.b,
    ];
    flat_params(p, &ids)
}

/// The parameters `ids` flattened and concatenated: one input of a fused op.
fn flat_params(p: &[Tensor], ids: &[usize]) -> candle_core::Result<Tensor> {
    let flat = ids
        .iter()
        .map(|&i| p[i].flatten_all())
        .collect::<candle_core::Result<Vec<_>>>()?;
    Tensor::cat(&flat, 0)
}

/// What a decoder reads beside the encoder output, per (sample, cell) row:
/// `[task vector, raw token]`, `[B·N, K + F]` (an input: no gradient).
fn head_context(other: &Tensor, tokens: &Tensor) -> candle_core::Result<Tensor> {
    let (b, n, f) = tokens.dims3()?;
    let k = other.dim(1)?;
    let g = other.unsqueeze(1)?.broadcast_as((b, n, k))?;
    Tensor::cat(&[&g, tokens], 2)?.reshape((b * n, k + f))
}

/// Per-token decoders on `[encoder out, head context]`: each `(head,
/// start, len, activation)` on samples `start..start + len` of `enc`
/// `[B, N, d]`, with `ctx` the head context of the same B samples; each
/// result is `[len·N, out]`.
fn heads(
    p: &[Tensor],
    enc: &Tensor,
    ctx: &Tensor,
    uses: &[(Head, usize, usize, Act)],
) -> candle_core::Result<Vec<Tensor>> {
    let (_, n, d) = enc.dims3()?;
    let out = |hd: &Head| p[hd.out.b].elem_count();
    if enc.device().is_cpu() {
        // One fused node for all of them (`decoder_head.rs`); same maths as
        // below. Empty blocks are left out of it.
        let live: Vec<&(Head, usize, usize, Act)> = uses.iter().filter(|u| u.2 > 0).collect();
        let ids: Vec<usize> = live
            .iter()
            .flat_map(|(hd, ..)| [hd.hidden.w, hd.hidden.b, hd.out.w, hd.out.b])
            .collect();
        let blocks = live
            .iter()
            .map(|&&(hd, start, len, act)| HeadRows {
                start: start * n,
                rows: len * n,
                hidden: p[hd.hidden.b].elem_count(),
                out: out(&hd),
                act: match act {
                    Act::Tanh => HeadActivation::Tanh,
                    Act::Relu => HeadActivation::Relu,
                },
            })
            .collect();
        let y = if live.is_empty() {
            None
        } else {
            Some(decoder_heads(enc, &flat_params(p, &ids)?, ctx, blocks)?)
        };
        let mut at = 0;
        return uses
            .iter()
            .map(|(hd, _, len, _)| {
                let size = len * n * out(hd);
                let part = match &y {
                    Some(y) if size > 0 => y.narrow(0, at, size)?,
                    _ => Tensor::zeros(0, DType::F32, enc.device())?,
                };
                at += size;
                part.reshape((len * n, out(hd)))
            })
            .collect();
    }
    uses.iter()
        .map(|&(hd, start, len, act)| {
            let e = enc.narrow(0, start, len)?.reshape((len * n, d))?;
            let z = Tensor::cat(&[&e, &ctx.narrow(0, start * n, len * n)?], 1)?;
            let hdn = linear(p, hd.hidden, &z)?;
            let hdn = match act {
                Act::Tanh => hdn.tanh()?,
                Act::Relu => hdn.relu()?,
            };
            linear(p, hd.out, &hdn)
        })
        .collect()
}
