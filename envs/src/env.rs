//! The one interface every task implements.

use sqt_common::EnvSpec;

/// What one env step returns.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    /// Observation after the step.
    pub obs: Vec<f32>,
    /// Reward for the transition.
    pub reward: f32,
    /// The episode reached a terminal state (no bootstrapping through it).
    pub terminated: bool,
    /// The episode hit its time limit (bootstrapping continues through it).
    pub truncated: bool,
}

/// An action `step` cannot take.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StepError {
    /// The action vector has the wrong length.
    #[error("{env}: action has {got} values but the action space has {expected} dimensions")]
    WrongActionDim {
        /// Task name.
        env: String,
        /// Action dimensions of the task.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// An action component is NaN or infinite.
    #[error("{env}: action component {index} is {value}, not a finite number")]
    NonFiniteAction {
        /// Task name.
        env: String,
        /// Which component.
        index: usize,
        /// Its value.
        value: f32,
    },
    /// `step` was called before `reset`, or after the episode ended.
    #[error("{env}: step called on an episode that has ended or never started; call reset first")]
    NeedsReset {
        /// Task name.
        env: String,
    },
}

/// A continuous-control task with Gymnasium semantics.
///
/// Actions are in the task's own units (see [`EnvSpec::action_low`]/`action_high`); values
/// outside the bounds are clipped, as MuJoCo clips `ctrl` to `ctrlrange`.
pub trait Env: Send {
    /// The task's static description.
    fn spec(&self) -> &EnvSpec;

    /// Starts a new episode whose initial state is drawn from `seed` alone, and returns the
    /// first observation. The same seed always gives the same initial state.
    fn reset(&mut self, seed: u64) -> Vec<f32>;

    /// Advances one env step (the task's frame skip of physics steps).
    ///
    /// # Errors
    /// [`StepError`] for an action of the wrong length, a NaN or infinite component, or a step
    /// without a live episode. The env's state is untouched by a refused action.
    fn step(&mut self, action: &[f32]) -> Result<Step, StepError>;
}

/// Checks an action against a spec: the shared part of every [`Env::step`].
///
/// # Errors
/// [`StepError::WrongActionDim`] or [`StepError::NonFiniteAction`].
pub fn check_action(spec: &EnvSpec, action: &[f32]) -> Result<(), StepError> {
    if action.len() != spec.act_dim {
        return Err(StepError::WrongActionDim {
            env: spec.name.clone(),
            expected: spec.act_dim,
            got: action.len(),
        });
    }
    if let Some((index, &value)) = action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(StepError::NonFiniteAction {
            env: spec.name.clone(),
            index,
            value,
        });
    }
    Ok(())
}
