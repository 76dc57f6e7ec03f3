//! Transformer actor-critic for universal co-design (issue 4; not yet implemented).
