use super::checks::TOML_INTEGER_MAX;
use super::*;

#[test]
fn toml_round_trip_keeps_every_field() {
    let c = RunConfig {
        stop_at_return: Some(-250.0),
        start_steps: Some(7),
        algo: Algo::Ddpg,
        penalty: Some(Penalty::Sqta),
        penalty_placement: PenaltyPlacement::Inside,
        clip_order: ClipOrder::PenaltyThenClip,
        ensemble: 4,
        alpha: 0.25,
        penalty_start: 100_000,
        target_interval: 100,
        lap_alpha: 0.6,
        lap_min_priority: 2.0,
        zs_dim: 64,
        encoder_lr: 1e-3,
        ..RunConfig::default()
    };
    let back = RunConfig::from_toml_str(&c.to_toml()).unwrap();
    assert_eq!(back, c);
}

#[test]
fn a_renamed_field_still_reads_under_its_old_name() {
    // `publish_every` was `policy_every`: saved configs keep working, and are written anew.
    let c = RunConfig::from_toml_str("policy_every = 4").unwrap();
    assert_eq!(c.publish_every, 4);
    assert!(c.to_toml().contains("publish_every = 4"), "{}", c.to_toml());
    let err = RunConfig::from_toml_str("policy_every = 4\npublish_every = 2").unwrap_err();
    assert!(err.contains("publish_every"), "{err}");
}

#[test]
fn unknown_and_mistyped_fields_are_refused_with_their_name() {
    let err = RunConfig::from_toml_str("stepz = 10").unwrap_err();
    assert!(err.contains("unknown field `stepz`"), "{err}");
    let err = RunConfig::from_toml_str("steps = \"many\"").unwrap_err();
    assert!(err.contains("steps"), "{err}");
    let err = RunConfig::from_toml_str("steps = -5").unwrap_err();
    assert!(err.contains("steps"), "{err}");
    let err = RunConfig::from_toml_str("algo = \"sac\"").unwrap_err();
    assert!(err.contains("sac"), "{err}");
    let err = RunConfig::from_toml_str("steps = = 3").unwrap_err();
    assert!(err.contains("line 1"), "{err}");
}

#[test]
fn several_envs_per_actor_are_refused_where_credits_cannot_follow_them() {
    let several = RunConfig {
        envs_per_actor: 3,
        ..RunConfig::default()
    };
    several.validate().unwrap();
    for (c, needle) in [
        (
            RunConfig {
                sync: true,
                ..several.clone()
            },
            "--sync",
        ),
        (
            RunConfig {
                algo: Algo::Td7,
                ..several.clone()
            },
            "use-checkpoints",
        ),
    ] {
        let err = c.validate().unwrap_err().to_string();
        assert!(
            err.contains("envs_per_actor") && err.contains(needle),
            "{err}"
        );
    }
    RunConfig {
        algo: Algo::SqtTd7,
        use_checkpoints: false,
        ..several
    }
    .validate()
    .unwrap();
}

#[test]
fn validate_names_the_bad_field() {
    let c = RunConfig {
        batch_size: 0,
        ..RunConfig::default()
    };
    let err = c.validate().unwrap_err().to_string();
    assert!(
        err.contains("batch_size") && err.contains("at least 1"),
        "{err}"
    );
    let c = RunConfig {
        steps: 0,
        ..RunConfig::default()
    };
    assert!(c.validate().unwrap_err().to_string().contains("`steps`"));
    let c = RunConfig {
        discount: 1.5,
        ..RunConfig::default()
    };
    assert!(c.validate().unwrap_err().to_string().contains("discount"));
    assert!(RunConfig::default().validate().is_ok());
}

#[test]
fn checks_of_the_flags_also_hold_for_files() {
    // Fields whose flag refuses 0 refuse it from a file too (`checkpoint_every` = 0 once
    // divided by zero in the learner).
    for field in ["checkpoint_every", "checkpoint_max_episodes"] {
        let c = RunConfig::from_toml_str(&format!("{field} = 0")).unwrap();
        let err = c.validate().unwrap_err().to_string();
        assert!(
            err.contains(&format!("`{field}` = 0")) && err.contains("at least 1"),
            "{err}"
        );
    }
}

#[test]
fn integers_config_toml_cannot_hold_are_refused_with_their_field() {
    for (c, field) in [
        (
            RunConfig {
                steps: u64::MAX,
                ..RunConfig::default()
            },
            "steps",
        ),
        (
            RunConfig {
                seed: TOML_INTEGER_MAX + 1,
                ..RunConfig::default()
            },
            "seed",
        ),
        (
            RunConfig {
                start_steps: Some(u64::MAX),
                ..RunConfig::default()
            },
            "start_steps",
        ),
    ] {
        let err = c.validate().unwrap_err().to_string();
        assert!(
            err.contains(&format!("`{field}`")) && err.contains("at most 9223372036854775807"),
            "{err}"
        );
    }
    let largest = RunConfig {
        seed: TOML_INTEGER_MAX,
        ..RunConfig::default()
    };
    largest.validate().unwrap();
    assert_eq!(
        RunConfig::from_toml_str(&largest.to_toml()).unwrap(),
        largest
    );
}

#[test]
fn a_batch_larger_than_the_replay_ever_holds_is_refused() {
    let c = RunConfig {
        steps: 1500,
        batch_size: 200_000,
        ..RunConfig::default()
    };
    let err = c.validate().unwrap_err().to_string();
    assert!(
        err.contains("`batch_size` = 200000")
            && err.contains("`steps` = 1500")
            && err.contains("--batch-size 1500 or less"),
        "{err}"
    );
    let c = RunConfig {
        replay_capacity: 100,
        batch_size: 101,
        ..RunConfig::default()
    };
    let err = c.validate().unwrap_err().to_string();
    assert!(
        err.contains("`replay_capacity` = 100") && err.contains("--replay-capacity"),
        "{err}"
    );
    RunConfig {
        replay_capacity: 100,
        batch_size: 100,
        ..RunConfig::default()
    }
    .validate()
    .unwrap();
}

#[test]
fn new_algo_and_sqt_names_parse_from_toml() {
    let c = RunConfig::from_toml_str(
        "algo = \"sqt-td7\"\npenalty = \"sqta\"\npenalty_placement = \"inside\"\n\
         clip_order = \"penalty-then-clip\"\nensemble = 5\nalpha = 0.5",
    )
    .unwrap();
    assert_eq!(c.algo, Algo::SqtTd7);
    assert_eq!(c.penalty, Some(Penalty::Sqta));
    assert_eq!(c.penalty_placement, PenaltyPlacement::Inside);
    assert_eq!(c.clip_order, ClipOrder::PenaltyThenClip);
    assert_eq!((c.ensemble, c.alpha), (5, 0.5));
    for (name, algo) in [
        ("ddpg", Algo::Ddpg),
        ("td3", Algo::Td3),
        ("td7", Algo::Td7),
        ("sqt-td7", Algo::SqtTd7),
        ("sqt-td3", Algo::SqtTd3),
    ] {
        let c = RunConfig::from_toml_str(&format!("algo = \"{name}\"")).unwrap();
        assert_eq!(c.algo, algo);
        assert_eq!(algo.name(), name);
        let back = RunConfig::from_toml_str(&c.to_toml()).unwrap();
        assert_eq!(back, c);
    }
    let c = RunConfig {
        penalty: Some(Penalty::None),
        clip_order: ClipOrder::PenaltyThenClip,
        ..RunConfig::default()
    };
    assert_eq!(RunConfig::from_toml_str(&c.to_toml()).unwrap(), c);
    let err = RunConfig::from_toml_str("penalty = \"std\"").unwrap_err();
    assert!(err.contains("std"), "{err}");
}

#[test]
#[cfg(feature = "cli")]
fn cli_flags_use_the_kebab_case_names() {
    use clap::Parser;
    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        overrides: RunConfigOverrides,
    }
    let cli = Cli::try_parse_from([
        "sqt",
        "--algo",
        "sqt-td3",
        "--penalty",
        "none",
        "--penalty-placement",
        "inside",
        "--clip-order",
        "penalty-then-clip",
        "--ensemble",
        "3",
        "--penalty-start",
        "100000",
        "--lap-alpha",
        "0.5",
    ])
    .unwrap();
    let mut c = RunConfig::default();
    cli.overrides.apply(&mut c);
    assert_eq!(c.algo, Algo::SqtTd3);
    assert_eq!(c.penalty, Some(Penalty::None));
    assert_eq!(c.penalty_placement, PenaltyPlacement::Inside);
    assert_eq!(c.clip_order, ClipOrder::PenaltyThenClip);
    assert_eq!(
        (c.ensemble, c.penalty_start, c.lap_alpha),
        (3, 100_000, 0.5)
    );
    assert!(Cli::try_parse_from(["sqt", "--ensemble", "0"]).is_err());
    assert!(Cli::try_parse_from(["sqt", "--algo", "td4"]).is_err());
    for flag in ["--publish-every", "--policy-every"] {
        let cli = Cli::try_parse_from(["sqt", flag, "4"]).unwrap();
        let mut c = RunConfig::default();
        cli.overrides.apply(&mut c);
        assert_eq!(c.publish_every, 4, "{flag}");
    }
}

#[test]
fn sqt_alpha_outside_0_1_is_refused() {
    for bad in [1.5, -0.1, f64::NAN, f64::INFINITY] {
        let c = RunConfig {
            algo: Algo::SqtTd7,
            alpha: bad,
            ..RunConfig::default()
        };
        let err = c.validate().unwrap_err().to_string();
        assert!(
            err.contains("`alpha`") && err.contains("[0, 1]") && err.contains("lap_alpha"),
            "{err}"
        );
    }
    for ok in [0.0, 0.1, 1.0] {
        let c = RunConfig {
            algo: Algo::SqtTd7,
            alpha: ok,
            ..RunConfig::default()
        };
        assert!(c.validate().is_ok(), "alpha {ok}");
    }
}

#[test]
fn a_penalty_needs_two_heads() {
    let one_head = |algo, penalty| RunConfig {
        algo,
        penalty,
        ensemble: 1,
        ..RunConfig::default()
    };
    for c in [
        one_head(Algo::SqtTd7, None),
        one_head(Algo::SqtTd3, Some(Penalty::Sqta)),
        one_head(Algo::Td3, Some(Penalty::Sqt)),
        one_head(Algo::Td7, Some(Penalty::Sqt)),
        one_head(Algo::Ddpg, Some(Penalty::Sqt)),
    ] {
        let err = c.validate().unwrap_err().to_string();
        assert!(
            err.contains("`ensemble` = 1")
                && err.contains("std of one head is undefined")
                && err.contains("--ensemble 2 or more"),
            "{err}"
        );
    }
    // Without a penalty one head is fine; td3 / ddpg ignore `ensemble` then.
    for c in [
        one_head(Algo::SqtTd7, Some(Penalty::None)),
        one_head(Algo::Td7, None),
        one_head(Algo::Td3, None),
        one_head(Algo::Ddpg, None),
    ] {
        assert!(c.validate().is_ok(), "{:?}", c.algo);
    }
    let zero = RunConfig {
        algo: Algo::Td7,
        ensemble: 0,
        penalty: Some(Penalty::None),
        ..RunConfig::default()
    };
    let err = zero.validate().unwrap_err().to_string();
    assert!(
        err.contains("ensemble") && err.contains("at least 1"),
        "{err}"
    );
}

#[test]
fn td7_fields_are_range_checked() {
    for (c, field) in [
        (
            RunConfig {
                target_interval: 0,
                ..RunConfig::default()
            },
            "target_interval",
        ),
        (
            RunConfig {
                lap_alpha: -1.0,
                ..RunConfig::default()
            },
            "lap_alpha",
        ),
        (
            RunConfig {
                lap_min_priority: 0.0,
                ..RunConfig::default()
            },
            "lap_min_priority",
        ),
        (
            RunConfig {
                zs_dim: 0,
                ..RunConfig::default()
            },
            "zs_dim",
        ),
        (
            RunConfig {
                encoder_lr: f64::NAN,
                ..RunConfig::default()
            },
            "encoder_lr",
        ),
    ] {
        let err = c.validate().unwrap_err().to_string();
        assert!(err.contains(&format!("`{field}`")), "{err}");
    }
}

#[test]
fn penalty_and_heads_resolve_from_the_algo() {
    let with = |algo, penalty, ensemble| RunConfig {
        algo,
        penalty,
        ensemble,
        ..RunConfig::default()
    };
    assert_eq!(with(Algo::SqtTd7, None, 2).resolved_penalty(), Penalty::Sqt);
    assert_eq!(with(Algo::SqtTd3, None, 2).resolved_penalty(), Penalty::Sqt);
    assert_eq!(with(Algo::Td7, None, 2).resolved_penalty(), Penalty::None);
    assert_eq!(with(Algo::Td3, None, 2).resolved_penalty(), Penalty::None);
    assert_eq!(
        with(Algo::SqtTd7, Some(Penalty::None), 2).resolved_penalty(),
        Penalty::None
    );
    assert_eq!(
        with(Algo::Td7, Some(Penalty::Sqta), 2).resolved_penalty(),
        Penalty::Sqta
    );
    assert_eq!(with(Algo::Td3, None, 5).critic_heads(), 2);
    assert_eq!(with(Algo::Ddpg, None, 5).critic_heads(), 1);
    assert_eq!(with(Algo::Td3, Some(Penalty::Sqt), 5).critic_heads(), 5);
    assert_eq!(with(Algo::SqtTd3, None, 5).critic_heads(), 5);
    assert_eq!(with(Algo::Td7, None, 3).critic_heads(), 3);
    assert_eq!(with(Algo::SqtTd7, None, 4).critic_heads(), 4);
}

#[test]
fn td7_algos_export_the_td7_policy_layout() {
    let c = RunConfig {
        algo: Algo::SqtTd7,
        ..RunConfig::default()
    };
    assert_eq!(
        c.policy_layout(17, 6),
        PolicyLayout::Td7 {
            obs_dim: 17,
            act_dim: 6,
            hidden: 256,
            zs_dim: 256
        }
    );
    let c = RunConfig {
        algo: Algo::SqtTd3,
        ..RunConfig::default()
    };
    assert_eq!(c.policy_layout(3, 1), PolicyLayout::mlp(3, &[256, 256], 1));
}

#[test]
#[cfg(feature = "cli")]
fn positive_parsers_explain_themselves() {
    assert_eq!(parse_positive_u64("12"), Ok(12));
    assert!(parse_positive_u64("0").unwrap_err().contains("positive"));
    assert!(parse_positive_u64("-3").unwrap_err().contains("positive"));
    assert!(parse_positive_u64("x")
        .unwrap_err()
        .contains("not an integer"));
    // Too large says so, beyond TOML's integers, u64 and i128 alike, with the limit.
    for big in [
        "9223372036854775808",
        "18446744073709551615",
        "18446744073709551616",
        "99999999999999999999999",
        &"9".repeat(60),
    ] {
        let e = parse_positive_u64(big).unwrap_err();
        assert!(
            e.contains("is too large") && e.contains("at most 9223372036854775807"),
            "{e}"
        );
    }
    assert_eq!(parse_positive_u32("4294967295"), Ok(u32::MAX));
    assert!(parse_positive_u32("4294967296")
        .unwrap_err()
        .contains("at most 4294967295"));
}
