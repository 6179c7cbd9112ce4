//! Replay: the transitions the learner trains on and how batches are drawn from them.
//!
//! - `buffer.rs`: [`ReplayBuffer`], the ring of transitions with uniform sampling (DDPG, TD3)
//!   into a reusable [`Batch`], and [`RowCheck`], the validation of incoming rows;
//! - `lap.rs`: [`LapSampler`], TD7's loss-adjusted prioritised sampling over the buffer, and
//!   the [`lap_huber`] loss;
//! - `sum_tree.rs`: [`SumTree`], the proportional-sampling structure under LAP.

mod buffer;
mod lap;
mod sum_tree;

pub use buffer::{Batch, ReplayBuffer, RowCheck};
pub use lap::{lap_huber, LapSampler};
pub use sum_tree::SumTree;
