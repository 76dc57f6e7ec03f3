//! PPO learner, normalisers, optimizer state and checkpoints (issue 4; not yet implemented).
