//! The serve command's flags: help and env vars, the drift rule they pick, the connection cap.

use super::*;
use crate::model::reuse::{DriftMetric, DriftPolicy, DriftRule};
use clap::Args;

#[test]
fn every_serve_flag_has_help_and_an_env_var() {
    let cmd = ServeArgs::augment_args(clap::Command::new("serve"));
    let mut flags = 0;
    for arg in cmd.get_arguments() {
        let name = arg.get_id().as_str();
        assert!(
            arg.get_help()
                .is_some_and(|h| !h.to_string().trim().is_empty()),
            "--{name} shows nothing in --help"
        );
        assert!(arg.get_env().is_some(), "--{name} has no env var");
        flags += 1;
    }
    assert!(flags >= 28, "only {flags} flags seen");
}

#[test]
fn prefix_reuse_gets_the_drift_rule_unless_told_otherwise() {
    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        serve: ServeArgs,
    }
    let drift = |args: &[&str]| {
        let cli = <Cli as clap::Parser>::try_parse_from(["serve"].iter().chain(args))?;
        let reuse = cli.serve.engine_config().unwrap().defaults.reuse.unwrap();
        Ok::<_, clap::Error>((reuse.drift, reuse.drift_rule()))
    };
    let rule = DriftPolicy::PREFIX_REUSE_RULE;
    assert_eq!(
        drift(&["--llm-reuse"]).unwrap(),
        (DriftPolicy::WithPrefixReuse(rule), Some(rule))
    );
    // Scoped to prefix reuse: ViT reuse alone checks nothing.
    assert_eq!(drift(&[]).unwrap(), (DriftPolicy::default(), None));
    assert_eq!(
        drift(&["--llm-reuse", "--no-drift-rule"]).unwrap(),
        (DriftPolicy::Off, None)
    );
    let key = DriftRule {
        metric: DriftMetric::KeyCosine,
        threshold: 0.05,
    };
    assert_eq!(
        drift(&["--drift-threshold", "0.05", "--drift-metric", "key-cosine"]).unwrap(),
        (DriftPolicy::Always(key), Some(key))
    );
    // A metric without a threshold, or a threshold with the rule off, is refused.
    assert!(drift(&["--drift-metric", "key-cosine"]).is_err());
    assert!(drift(&["--no-drift-rule", "--drift-threshold", "0.5"]).is_err());
}

#[test]
fn the_connection_cap_fits_the_open_file_limit() {
    let limits = |max_connections| ConnLimits {
        header_read_timeout: Duration::from_secs(10),
        idle_timeout: Duration::from_secs(60),
        body_read_timeout: Duration::from_secs(30),
        max_body_bytes: 16 << 20,
        max_connections,
    };
    let fit = |cap, files| fit_open_files(limits(cap), files).max_connections;
    assert_eq!(fit(1024, 1 << 20), 1024, "room to spare: unchanged");
    assert_eq!(fit(1024, 1024), 480, "(1024 - 64) / 2 listeners");
    assert_eq!(fit(480, 1024), 480);
    assert_eq!(fit(1024, 10), 1, "never below one");
}

#[cfg(unix)]
#[test]
fn the_open_file_soft_limit_is_raised_to_the_hard_limit() {
    let limit = raise_open_file_limit();
    let (soft, hard) = rlimit::getrlimit(rlimit::Resource::NOFILE).unwrap();
    assert_eq!(soft, limit);
    // macOS caps the soft limit below an unlimited hard one; elsewhere it is the hard.
    if cfg!(target_os = "linux") {
        assert_eq!(soft, hard);
    }
}
