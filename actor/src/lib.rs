//! Rollout workers (later the actor service; not yet implemented).
