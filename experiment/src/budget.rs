//! The budgets of an experiment (decisions D32).

use crate::{ExperimentError, Result};

/// A named budget.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Budget {
    /// Tests and CI: seconds per step.
    Tiny,
    /// One seed of pre-training, zero-shot, FT and Scratch in about 2 hours
    /// on 2 cores.
    Reduced,
    /// The paper's.
    Paper,
}

impl Budget {
    /// `tiny`, `reduced` or `paper`.
    pub fn parse(s: &str) -> Result<Budget> {
        match s {
            "tiny" => Ok(Budget::Tiny),
            "reduced" => Ok(Budget::Reduced),
            "paper" => Ok(Budget::Paper),
            _ => Err(ExperimentError::Option {
                option: "--budget",
                value: s.into(),
                message: "expected tiny, reduced or paper".into(),
            }),
        }
    }

    /// Its name.
    pub fn name(self) -> &'static str {
        match self {
            Budget::Tiny => "tiny",
            Budget::Reduced => "reduced",
            Budget::Paper => "paper",
        }
    }

    /// Its sizes.
    pub fn spec(self) -> BudgetSpec {
        match self {
            Budget::Tiny => BudgetSpec {
                budget: self,
                preset: "small",
                layers: 1,
                d_model: 16,
                d_ff: 32,
                steps_per_task: 64,
                envs_per_task: 2,
                pretrain_iterations: 2,
                finetune_iterations: 2,
                scratch_long_iterations: None,
                table3_iterations: 2,
                eval_interval: 1,
                checkpoint_interval: 1,
                random_episodes: 2,
            },
            // D32: 4 tasks × 2048 × 150 pre-training iterations (1.23M
            // transitions), 60 fine-tune iterations per target and as many
            // from scratch (0.12M each).
            Budget::Reduced => BudgetSpec {
                budget: self,
                preset: "small",
                layers: 1,
                d_model: 64,
                d_ff: 128,
                steps_per_task: 2048,
                envs_per_task: 8,
                pretrain_iterations: 150,
                finetune_iterations: 60,
                scratch_long_iterations: None,
                table3_iterations: 60,
                eval_interval: 10,
                checkpoint_interval: 10,
                random_episodes: 10,
            },
            Budget::Paper => BudgetSpec {
                budget: self,
                preset: "paper",
                layers: 3,
                d_model: 128,
                d_ff: 256,
                steps_per_task: 5120,
                envs_per_task: 8,
                pretrain_iterations: 2000,
                finetune_iterations: 300,
                scratch_long_iterations: Some(2000),
                table3_iterations: 2000,
                eval_interval: 10,
                checkpoint_interval: 10,
                random_episodes: 10,
            },
        }
    }
}

/// The sizes of a budget.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BudgetSpec {
    /// Which budget.
    pub budget: Budget,
    /// `preco train --preset` (the small preset's per-cell ratios, the paper
    /// preset's joint ones; decisions D28).
    pub preset: &'static str,
    /// Encoder layers.
    pub layers: usize,
    /// Embedding width.
    pub d_model: usize,
    /// Feed-forward width.
    pub d_ff: usize,
    /// Transitions per task per iteration.
    pub steps_per_task: usize,
    /// Environments per task.
    pub envs_per_task: usize,
    /// Pre-training iterations.
    pub pretrain_iterations: usize,
    /// Fine-tuning iterations; Table 1's Scratch and GA get as many (equal
    /// environment steps).
    pub finetune_iterations: usize,
    /// The paper's longer Scratch (2000 iterations), planned beside the
    /// equal-steps one.
    pub scratch_long_iterations: Option<usize>,
    /// Table 3's from-scratch iterations.
    pub table3_iterations: usize,
    /// Iterations between evaluations.
    pub eval_interval: usize,
    /// Iterations between checkpoints.
    pub checkpoint_interval: usize,
    /// Episodes of the random baseline per target and seed.
    pub random_episodes: usize,
}

impl BudgetSpec {
    /// The network, e.g. `1 layer, d 64, FF 128`.
    pub fn network(&self) -> String {
        format!(
            "{} layer{}, d {}, FF {}",
            self.layers,
            if self.layers == 1 { "" } else { "s" },
            self.d_model,
            self.d_ff
        )
    }

    /// Environment steps of `iterations` iterations on `tasks` tasks.
    pub fn env_steps(&self, iterations: usize, tasks: usize) -> usize {
        iterations * self.steps_per_task * tasks
    }
}
