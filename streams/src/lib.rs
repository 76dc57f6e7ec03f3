//! Every random number of a run comes from a stream derived from (seed,
//! iteration, stream id), never from process state. That is why a job gives
//! the same bytes whichever process, machine or restart computes each part:
//! the actor collecting task k's shard s at iteration j and the learner
//! shuffling minibatches at iteration j draw from streams that only those
//! three numbers define.
//!
//! ```
//! use preco_streams::{rollout_stream, stream, UPDATE_STREAM};
//! use rand::Rng;
//! let a: u64 = stream(7, 3, rollout_stream(1, 0)).gen();
//! let b: u64 = stream(7, 3, rollout_stream(1, 0)).gen();
//! assert_eq!(a, b);
//! assert_ne!(a, stream(7, 3, UPDATE_STREAM).gen::<u64>());
//! ```

#![warn(missing_docs)]

use rand::rngs::StdRng;
use rand::SeedableRng;

/// Stream id of the learner's minibatch permutations (rollouts use the
/// ids of [`rollout_stream`], all below it).
pub const UPDATE_STREAM: u64 = 1 << 32;

/// Stream id of task `task` (its index in the run's task list), shard
/// `shard`. Shard 0 has the task's index itself, so a run with one shard per
/// task draws exactly what runs before shards existed drew.
pub fn rollout_stream(task: usize, shard: usize) -> u64 {
    task as u64 | ((shard as u64) << 16)
}

/// The generator of `stream` at `iteration` of a run seeded `seed`
/// (SplitMix64 of the three, then a seeded `StdRng`).
pub fn stream(seed: u64, iteration: usize, stream: u64) -> StdRng {
    let mut z = seed
        ^ (iteration as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    StdRng::seed_from_u64(z ^ (z >> 31))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_differ_by_seed_iteration_and_id_and_repeat_exactly() {
        let draw = |s, j, id| stream(s, j, id).gen::<u64>();
        assert_eq!(draw(1, 2, 3), draw(1, 2, 3));
        assert_ne!(draw(1, 2, 3), draw(2, 2, 3));
        assert_ne!(draw(1, 2, 3), draw(1, 3, 3));
        assert_ne!(draw(1, 2, 3), draw(1, 2, 4));
        assert_eq!(rollout_stream(3, 0), 3);
        assert_ne!(rollout_stream(3, 1), rollout_stream(3, 0));
        assert!(rollout_stream(65_535, 65_535) < UPDATE_STREAM);
    }
}
