//! Tasks and the design-and-control MDP (issue 3; not yet implemented).
//!
//! This crate will hold the 13 EvoGym tasks on top of [`preco-sim`] and the
//! co-design MDP. It is an empty placeholder so the workspace shows the
//! architecture from the start.
