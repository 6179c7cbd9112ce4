//! sqt-learner: the learner side of sqt — the replay buffer, the tch networks (the MLP actor and
//! the batched critic ensemble), and the agents (TD3 and OurDDPG) behind one [`Agent`] trait.
//!
//! Everything here runs on libtorch through tch; the actors never link it and read the policy
//! through [`Agent::policy_weights`] in [`sqt_common::PolicyLayout`]'s flat format.
#![warn(missing_docs)]

mod agent;
mod ensemble;
mod nets;
mod replay;
mod td3;

pub use agent::{
    build_agent, ensure_intra_threads, torch_threads, Agent, AgentBuildError, TorchThreads,
    UpdateMetrics, AGENT_SEED_STREAM,
};
pub use ensemble::{EnsembleCritic, EnsembleLinear};
pub use nets::{
    detached_copies, polyak_update, pytorch_linear_bound, pytorch_linear_init, set_requires_grad,
    uniform_tensor, MlpActor,
};
pub use replay::{Batch, ReplayBuffer};
pub use td3::{bootstrap_target, smoothed_target_action, Td3, Td3Mode};

mod run;
pub use run::{run_learner, LearnerError, LearnerEvent, LearnerOutcome};
