//! The table's pieces on made-up runs.

use sqt_common::{Algo, RunConfig};

use super::*;

#[test]
fn axes_leave_out_seed_resumable_and_operational_fields() {
    for f in [
        "seed",
        "checkpoint_every",
        "stop_at_return",
        "torch_threads",
        "actors",
    ] {
        assert!(!is_axis(f), "{f}");
    }
    for f in ["steps", "alpha", "tau", "sync", "eval_every", "precision"] {
        assert!(is_axis(f), "{f}");
    }
    // Every name in the lists is a real field.
    let fields = toml::Table::try_from(RunConfig::default()).unwrap();
    for f in OPERATIONAL_FIELDS {
        assert!(fields.contains_key(*f), "{f}");
    }
}

#[test]
fn cells_split_on_differing_fields_only_where_they_differ() {
    let base = RunConfig {
        env: "hopper".into(),
        algo: Algo::SqtTd7,
        ..RunConfig::default()
    };
    let configs = [
        RunConfig {
            seed: 1,
            ..base.clone()
        },
        RunConfig {
            seed: 2,
            torch_threads: 1,
            ..base.clone()
        },
        RunConfig {
            alpha: 0.5,
            ..base.clone()
        },
        RunConfig {
            env: "walker2d".into(),
            steps: 5,
            ..base.clone()
        },
        RunConfig {
            algo: Algo::Td3,
            seed: 3,
            ..base.clone()
        },
        RunConfig {
            algo: Algo::Td3,
            steps: 7,
            env: "walker2d".into(),
            ..base.clone()
        },
    ];
    let (labels, notes) = label_cells(&configs.iter().collect::<Vec<_>>());
    assert_eq!(
        labels,
        [
            "sqt-td7,alpha=1.0",
            "sqt-td7,alpha=1.0",
            "sqt-td7,alpha=0.5",
            "sqt-td7,alpha=1.0",
            "td3",
            "td3"
        ]
    );
    assert_eq!(
        notes,
        ["not pooled: runs of sqt-td7 differ in alpha (on hopper), so each value is a cell of its own"]
    );
}

#[test]
fn nominal_steps_snap_free_running_evaluations() {
    assert_eq!(nominal_step(5_032, 5_000), 5_000);
    assert_eq!(nominal_step(5_000, 5_000), 5_000);
    assert_eq!(nominal_step(1_000, 300), 1_000);
    assert_eq!(nominal_step(0, 200), 0);
}

#[test]
fn numbers_and_references_format_and_parse() {
    assert_eq!(fmt_num(3512.0, 1), "3,512.0");
    assert_eq!(fmt_num(-1234567.25, 2), "−1,234,567.25");
    assert_eq!(fmt_num(-0.0001, 1), "0.0");
    assert_eq!(fmt_num(f64::NAN, 1), "—");
    assert_eq!(fmt_num(999.96, 1), "1,000.0");
    assert_eq!(fmt_plain(3512.0), "3,512");
    assert_eq!(fmt_plain(-1226.6), "−1,226.6");
    assert_eq!(fmt_plain(0.25), "0.25");
    assert_eq!(short_steps(50_000), "50k");
    assert_eq!(short_steps(1_500_000), "1.5M");
    assert_eq!(short_steps(1_234), "1234");
    let r = parse_reference("pendulum=-1200:-150").unwrap();
    assert_eq!((r.random, r.reference), (-1200.0, -150.0));
    let r = parse_reference("mjcf:a=b.toml=0:10").unwrap();
    assert_eq!(r.env, "mjcf:a=b.toml");
    assert!(parse_reference("hopper=1").is_err());
    assert!(parse_reference("hopper=1:1").is_err());
    let defaults = default_references();
    assert!(defaults.iter().all(|r| r.reference > r.random));
}
