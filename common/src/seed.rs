//! Seeds for every random stream of a run, derived from the run seed.

/// A seed for one stream, from the run seed and the stream's path (e.g. actor id, env index,
/// restart count). SplitMix64 over each part: streams with different paths are unrelated and
/// the same path always gives the same seed.
pub fn derive_seed(run_seed: u64, path: &[u64]) -> u64 {
    let mut h = splitmix64(run_seed ^ 0x5157_5f53_4545_4400);
    for &p in path {
        h = splitmix64(h ^ splitmix64(p.wrapping_add(0x9e37_79b9_7f4a_7c15)));
    }
    h
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_give_distinct_stable_seeds() {
        assert_eq!(derive_seed(1, &[0, 0]), derive_seed(1, &[0, 0]));
        assert_ne!(derive_seed(1, &[0, 0]), derive_seed(1, &[0, 1]));
        assert_ne!(derive_seed(1, &[0, 1]), derive_seed(1, &[1, 0]));
        assert_ne!(derive_seed(1, &[0]), derive_seed(2, &[0]));
        assert_ne!(derive_seed(1, &[]), derive_seed(1, &[0]));
    }
}
