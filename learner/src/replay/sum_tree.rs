//! A sum tree: non-negative priorities with O(log n) update and O(log n) proportional sampling,
//! the data structure under LAP replay ([`crate::LapSampler`]).
//!
//! A complete binary tree over `2^k ≥ capacity` leaves stored as an array (node 1 is the root,
//! node i has children 2i and 2i + 1, leaf j sits at node 2^k + j). Every inner node holds the
//! sum of its children, recomputed from them on each update (no running increments, so no
//! drift). Sums are f64: 10⁶ priorities of order 1 keep ~10 significant digits of headroom.

/// Priorities of `capacity` slots, each ≥ 0, with prefix-sum search.
#[derive(Clone, Debug)]
pub struct SumTree {
    capacity: usize,
    /// Leaves in the tree, a power of two ≥ `capacity`.
    leaves: usize,
    /// `2·leaves` nodes; index 0 unused.
    nodes: Vec<f64>,
}

impl SumTree {
    /// A tree of `capacity` slots, all at priority 0.
    ///
    /// # Panics
    /// If `capacity` is zero.
    pub fn new(capacity: usize) -> Self {
        assert!(capacity > 0, "a sum tree needs at least one slot");
        let leaves = capacity.next_power_of_two();
        SumTree {
            capacity,
            leaves,
            nodes: vec![0.0; 2 * leaves],
        }
    }

    /// Number of slots.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Sum of all priorities.
    pub fn total(&self) -> f64 {
        self.nodes[1]
    }

    /// The priority of slot `i`.
    ///
    /// # Panics
    /// If `i ≥ capacity`.
    pub fn get(&self, i: usize) -> f64 {
        assert!(
            i < self.capacity,
            "slot {i} beyond capacity {}",
            self.capacity
        );
        self.nodes[self.leaves + i]
    }

    /// Sets slot `i` to `priority` and refreshes its ancestors: O(log n).
    ///
    /// # Panics
    /// If `i ≥ capacity` or `priority` is negative or not finite.
    pub fn set(&mut self, i: usize, priority: f64) {
        assert!(
            i < self.capacity,
            "slot {i} beyond capacity {}",
            self.capacity
        );
        assert!(
            priority >= 0.0 && priority.is_finite(),
            "priority {priority} must be finite and non-negative"
        );
        let mut k = self.leaves + i;
        self.nodes[k] = priority;
        while k > 1 {
            k /= 2;
            self.nodes[k] = self.nodes[2 * k] + self.nodes[2 * k + 1];
        }
    }

    /// The slot where the running sum of priorities first exceeds `u`: the `i` with
    /// Σ_{j<i} p_j ≤ u < Σ_{j≤i} p_j. For u uniform in [0, total) slot i is found with
    /// probability p_i / total: proportional sampling. O(log n).
    ///
    /// Rounding can leave `u` at or past the total; the search then never enters an empty
    /// subtree, so the result always has a positive priority.
    ///
    /// # Panics
    /// If every priority is 0.
    pub fn find(&self, mut u: f64) -> usize {
        assert!(self.total() > 0.0, "cannot sample from a sum tree of zeros");
        let mut k = 1;
        while k < self.leaves {
            let (left, right) = (self.nodes[2 * k], self.nodes[2 * k + 1]);
            if (u < left && left > 0.0) || right <= 0.0 {
                k *= 2;
            } else {
                u -= left;
                k = 2 * k + 1;
            }
        }
        k - self.leaves
    }

    /// The largest priority among slots `0..n`: O(n), for LAP's periodic max-priority reset.
    ///
    /// # Panics
    /// If `n > capacity`.
    pub fn max_of_first(&self, n: usize) -> f64 {
        assert!(
            n <= self.capacity,
            "{n} slots beyond capacity {}",
            self.capacity
        );
        self.nodes[self.leaves..self.leaves + n]
            .iter()
            .copied()
            .fold(0.0, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn sums_follow_every_update() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut t = SumTree::new(1000);
        let mut p = vec![0.0f64; 1000];
        for _ in 0..5000 {
            let i = rng.random_range(0..1000);
            let v = rng.random_range(0.0..3.0);
            t.set(i, v);
            p[i] = v;
        }
        let total: f64 = p.iter().sum();
        assert!((t.total() - total).abs() < 1e-9 * total);
        assert_eq!(t.get(17), p[17]);
        assert_eq!(t.max_of_first(1000), p.iter().copied().fold(0.0, f64::max));
        // find(u) is the first slot whose running sum exceeds u.
        for _ in 0..2000 {
            let u = rng.random_range(0.0..total);
            let i = t.find(u);
            let before: f64 = p[..i].iter().sum();
            assert!(
                before <= u + 1e-9 && u < before + p[i] + 1e-9,
                "u {u} → slot {i}"
            );
            assert!(p[i] > 0.0);
        }
    }

    #[test]
    fn rounding_past_the_total_still_finds_a_positive_slot() {
        let mut t = SumTree::new(6); // 8 leaves, the last two always 0
        for (i, v) in [0.5, 0.0, 2.0, 1.0, 0.0, 0.25].into_iter().enumerate() {
            t.set(i, v);
        }
        assert_eq!(t.find(0.0), 0);
        assert_eq!(t.find(0.5), 2); // slot 1 has priority 0 and is skipped
        assert_eq!(t.find(t.total()), 5);
        assert_eq!(t.find(t.total() * 2.0), 5);
        assert_eq!(t.max_of_first(2), 0.5);
    }

    /// Draws with u ~ U[0, total) land on each slot with probability p_i / total. 400,000
    /// draws over 20 slots with p_i ∝ i + 1 (and one slot at 0): every count lies within ±5σ
    /// of n·p_i (σ = √(n p_i (1 − p_i)); a false failure has probability < 20 · 6e-7), and the
    /// chi-square statistic over the 20 positive slots (19 degrees of freedom) stays below 51
    /// (P(χ²₁₉ > 51) ≈ 9e-5).
    #[test]
    fn sampling_frequencies_match_the_priorities() {
        let slots = 21;
        let mut t = SumTree::new(slots);
        let weights: Vec<f64> = (0..slots)
            .map(|i| if i == 7 { 0.0 } else { (i + 1) as f64 })
            .collect();
        for (i, &w) in weights.iter().enumerate() {
            t.set(i, w);
        }
        let total: f64 = weights.iter().sum();
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let n = 400_000;
        let mut counts = vec![0u64; slots];
        for _ in 0..n {
            counts[t.find(rng.random::<f64>() * t.total())] += 1;
        }
        assert_eq!(counts[7], 0, "a slot of priority 0 was drawn");
        let mut chi2 = 0.0;
        for (i, (&c, &w)) in counts.iter().zip(&weights).enumerate() {
            if w == 0.0 {
                continue;
            }
            let p = w / total;
            let expected = n as f64 * p;
            let sigma = (n as f64 * p * (1.0 - p)).sqrt();
            assert!(
                (c as f64 - expected).abs() < 5.0 * sigma,
                "slot {i}: {c} draws, expected {expected:.0} ± {sigma:.0}"
            );
            chi2 += (c as f64 - expected).powi(2) / expected;
        }
        assert!(
            chi2 < 51.0,
            "chi-square {chi2:.1} over 19 degrees of freedom"
        );
    }
}
