//! The random-policy and reference returns that normalise each task's scores.

use anyhow::{anyhow, bail, Result};
use serde::Serialize;

/// Random-policy and reference returns of one task: a score is normalised as
/// `(return − random) / (reference − random)`, so 0 is a random policy and 1 the reference.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TaskReference {
    /// The task.
    pub env: String,
    /// Mean return of the uniform random policy.
    pub random: f64,
    /// Where `random` comes from.
    pub random_source: String,
    /// Reference return.
    pub reference: f64,
    /// Where `reference` comes from.
    pub reference_source: String,
}

/// The default (random, reference) returns of sqt's tasks. Random-policy returns:
/// `sqt env-check --env NAME --policy random --seed 0 --episodes N`, run on this code (the
/// locomotion figures are the table of docs/calibration.md; pendulum −1216.4 ± 292.5 and
/// inverted-pendulum 5.03 ± 2.96 over 100 episodes; ant's mean moves with the seed, −38 at
/// seed 1000). Reference returns:
/// - MuJoCo locomotion: TD7 at 1M env steps, TD7 paper (Fujimoto et al. 2023, "For SALE",
///   arXiv 2306.02451) Table 1, on Gym MuJoCo v4: as given in the TD7 paper's Table 1
///   (there marked "recalled, not verified") and as the `seungju-k1m/sac-td3-td7` README quotes
///   the paper ("TD7(Paper)" column); not checked against the PDF itself;
/// - swimmer: neither paper has it; TD7 on Swimmer-v2 at 1M steps from the SQT raw-results
///   archive (mean of 5 seeds' final evaluations, `../shared/reference/peers.md`);
/// - inverted-pendulum: 1000, the maximum (1 per step for 1000 steps), which TD3 reaches (TD3
///   paper Table 1);
/// - pendulum: −150, the task's known best (TD3/SAC on Gymnasium Pendulum-v1 reach about
///   −140 to −150 over 200 steps).
pub fn default_references() -> Vec<TaskReference> {
    // (env, random, episodes of the env-check, reference, reference source)
    const TD7: &str = "TD7 paper Table 1, TD7 at 1M steps";
    let rows: [(&str, f64, u32, f64, &str); 8] = [
        (
            "pendulum",
            -1_216.4,
            100,
            -150.0,
            "the task's known best, about −150",
        ),
        (
            "inverted-pendulum",
            5.03,
            100,
            1_000.0,
            "the maximum, reached by TD3 (TD3 paper Table 1)",
        ),
        ("hopper", 17.3, 1000, 3_512.0, TD7),
        ("walker2d", 0.25, 1000, 6_097.0, TD7),
        ("half-cheetah", -310.0, 200, 17_434.0, TD7),
        (
            "swimmer",
            -0.06,
            300,
            127.7,
            "SQT raw results, TD7 on Swimmer-v2 at 1M steps; neither paper has swimmer",
        ),
        ("ant", -60.0, 200, 8_509.0, TD7),
        ("humanoid", 109.4, 1000, 7_429.0, TD7),
    ];
    rows.iter()
        .map(
            |&(env, random, episodes, reference, source)| TaskReference {
                env: env.to_owned(),
                random,
                random_source: format!("sqt env-check, {episodes} episodes"),
                reference,
                reference_source: source.to_owned(),
            },
        )
        .collect()
}

/// Parses `--reference ENV=RANDOM:REF`.
pub(crate) fn parse_reference(text: &str) -> Result<TaskReference> {
    let bad = || anyhow!("--reference {text}: expected ENV=RANDOM:REF, e.g. hopper=17.3:3512");
    let (env, numbers) = text.rsplit_once('=').ok_or_else(bad)?;
    let (random, reference) = numbers.split_once(':').ok_or_else(bad)?;
    let (random, reference): (f64, f64) = (
        random.trim().parse().map_err(|_| bad())?,
        reference.trim().parse().map_err(|_| bad())?,
    );
    if env.is_empty() || !random.is_finite() || !reference.is_finite() || random == reference {
        bail!("--reference {text}: needs an env name and two different finite returns");
    }
    Ok(TaskReference {
        env: env.to_owned(),
        random,
        random_source: "--reference".to_owned(),
        reference,
        reference_source: "--reference".to_owned(),
    })
}
