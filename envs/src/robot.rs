//! Robot bodies: EvoGym's validity rule and random robot sampler (`utils.py`).

use preco_sim::{Body, Material};

/// EvoGym's validity rule (`is_connected` and `has_actuator`): at least one
/// voxel, all non-empty voxels one 4-connected component, at least one actuator.
pub fn is_valid_design(body: &Body) -> bool {
    body.voxel_count() > 0
        && body.is_robot()
        && body.is_connected_through(&body.full_connectivity())
}

/// The body's largest 4-connected part that holds an actuator, every other
/// voxel emptied (D44's repair of a sampled design): `None` when no part holds
/// one. Ties go to the part whose first cell comes first in row-major order,
/// so the result depends on the body alone. A valid design is returned as it
/// is.
pub fn largest_actuated_part(body: &Body) -> Option<Body> {
    let (w, h) = (body.width(), body.height());
    let mut part_of = vec![usize::MAX; w * h];
    let mut best: Option<(usize, usize)> = None; // (part, voxels)
    let mut parts = 0;
    for start in 0..w * h {
        if part_of[start] != usize::MAX || body.cells()[start] == Material::Empty {
            continue;
        }
        let (mut voxels, mut actuated, mut stack) = (0, false, vec![start]);
        part_of[start] = parts;
        while let Some(i) = stack.pop() {
            voxels += 1;
            actuated |= body.cells()[i].is_actuator();
            let (r, c) = (i / w, i % w);
            let neighbours = [
                (r > 0).then(|| i - w),
                (r + 1 < h).then(|| i + w),
                (c > 0).then(|| i - 1),
                (c + 1 < w).then(|| i + 1),
            ];
            for j in neighbours.into_iter().flatten() {
                if part_of[j] == usize::MAX && body.cells()[j] != Material::Empty {
                    part_of[j] = parts;
                    stack.push(j);
                }
            }
        }
        if actuated && best.is_none_or(|(_, most)| voxels > most) {
            best = Some((parts, voxels));
        }
        parts += 1;
    }
    let (keep, _) = best?;
    let mut out = body.clone();
    for (i, &part) in part_of.iter().enumerate() {
        if part != keep && part != usize::MAX {
            out.set(i / w, i % w, Material::Empty);
        }
    }
    Some(out)
}

/// EvoGym's default voxel distribution (`sample_robot`): weights for empty,
/// rigid, soft, horizontal and vertical actuator.
pub const DEFAULT_WEIGHTS: [f64; 5] = [0.6, 0.2, 0.2, 0.2, 0.2];

/// EvoGym's `sample_robot((height, width))`: every cell drawn independently
/// from `weights` (empty, rigid, soft, H actuator, V actuator) with an
/// inclusive cumulative search of a uniform draw, redrawn until
/// [`is_valid_design`]. `uniform` supplies numbers in [0, 1) (any seeded RNG).
pub fn sample_robot(
    height: usize,
    width: usize,
    weights: &[f64; 5],
    mut uniform: impl FnMut() -> f64,
) -> Body {
    let total: f64 = weights.iter().sum();
    let mut cumulative = [0.0; 5];
    let mut acc = 0.0;
    for (c, w) in cumulative.iter_mut().zip(weights) {
        acc += w / total;
        *c = acc;
    }
    let materials = [
        Material::Empty,
        Material::Rigid,
        Material::Soft,
        Material::HorizontalActuator,
        Material::VerticalActuator,
    ];
    loop {
        let mut body = Body::empty(width, height);
        for r in 0..height {
            for c in 0..width {
                let u = uniform();
                let k = cumulative.iter().position(|&p| u <= p).unwrap_or(4);
                body.set(r, c, materials[k]);
            }
        }
        if is_valid_design(&body) {
            return body;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator for the tests (SplitMix64).
    fn splitmix(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed;
        move || {
            s = s.wrapping_add(0x9E3779B97F4A7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    #[test]
    fn the_repair_keeps_the_largest_part_with_an_actuator_and_empties_the_rest() {
        // Three parts: a rigid pair (largest, no actuator), an actuated pair
        // and a lone actuator; the actuated pair (first in row-major order
        // among the two-voxel actuated parts) stays.
        let body = Body::from_codes(&[
            vec![1, 1, 1, 0, 3],
            vec![0, 0, 0, 0, 0],
            vec![4, 2, 0, 0, 3],
            vec![0, 0, 0, 0, 3],
        ])
        .unwrap();
        let kept = largest_actuated_part(&body).unwrap();
        let want = Body::from_codes(&[
            vec![0, 0, 0, 0, 0],
            vec![0, 0, 0, 0, 0],
            vec![4, 2, 0, 0, 0],
            vec![0, 0, 0, 0, 0],
        ])
        .unwrap();
        assert_eq!(kept, want);
        assert!(is_valid_design(&kept));
        // A valid design is unchanged; one without any actuator has no repair.
        let valid = Body::from_codes(&[vec![3, 1], vec![0, 2]]).unwrap();
        assert_eq!(largest_actuated_part(&valid), Some(valid));
        let passive = Body::from_codes(&[vec![1, 0, 2]]).unwrap();
        assert_eq!(largest_actuated_part(&passive), None);
        assert_eq!(largest_actuated_part(&Body::empty(3, 3)), None);
    }

    #[test]
    fn validity_rule() {
        let ok = Body::from_codes(&[vec![3, 1], vec![0, 2]]).unwrap();
        assert!(is_valid_design(&ok));
        let diagonal_only = Body::from_codes(&[vec![3, 0], vec![0, 4]]).unwrap();
        assert!(!is_valid_design(&diagonal_only));
        let passive = Body::from_codes(&[vec![1, 2]]).unwrap();
        assert!(!is_valid_design(&passive));
        assert!(!is_valid_design(&Body::empty(3, 3)));
    }

    #[test]
    fn sampler_is_valid_deterministic_and_matches_the_weights() {
        let mut rng = splitmix(7);
        let bodies: Vec<Body> = (0..400)
            .map(|_| sample_robot(5, 5, &DEFAULT_WEIGHTS, &mut rng))
            .collect();
        assert!(bodies.iter().all(is_valid_design));
        let again: Vec<Body> = {
            let mut rng = splitmix(7);
            (0..400)
                .map(|_| sample_robot(5, 5, &DEFAULT_WEIGHTS, &mut rng))
                .collect()
        };
        assert_eq!(bodies, again);
        // Before the validity filter P(empty) = 3/7; connected bodies are
        // denser, so the kept fraction is lower but clearly non-zero.
        let empty = bodies
            .iter()
            .map(|b| b.cells().iter().filter(|m| **m == Material::Empty).count())
            .sum::<usize>() as f64
            / (400.0 * 25.0);
        assert!((0.15..0.43).contains(&empty), "{empty}");
    }
}
