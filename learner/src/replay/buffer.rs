//! The replay buffer: a fixed-capacity ring of transitions in struct-of-arrays `f32` storage,
//! with uniform sampling (DDPG, TD3) from its own seeded RNG into a reusable [`Batch`].
//!
//! Observations, actions, rewards, next observations and the `terminated` / `truncated` flags are
//! kept in separate arrays, so a sample gathers each field with contiguous copies and the two end
//! flags never get mixed up: a terminated transition does not bootstrap (`not_done = 0`), a
//! truncated one (time limit) does (`not_done = 1`), as in `sfujim/TD3`'s `main.py`, which stores
//! `done` only for real terminations.
//!
//! Sampling is uniform with replacement over the stored transitions, like `np.random.randint(0,
//! size, batch_size)` in `sfujim/TD3/utils.py`. The sampler owns a ChaCha8 RNG seeded at
//! construction, so the sequence of batches depends only on that seed and on the pushed data.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sqt_common::RowLayout;
use tch::{Device, Tensor};

use crate::checkpoint::{CheckpointLoadError, Checkpointable, StateReader, StateWriter};

/// Transitions in struct-of-arrays form; the oldest is overwritten when full.
#[derive(Debug)]
pub struct ReplayBuffer {
    layout: RowLayout,
    capacity: usize,
    /// Slot the next push writes.
    next: usize,
    /// Stored transitions, at most `capacity`.
    len: usize,
    /// Transitions pushed since construction (overwritten ones included).
    pushed: u64,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<f32>,
    truncated: Vec<f32>,
    rng: ChaCha8Rng,
}

impl ReplayBuffer {
    /// An empty buffer for `obs_dim` observations and `act_dim` actions, holding at most
    /// `capacity` transitions, sampling with an RNG seeded by `seed`. All storage is allocated
    /// here, once.
    ///
    /// # Panics
    /// If `capacity` is zero.
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize, seed: u64) -> Self {
        assert!(capacity > 0, "replay capacity must be at least 1");
        ReplayBuffer {
            layout: RowLayout { obs_dim, act_dim },
            capacity,
            next: 0,
            len: 0,
            pushed: 0,
            obs: vec![0.0; capacity * obs_dim],
            action: vec![0.0; capacity * act_dim],
            reward: vec![0.0; capacity],
            next_obs: vec![0.0; capacity * obs_dim],
            terminated: vec![0.0; capacity],
            truncated: vec![0.0; capacity],
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// The row layout this buffer reads.
    pub fn layout(&self) -> RowLayout {
        self.layout
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.layout.obs_dim
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.layout.act_dim
    }

    /// Stored transitions (at most [`capacity`](Self::capacity)).
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing is stored yet.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The most transitions the buffer holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Transitions pushed since construction, overwritten ones included.
    pub fn pushed(&self) -> u64 {
        self.pushed
    }

    /// Stores one transition laid out by [`RowLayout`] (obs | action | reward | next_obs |
    /// terminated | truncated), overwriting the oldest one when full. The row is not
    /// validated beyond its length: callers reject bad rows first with
    /// [`RowLayout::check_row`].
    ///
    /// # Panics
    /// If `row` does not have [`RowLayout::row_len`] floats.
    pub fn push_row(&mut self, row: &[f32]) {
        let l = self.layout;
        assert_eq!(
            row.len(),
            l.row_len(),
            "replay row length (obs {}, act {})",
            l.obs_dim,
            l.act_dim
        );
        self.push_rows(row);
    }

    /// Stores every row of `rows` (rows back to back), in order, overwriting the oldest when
    /// full. The rows go in as blocks of consecutive slots (two where the ring wraps), each
    /// block written field by field in passes over its rows, so the per-row work is the copies
    /// alone.
    ///
    /// # Panics
    /// If `rows.len()` is not a multiple of [`RowLayout::row_len`].
    pub fn push_rows(&mut self, rows: &[f32]) {
        let l = self.layout;
        let n = l.row_len();
        assert_eq!(
            rows.len() % n,
            0,
            "replay rows length is not a multiple of the row length {n}"
        );
        let mut rows = rows;
        // More rows than the ring holds: only the newest `capacity` survive.
        let total = rows.len() / n;
        if total > self.capacity {
            let skipped = total - self.capacity;
            self.next = (self.next + skipped) % self.capacity;
            self.pushed += skipped as u64;
            rows = &rows[skipped * n..];
        }
        while !rows.is_empty() {
            let k = (rows.len() / n).min(self.capacity - self.next);
            let (block, rest) = rows.split_at(k * n);
            self.write_block(block);
            rows = rest;
            self.next = (self.next + k) % self.capacity;
            self.len = (self.len + k).min(self.capacity);
            self.pushed += k as u64;
        }
    }

    /// Writes `block`'s rows into the consecutive slots from `self.next` (which must fit).
    fn write_block(&mut self, block: &[f32]) {
        let l = self.layout;
        let (o, a, n) = (l.obs_dim, l.act_dim, l.row_len());
        let (first, k) = (self.next, block.len() / n);
        let rows = block.chunks_exact(n);
        let obs = self.obs[first * o..(first + k) * o].chunks_exact_mut(o);
        let next_obs = self.next_obs[first * o..(first + k) * o].chunks_exact_mut(o);
        for ((row, dst), next_dst) in rows.clone().zip(obs).zip(next_obs) {
            dst.copy_from_slice(&row[..o]);
            next_dst.copy_from_slice(&row[l.next_obs()..l.terminated()]);
        }
        let action = self.action[first * a..(first + k) * a].chunks_exact_mut(a);
        for (row, dst) in rows.clone().zip(action) {
            dst.copy_from_slice(&row[l.action()..l.reward()]);
        }
        let scalars = self.reward[first..first + k]
            .iter_mut()
            .zip(&mut self.terminated[first..first + k])
            .zip(&mut self.truncated[first..first + k]);
        for (row, ((reward, terminated), truncated)) in rows.zip(scalars) {
            *reward = row[l.reward()];
            *terminated = row[l.terminated()];
            *truncated = row[l.truncated()];
        }
    }

    /// Fills `batch` with `batch.batch_size()` transitions drawn uniformly with replacement.
    ///
    /// # Panics
    /// If the buffer is empty, or `batch` was made for other widths.
    pub fn sample(&mut self, batch: &mut Batch) {
        assert!(self.len > 0, "cannot sample from an empty replay buffer");
        let len = self.len;
        for idx in batch.indices.iter_mut() {
            *idx = self.rng.random_range(0..len);
        }
        self.gather(batch);
    }

    /// Fills `batch` with the transitions in the given storage slots (`indices.len()` must equal
    /// the batch size). For prioritised samplers and tests.
    ///
    /// # Panics
    /// If an index is not a stored slot, or the sizes differ.
    pub fn gather_indices(&self, indices: &[usize], batch: &mut Batch) {
        assert_eq!(
            indices.len(),
            batch.batch_size,
            "index count must equal the batch size"
        );
        assert!(
            indices.iter().all(|&i| i < self.len),
            "index beyond the stored transitions"
        );
        batch.indices.copy_from_slice(indices);
        self.gather(batch);
    }

    fn gather(&self, batch: &mut Batch) {
        let (o, a) = (self.layout.obs_dim, self.layout.act_dim);
        assert_eq!(
            (batch.obs_dim, batch.act_dim),
            (o, a),
            "batch widths differ from the replay's"
        );
        for (k, &i) in batch.indices.iter().enumerate() {
            batch.buf_state[k * o..(k + 1) * o].copy_from_slice(&self.obs[i * o..(i + 1) * o]);
            batch.buf_action[k * a..(k + 1) * a].copy_from_slice(&self.action[i * a..(i + 1) * a]);
            batch.buf_reward[k] = self.reward[i];
            batch.buf_next_state[k * o..(k + 1) * o]
                .copy_from_slice(&self.next_obs[i * o..(i + 1) * o]);
            // Only a real termination stops bootstrapping; truncation (a time limit) does not.
            batch.buf_not_done[k] = 1.0 - self.terminated[i];
        }
        batch.upload();
    }

    /// The stored fields of slot `i` as (obs, action, reward, next_obs, terminated, truncated).
    ///
    /// # Panics
    /// If `i` is not a stored slot.
    pub fn slot(&self, i: usize) -> (&[f32], &[f32], f32, &[f32], bool, bool) {
        assert!(i < self.len, "slot {i} is not stored (len {})", self.len);
        let (o, a) = (self.layout.obs_dim, self.layout.act_dim);
        (
            &self.obs[i * o..(i + 1) * o],
            &self.action[i * a..(i + 1) * a],
            self.reward[i],
            &self.next_obs[i * o..(i + 1) * o],
            self.terminated[i] != 0.0,
            self.truncated[i] != 0.0,
        )
    }
}

/// The check every batch passes before it is stored: each value finite, each action in
/// [−1, 1], each episode flag 0 or 1, as [`RowLayout::check_row`] has it. Built once per layout.
///
/// The common case, every row valid, is decided by one pass that never stops early: it
/// compares each float's magnitude bits with the limit of its place in the row (a finite value's
/// largest, or 1.0 for actions and flags; NaN and ±∞ lie above every limit), then looks at the
/// flags exactly. The compiler vectorises the pass; where the CPU has AVX2 it runs 8 floats
/// wide. Only a batch that fails is walked row by row, for the message.
#[derive(Clone, Debug)]
pub struct RowCheck {
    layout: RowLayout,
    /// The limit of each float of [`LIMIT_ROWS`] rows back to back: the bits of the largest
    /// magnitude the float may have, as i32 (magnitude bits are below 2^31, so the signed
    /// compare that SSE2 has is exact).
    limits: Vec<i32>,
}

/// Rows the limit table spans: any row length times 8 is a whole number of 8-float vectors.
const LIMIT_ROWS: usize = 8;
/// The bits of an f32 without its sign.
const MAGNITUDE: u32 = 0x7fff_ffff;
/// The magnitude bits of 1.0.
const ONE_BITS: u32 = 0x3f80_0000;

impl RowCheck {
    /// The check of `layout`'s rows.
    pub fn new(layout: RowLayout) -> Self {
        let mut row = vec![f32::MAX.to_bits() as i32; layout.row_len()];
        row[layout.action()..layout.reward()].fill(ONE_BITS as i32);
        row[layout.terminated()] = ONE_BITS as i32;
        row[layout.truncated()] = ONE_BITS as i32;
        RowCheck {
            layout,
            limits: row.repeat(LIMIT_ROWS),
        }
    }

    /// Why `rows` (rows back to back) cannot be stored, if they cannot: the reason
    /// [`RowLayout::check_row`] gives for the first bad row.
    ///
    /// # Panics
    /// If `rows.len()` is not a multiple of [`RowLayout::row_len`].
    pub fn check(&self, rows: &[f32]) -> Option<String> {
        let n = self.layout.row_len();
        assert_eq!(rows.len() % n, 0, "rows are not whole {n}-float rows");
        if self.all_valid(rows) {
            return None;
        }
        rows.chunks_exact(n)
            .find_map(|row| self.layout.check_row(row))
    }

    fn all_valid(&self, rows: &[f32]) -> bool {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked on the line above.
            return unsafe { self.all_valid_avx2(rows) };
        }
        self.all_valid_portable(rows)
    }

    /// [`Self::all_valid_portable`] compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn all_valid_avx2(&self, rows: &[f32]) -> bool {
        self.all_valid_portable(rows)
    }

    #[inline(always)]
    fn all_valid_portable(&self, rows: &[f32]) -> bool {
        let over = rows.chunks(self.limits.len()).fold(0u32, |over, chunk| {
            chunk
                .iter()
                .zip(&self.limits)
                .fold(over, |over, (v, &limit)| {
                    over | u32::from((v.to_bits() & MAGNITUDE) as i32 > limit)
                })
        });
        // Within magnitude 1, a flag must be ±0 or exactly 1.
        let (t, u) = (self.layout.terminated(), self.layout.truncated());
        let flag = |bits: u32| bits & MAGNITUDE == 0 || bits == ONE_BITS;
        let flags = rows
            .chunks_exact(self.layout.row_len())
            .fold(true, |ok, row| {
                ok & flag(row[t].to_bits()) & flag(row[u].to_bits())
            });
        over == 0 && flags
    }
}

/// One minibatch as tch tensors, reused across updates: the host-side staging vectors are
/// allocated once, and each sample makes exactly one tensor per field.
#[derive(Debug)]
pub struct Batch {
    /// Observations, `[B, obs_dim]`.
    pub state: Tensor,
    /// Actions in [-1, 1], `[B, act_dim]`.
    pub action: Tensor,
    /// Rewards, `[B, 1]`.
    pub reward: Tensor,
    /// Next observations, `[B, obs_dim]`.
    pub next_state: Tensor,
    /// 1 − terminated, `[B, 1]` (truncated transitions keep 1).
    pub not_done: Tensor,
    obs_dim: usize,
    act_dim: usize,
    batch_size: usize,
    device: Device,
    indices: Vec<usize>,
    buf_state: Vec<f32>,
    buf_action: Vec<f32>,
    buf_reward: Vec<f32>,
    buf_next_state: Vec<f32>,
    buf_not_done: Vec<f32>,
}

impl Batch {
    /// A zero-filled batch of `batch_size` transitions whose tensors live on `device`.
    ///
    /// # Panics
    /// If `batch_size` is zero.
    pub fn new(obs_dim: usize, act_dim: usize, batch_size: usize, device: Device) -> Self {
        assert!(batch_size > 0, "batch size must be at least 1");
        let mut b = Batch {
            state: Tensor::new(),
            action: Tensor::new(),
            reward: Tensor::new(),
            next_state: Tensor::new(),
            not_done: Tensor::new(),
            obs_dim,
            act_dim,
            batch_size,
            device,
            indices: vec![0; batch_size],
            buf_state: vec![0.0; batch_size * obs_dim],
            buf_action: vec![0.0; batch_size * act_dim],
            buf_reward: vec![0.0; batch_size],
            buf_next_state: vec![0.0; batch_size * obs_dim],
            buf_not_done: vec![0.0; batch_size],
        };
        b.upload();
        b
    }

    /// Transitions per batch.
    pub fn batch_size(&self) -> usize {
        self.batch_size
    }

    /// The storage slots of the last sample, in batch order.
    pub fn indices(&self) -> &[usize] {
        &self.indices
    }

    /// The device the tensors live on.
    pub fn device(&self) -> Device {
        self.device
    }

    fn upload(&mut self) {
        let (b, o, a) = (
            self.batch_size as i64,
            self.obs_dim as i64,
            self.act_dim as i64,
        );
        let dev = self.device;
        let make = |buf: &[f32], w: i64| Tensor::from_slice(buf).view([b, w]).to_device(dev);
        self.state = make(&self.buf_state, o);
        self.action = make(&self.buf_action, a);
        self.reward = make(&self.buf_reward, 1);
        self.next_state = make(&self.buf_next_state, o);
        self.not_done = make(&self.buf_not_done, 1);
    }
}

/// Checkpoint state (`--save-replay`): the stored rows, the write position, the push count and
/// the sampling RNG.
impl Checkpointable for ReplayBuffer {
    fn save_state(&self, w: &mut StateWriter, _with_replay: bool) {
        let (o, a) = (self.layout.obs_dim, self.layout.act_dim);
        w.u64("replay.capacity", self.capacity as u64);
        w.u64("replay.next", self.next as u64);
        w.u64("replay.len", self.len as u64);
        w.u64("replay.pushed", self.pushed);
        w.f32s("replay.obs", &self.obs[..self.len * o]);
        w.f32s("replay.action", &self.action[..self.len * a]);
        w.f32s("replay.reward", &self.reward[..self.len]);
        w.f32s("replay.next_obs", &self.next_obs[..self.len * o]);
        w.f32s("replay.terminated", &self.terminated[..self.len]);
        w.f32s("replay.truncated", &self.truncated[..self.len]);
        w.rng("replay.rng", &self.rng);
    }

    fn load_state(&mut self, r: &StateReader) -> Result<(), CheckpointLoadError> {
        let capacity = r.usize("replay.capacity")?;
        if capacity != self.capacity {
            return Err(CheckpointLoadError::Mismatch {
                name: "replay.capacity".into(),
                expected: self.capacity.to_string(),
                found: capacity.to_string(),
            });
        }
        let len = r.usize("replay.len")?;
        let next = r.usize("replay.next")?;
        if len > capacity || next >= capacity {
            return Err(CheckpointLoadError::Malformed(format!(
                "replay len {len} / next {next} do not fit capacity {capacity}"
            )));
        }
        let (o, a) = (self.layout.obs_dim, self.layout.act_dim);
        r.f32s_into("replay.obs", &mut self.obs[..len * o])?;
        r.f32s_into("replay.action", &mut self.action[..len * a])?;
        r.f32s_into("replay.reward", &mut self.reward[..len])?;
        r.f32s_into("replay.next_obs", &mut self.next_obs[..len * o])?;
        r.f32s_into("replay.terminated", &mut self.terminated[..len])?;
        r.f32s_into("replay.truncated", &mut self.truncated[..len])?;
        self.len = len;
        self.next = next;
        self.pushed = r.u64("replay.pushed")?;
        self.rng = r.rng("replay.rng")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A row for obs 2 / act 1 whose every field encodes `id`.
    fn row(id: usize, terminated: bool, truncated: bool) -> Vec<f32> {
        let l = RowLayout {
            obs_dim: 2,
            act_dim: 1,
        };
        let v = id as f32;
        let mut r = Vec::new();
        l.push(
            &mut r,
            &[v, v + 0.5],
            &[0.25],
            v * 10.0,
            &[v + 1.0, v + 1.5],
            terminated,
            truncated,
        );
        r
    }

    #[test]
    fn ring_overwrites_the_oldest_and_respects_capacity() {
        let mut rb = ReplayBuffer::new(2, 1, 3, 0);
        assert!(rb.is_empty());
        for id in 0..5 {
            rb.push_row(&row(id, false, false));
            assert!(rb.len() <= rb.capacity());
        }
        assert_eq!((rb.len(), rb.capacity(), rb.pushed()), (3, 3, 5));
        // Slots 0, 1 were overwritten by ids 3, 4; slot 2 still holds id 2.
        let ids: Vec<f32> = (0..3).map(|s| rb.slot(s).0[0]).collect();
        assert_eq!(ids, vec![3.0, 4.0, 2.0]);
        let (obs, act, rew, next, term, trunc) = rb.slot(1);
        assert_eq!(
            (obs, act, rew, next, term, trunc),
            (
                &[4.0, 4.5][..],
                &[0.25][..],
                40.0,
                &[5.0, 5.5][..],
                false,
                false
            )
        );
        rb.push_row(&row(5, false, false));
        assert_eq!(rb.slot(2).0[0], 5.0);
        assert_eq!(rb.len(), 3);
    }

    #[test]
    fn truncated_rows_bootstrap_and_terminated_rows_do_not() {
        let mut rb = ReplayBuffer::new(2, 1, 8, 1);
        rb.push_row(&row(0, true, false)); // terminated
        rb.push_row(&row(1, false, true)); // truncated (time limit)
        rb.push_row(&row(2, false, false)); // ordinary
        let mut b = Batch::new(2, 1, 3, Device::Cpu);
        rb.gather_indices(&[0, 1, 2], &mut b);
        assert_eq!(
            Vec::<f32>::try_from(b.not_done.flatten(0, -1)).unwrap(),
            vec![0.0, 1.0, 1.0]
        );
        assert_eq!(
            Vec::<f32>::try_from(b.reward.flatten(0, -1)).unwrap(),
            vec![0.0, 10.0, 20.0]
        );
        assert_eq!(b.state.size(), vec![3, 2]);
        assert_eq!(b.action.size(), vec![3, 1]);
        assert_eq!(b.not_done.size(), vec![3, 1]);
        let next: Vec<f32> = Vec::try_from(b.next_state.flatten(0, -1)).unwrap();
        assert_eq!(next, vec![1.0, 1.5, 2.0, 2.5, 3.0, 3.5]);
        assert!(rb.slot(1).5 && !rb.slot(1).4 && rb.slot(0).4);
    }

    #[test]
    fn samples_cover_indices_uniformly_and_match_the_stored_rows() {
        let n = 50;
        let mut rb = ReplayBuffer::new(2, 1, 100, 7);
        for id in 0..n {
            rb.push_row(&row(id, false, false));
        }
        let mut b = Batch::new(2, 1, 256, Device::Cpu);
        let mut counts = vec![0usize; n];
        let rounds = 200;
        for _ in 0..rounds {
            rb.sample(&mut b);
            let state: Vec<f32> = Vec::try_from(b.state.flatten(0, -1)).unwrap();
            for (k, &i) in b.indices().iter().enumerate() {
                assert!(i < n, "sampled an unfilled slot");
                assert_eq!(state[2 * k], i as f32, "batch row {k} is not slot {i}");
                counts[i] += 1;
            }
        }
        // 51,200 draws over 50 slots: 1,024 expected each, std ≈ 31.7. ±20% is > 6 std.
        let expected = (rounds * 256 / n) as f64;
        for (i, &c) in counts.iter().enumerate() {
            assert!(
                (c as f64 - expected).abs() < 0.2 * expected,
                "slot {i} drawn {c} times, expected ≈{expected}"
            );
        }
    }

    #[test]
    fn same_seed_same_samples() {
        let mut a = ReplayBuffer::new(2, 1, 10, 3);
        let mut c = ReplayBuffer::new(2, 1, 10, 3);
        let mut d = ReplayBuffer::new(2, 1, 10, 4);
        for id in 0..10 {
            for rb in [&mut a, &mut c, &mut d] {
                rb.push_row(&row(id, false, false));
            }
        }
        let (mut ba, mut bc, mut bd) = (
            Batch::new(2, 1, 32, Device::Cpu),
            Batch::new(2, 1, 32, Device::Cpu),
            Batch::new(2, 1, 32, Device::Cpu),
        );
        a.sample(&mut ba);
        c.sample(&mut bc);
        d.sample(&mut bd);
        assert_eq!(ba.indices(), bc.indices());
        assert_ne!(ba.indices(), bd.indices());
    }

    #[test]
    #[should_panic(expected = "row length")]
    fn wrong_row_length_panics() {
        let mut rb = ReplayBuffer::new(2, 1, 4, 0);
        rb.push_row(&[0.0; 5]);
    }

    #[test]
    fn pushing_a_block_equals_pushing_its_rows_one_by_one() {
        // Blocks that fit, that wrap the ring, and that are longer than it.
        for (capacity, first, block) in [(7, 2, 3), (7, 5, 4), (4, 1, 10), (3, 0, 3)] {
            let (mut one, mut blocks) = (
                ReplayBuffer::new(2, 1, capacity, 0),
                ReplayBuffer::new(2, 1, capacity, 0),
            );
            let rows: Vec<Vec<f32>> = (0..first + block)
                .map(|id| row(id, id % 3 == 0, id % 3 == 1))
                .collect();
            for r in &rows {
                one.push_row(r);
            }
            for r in &rows[..first] {
                blocks.push_row(r);
            }
            blocks.push_rows(&rows[first..].concat());
            assert_eq!(
                (blocks.len(), blocks.pushed(), blocks.next),
                (one.len(), one.pushed(), one.next)
            );
            for slot in 0..one.len() {
                assert_eq!(blocks.slot(slot), one.slot(slot), "capacity {capacity}");
            }
        }
    }

    #[test]
    fn a_batch_check_names_the_first_bad_row_as_check_row_does() {
        let special = [
            f32::NAN,
            -f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            -f32::MAX,
            1.0,
            -1.0,
            1.000_000_1,
            -1.000_000_1,
            0.5,
            2.0,
            0.0,
            -0.0,
            f32::from_bits(1),
            -f32::from_bits(1),
        ];
        // Row lengths 8, 11 and 28 (Hopper); batches shorter and longer than the limit table.
        for (obs_dim, act_dim) in [(2, 1), (3, 2), (11, 3)] {
            let l = RowLayout { obs_dim, act_dim };
            let check = RowCheck::new(l);
            let n = l.row_len();
            for rows in [0, 1, 9, 20] {
                let good: Vec<f32> = (0..rows)
                    .flat_map(|r| {
                        let mut row = Vec::new();
                        let v = r as f32 * 0.1;
                        let action = vec![-1.0 + 0.1 * r as f32; act_dim];
                        l.push(
                            &mut row,
                            &vec![v; obs_dim],
                            &action,
                            -v,
                            &vec![v; obs_dim],
                            r % 3 == 0,
                            r % 5 == 0,
                        );
                        row
                    })
                    .collect();
                assert_eq!(check.check(&good), None, "{rows} valid rows of {n}");
                for at in 0..good.len() {
                    for value in special {
                        let mut batch = good.clone();
                        batch[at] = value;
                        let expected = batch.chunks_exact(n).find_map(|row| l.check_row(row));
                        assert_eq!(
                            check.check(&batch),
                            expected,
                            "{value} at {at} of {rows} rows of {n}"
                        );
                        assert_eq!(
                            check.all_valid_portable(&batch),
                            expected.is_none(),
                            "portable path: {value} at {at} of {rows} rows of {n}"
                        );
                    }
                }
            }
        }
    }
}
