//! The genetic part of Evolution Gym's GA (`examples/ga/run.py`,
//! `examples/utils/algo_utils.py`): the survivor schedule, mutation, random
//! bodies and the body key used to refuse repeats.

use preco_envs::is_valid_design;
use preco_envs::robot::DEFAULT_WEIGHTS;
use preco_sim::{Body, Material};
use rand::Rng;

/// Mutation probability per cell (`mutate(…, mutation_rate=0.1)`).
pub const MUTATION_RATE: f64 = 0.1;

/// Attempts at a valid mutated body (`num_attempts=50` in `run_ga`).
pub const MUTATION_ATTEMPTS: usize = 50;

const MATERIALS: [Material; 5] = [
    Material::Empty,
    Material::Rigid,
    Material::Soft,
    Material::HorizontalActuator,
    Material::VerticalActuator,
];

/// `get_percent_survival_evals(evals, max_evals)`: the survivor fraction
/// falls linearly from 0.6 (no evaluation yet) to 0 (the last one).
pub fn survival_percent(evaluations: usize, max_evaluations: usize) -> f64 {
    if max_evaluations <= 1 {
        return 0.0;
    }
    let (e, m) = (evaluations as f64, max_evaluations as f64);
    0.6 * (m - e - 1.0) / (m - 1.0)
}

/// `max(2, ceil(pop · percent))`, never more than the population.
pub fn survivor_count(population: usize, evaluations: usize, max_evaluations: usize) -> usize {
    let p = survival_percent(evaluations, max_evaluations);
    let n = (population as f64 * p).ceil().max(0.0) as usize;
    n.max(2).min(population)
}

/// EvoGym's `draw(pd)`: the first index whose inclusive cumulative
/// probability reaches a uniform draw (the last index if rounding leaves
/// the draw above every sum).
fn draw(weights: &[f64; 5], u: f64) -> usize {
    let total: f64 = weights.iter().sum();
    let mut acc = 0.0;
    for (k, w) in weights.iter().enumerate() {
        acc += w / total;
        if u <= acc {
            return k;
        }
    }
    weights.len() - 1
}

/// A random valid body (`sample_robot`: every cell from EMPTY 0.6, each
/// other material 0.2, redrawn until valid).
pub fn sample_body(height: usize, width: usize, rng: &mut impl Rng) -> Body {
    preco_envs::sample_robot(height, width, &DEFAULT_WEIGHTS, || rng.gen::<f64>())
}

/// EvoGym's `mutate(child, mutation_rate=0.1, num_attempts=50)`: each
/// attempt visits every cell and, with probability 0.1, replaces it by a
/// fresh draw from the sampler's weights (so empty is 3/7, each other
/// material 1/7, and a "mutation" may redraw the same material). The
/// attempts accumulate: an attempt mutates the previous attempt's invalid
/// body, not the parent again, as the reference mutates `child` in place.
/// `None` if no attempt gave a valid body.
pub fn mutate(parent: &Body, rng: &mut impl Rng) -> Option<Body> {
    let mut child = parent.clone();
    for _ in 0..MUTATION_ATTEMPTS {
        for r in 0..child.height() {
            for c in 0..child.width() {
                // draw([rate, 1 − rate]) == 0 ⇔ u ≤ rate.
                if rng.gen::<f64>() <= MUTATION_RATE {
                    let k = draw(&DEFAULT_WEIGHTS, rng.gen::<f64>());
                    child.set(r, c, MATERIALS[k]);
                }
            }
        }
        if is_valid_design(&child) {
            return Some(child);
        }
    }
    None
}

/// The reference's `hashable(body)`: the material codes in row-major
/// order joined by commas (our codes are integers, so `3` not `3.0`).
pub fn body_key(body: &Body) -> String {
    body.cells()
        .iter()
        .map(|m| m.code().to_string())
        .collect::<Vec<_>>()
        .join(",")
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::SeedableRng;

    #[test]
    fn the_survivor_schedule_falls_linearly_from_sixty_percent_to_none() {
        assert!((survival_percent(0, 101) - 0.6).abs() < 1e-12);
        assert!((survival_percent(50, 101) - 0.3).abs() < 1e-12);
        assert_eq!(survival_percent(100, 101), 0.0);
        // Population 12: ceil(12·0.6·(100 − 12 − 1)/99) = ceil(6.327…) = 7.
        assert_eq!(survivor_count(12, 12, 100), 7);
        // Never fewer than two, even at the end.
        assert_eq!(survivor_count(12, 99, 100), 2);
        assert_eq!(survivor_count(12, 100, 100), 2);
        // ceil(12·0.6·(100 − 60 − 1)/99) = ceil(2.836…) = 3.
        assert_eq!(survivor_count(12, 60, 100), 3);
    }

    #[test]
    fn mutation_draws_empty_three_times_as_often_as_each_material() {
        let weights = DEFAULT_WEIGHTS;
        // Inclusive cumulative bounds: 3/7, 4/7, 5/7, 6/7, 1.
        assert_eq!(draw(&weights, 0.0), 0);
        assert_eq!(draw(&weights, 3.0 / 7.0 - 1e-9), 0);
        assert_eq!(draw(&weights, 3.0 / 7.0 + 1e-9), 1);
        assert_eq!(draw(&weights, 0.999_999), 4);
        let mut rng = StdRng::seed_from_u64(3);
        let mut counts = [0usize; 5];
        for _ in 0..70_000 {
            counts[draw(&weights, rng.gen())] += 1;
        }
        let p_empty = counts[0] as f64 / 70_000.0;
        assert!((p_empty - 3.0 / 7.0).abs() < 0.01, "{counts:?}");
        for &c in &counts[1..] {
            assert!((c as f64 / 70_000.0 - 1.0 / 7.0).abs() < 0.01, "{counts:?}");
        }
    }

    #[test]
    fn a_child_is_valid_and_changes_a_tenth_of_the_cells_times_six_sevenths() {
        let parent = Body::from_codes(&vec![vec![3; 5]; 5]).unwrap();
        let mut rng = StdRng::seed_from_u64(11);
        let (mut changed, mut n, mut none) = (0usize, 0usize, 0usize);
        for _ in 0..4000 {
            let Some(child) = mutate(&parent, &mut rng) else {
                none += 1;
                continue;
            };
            assert!(is_valid_design(&child));
            changed += parent
                .cells()
                .iter()
                .zip(child.cells())
                .filter(|(a, b)| a != b)
                .count();
            n += 25;
        }
        // P(change) = 0.1 · (1 − P(redraw the same actuator)) = 0.1 · 6/7
        // per attempt; about 1 % of first attempts disconnect the body and
        // the retries pile further changes on top, adding a few thousandths.
        let got = changed as f64 / n as f64;
        assert!(
            (0.6 / 7.0 - 0.003..0.6 / 7.0 + 0.008).contains(&got),
            "{got}"
        );
        assert!(none < 10, "{none}");
    }

    #[test]
    fn failed_attempts_accumulate_and_fifty_failures_give_no_child() {
        // A single actuator in a 1×1 space: a mutation that keeps a valid
        // body must draw an actuator again; the attempts continue from the
        // mutated body, so once empty it stays empty until a cell redraw.
        let parent = Body::from_codes(&[vec![3]]).unwrap();
        let mut rng = StdRng::seed_from_u64(5);
        let mut none = 0;
        for _ in 0..500 {
            match mutate(&parent, &mut rng) {
                Some(child) => assert!(is_valid_design(&child)),
                None => none += 1,
            }
        }
        // The first attempt breaks the body with probability 0.1·5/7; then
        // each later attempt repairs it with probability 0.1·2/7, so all 49
        // fail with probability (1 − 0.2/7)^49 ≈ 0.24: P(None) ≈ 0.017.
        // (A kept parent is returned; the GA rejects it as seen.)
        assert!((2..=20).contains(&none), "{none}");
        // From an empty 1×1 grid each attempt makes an actuator with
        // probability 0.1·2/7, so all 50 fail with probability ≈ 0.24.
        let empty = Body::empty(1, 1);
        let mut rng = StdRng::seed_from_u64(9);
        let results: Vec<_> = (0..200).map(|_| mutate(&empty, &mut rng)).collect();
        assert!(results.iter().flatten().all(is_valid_design));
        assert!(results.iter().any(Option::is_none));
    }

    #[test]
    fn the_body_key_lists_codes_row_major() {
        let b = Body::from_codes(&[vec![3, 0], vec![1, 4]]).unwrap();
        assert_eq!(body_key(&b), "3,0,1,4");
    }
}
