//! # preco-replay
//!
//! A tool, not part of the simulator or the tasks: it reads EvoGym
//! golden-data cases (schema in `shared/reference/evogym/README.md`),
//! recomputes them on [`preco_sim`] ([`sim`]: `construction`, `passive`,
//! `active`) and [`preco_envs`] ([`env`]: whole `env` episodes), and
//! compares two files field by field. `preco sim replay|compare`,
//! `preco env replay` and the fidelity tests use it.

#![warn(missing_docs)]

pub mod env;
pub mod sim;
