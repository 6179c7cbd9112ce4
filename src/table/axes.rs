//! Which config fields split runs into cells.

use sqt_common::RESUMABLE_FIELDS;

/// Config fields that never split runs into separate cells: they decide how a run is executed,
/// saved or stopped, not what it learns. Besides these, `seed` (the runs of a cell are its
/// seeds) and every field of [`RESUMABLE_FIELDS`] except `steps` (which may change on resume)
/// are ignored; see [`is_axis`]. Every other field that differs between two runs of the same env
/// and algo puts them in different cells.
///
/// - `single_process`, `actors`, `envs_per_actor`, `max_actor_restarts`: process layout and
///   supervision (the rate limiter holds the updates per env step either way);
/// - `transitions_per_batch`, `publish_every`: transport batching and weight broadcasts;
/// - `torch_threads`, `torch_interop_threads`, `device`: where and on how many threads the
///   same arithmetic runs.
///
/// Kept as axes, among others: `sync` (one update per step exactly against ±`rate_tolerance`),
/// `precision` (bf16 products change the arithmetic), `eval_every` and `eval_episodes` (they
/// change the measure: more evaluations give a higher best).
pub const OPERATIONAL_FIELDS: &[&str] = &[
    "single_process",
    "actors",
    "envs_per_actor",
    "max_actor_restarts",
    "transitions_per_batch",
    "publish_every",
    "torch_threads",
    "torch_interop_threads",
    "device",
];

/// Whether a config field splits runs into cells: not `seed`, not a [`RESUMABLE_FIELDS`] entry
/// other than `steps`, not one of [`OPERATIONAL_FIELDS`], and not `env` or `algo` (which are
/// the cell's own coordinates).
pub fn is_axis(field: &str) -> bool {
    !(matches!(field, "seed" | "env" | "algo")
        || (RESUMABLE_FIELDS.contains(&field) && field != "steps")
        || OPERATIONAL_FIELDS.contains(&field))
}

/// Every config field that does not split cells (`seed`, `env`, `algo` aside), for messages.
pub const NOT_AXES: &str =
    "seed, the resumable fields but steps, and the operational fields (OPERATIONAL_FIELDS)";
