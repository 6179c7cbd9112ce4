//! The zenoh implementation of the transport traits, for actors on other machines
//! (`sqt-learner --listen`, `sqt-actor --connect`). Local actors keep iceoryx2's shared memory;
//! [`crate::LocalAndRemote`] serves both kinds to one learner.
//!
//! Key expressions, all under `sqt/<tag>` (the tag follows from the run key, so runs on one
//! zenoh network never meet), but the join:
//! - `sqt/join`: a queryable of the learner. An actor asks it with a join frame (its id,
//!   incarnation, a nonce and its sqt version); the learner answers with a welcome holding the
//!   run's config, or with the reason it refuses (a code that does not check under its key, an
//!   id out of range or taken, another sqt version).
//! - `up/K`: actor K's batches and reports, one stream so that a report never overtakes a
//!   batch sent before it. Congestion control `Block`: a learner whose buffer is full makes
//!   its actors wait, nothing is dropped.
//! - `down/K` and `policy`: the learner's commands to actor K and its policy broadcasts.
//! - `alive/learner` and `alive/actor/K/NONCE` (the nonce of the process's join): liveliness
//!   tokens. zenoh withdraws a token when its session's link closes (at once) or goes silent
//!   (after the lease), which is how each side notices the other has gone.
//!
//! The learner gives each admitted process its restart count: the one asked for, or one above
//! any its id had in the run, so a remote actor started again by hand draws new seeds.
//!
//! Every message is a frame ([`frame`]) sealed with the run key's code ([`key`]): a peer
//! without the key can neither join nor get a batch, report, command or policy accepted, and a
//! frame replayed or of an older incarnation is dropped. The key authenticates; zenoh's TLS
//! (`tls/` endpoints and certificates in a zenoh configuration file) also hides the traffic.
//! Bytes that are no zenoh link at all (a stranger's connection) are closed by zenoh before
//! any frame exists; the learner counts those connections too ([`refused_links`]).

mod actor;
mod broadcast;
mod frame;
mod key;
pub(crate) mod learner;
mod link;
mod refused_links;
mod uplink;

pub use actor::{Admission, ZenohActor, ZenohActorEndpoint};
pub use key::{KeyFileError, NewKeyFile, RunKey, KEY_FILE};
pub use learner::{RemoteCensus, ZenohLearner, ZenohLearnerEndpoint};
pub use link::{RemoteOpenError, ZenohLink};
pub(crate) use uplink::UplinkItem;

#[cfg(test)]
mod fuzz_tests;
#[cfg(test)]
mod tests;
