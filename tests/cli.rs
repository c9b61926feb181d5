//! The `vla-serve` binary's subcommands, run as a user runs them, on the `tiny` preset.

use std::process::Command;

fn vla_serve() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vla-serve"))
}

/// The permission bits of `path`.
#[cfg(unix)]
fn mode(path: &std::path::Path) -> u32 {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(path).unwrap().permissions().mode() & 0o777
}

/// The mode `File::create` gives a new file in `dir` (0666 less the umask): what a file
/// other users (a server in a container) may read gets.
#[cfg(unix)]
fn created_mode(dir: &std::path::Path) -> u32 {
    let probe = dir.join(".probe");
    std::fs::File::create(&probe).unwrap();
    let m = mode(&probe);
    std::fs::remove_file(probe).unwrap();
    m
}

#[test]
fn bench_writes_the_ablation_table_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let out = vla_serve()
        .args([
            "bench", "--model", "tiny", "--acts", "4", "--warmup", "1", "--json",
        ])
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    for row in [
        "baseline",
        "reuse-attention",
        "reuse-layer",
        "two-step",
        "both-attention",
        "both-layer",
        "both-attention-llm",
        "both-layer-llm",
    ] {
        assert!(
            stdout.contains(&format!("| {row} |")),
            "{row} missing:\n{stdout}"
        );
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(report["preset"], "tiny");
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 8);
    assert!(rows[7]["llm_reuse_ms"].as_f64().is_some());
    assert!(stdout.contains("gemm kernel") && stdout.contains("expert_mlp"));
    assert!(rows.iter().all(|r| r["total_ms"].as_f64().unwrap() > 0.0));
    assert!(rows[0]["vit_full_ms"].as_f64().is_some() && rows[0]["vit_reuse_ms"].is_null());
    assert!(rows[1]["vit_reuse_ms"].as_f64().is_some());
}

#[test]
fn calibrate_writes_an_adaptor_that_bench_uses() {
    let dir = tempfile::tempdir().unwrap();
    let adaptor = dir.path().join("adaptor.safetensors");
    let out = vla_serve()
        .args([
            "calibrate",
            "--model",
            "tiny",
            "--samples",
            "12",
            "--holdout",
            "4",
            "--epochs",
            "20",
            "--out",
        ])
        .arg(&adaptor)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert!(
        stdout.contains("two-step (fitted)") && stdout.contains("euler-4"),
        "{stdout}"
    );
    assert!(adaptor.exists());
    #[cfg(unix)]
    assert_eq!(mode(&adaptor), created_mode(dir.path()));

    let out = vla_serve()
        .args([
            "bench",
            "--model",
            "tiny",
            "--acts",
            "2",
            "--warmup",
            "0",
            "--rows",
            "two-step",
            "--adaptor",
        ])
        .arg(&adaptor)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8(out.stdout)
        .unwrap()
        .contains("adaptor fitted"));

    // The options' old names still work: `--adapter`, and bench's `--rho` (now
    // `--reuse-rho`, as in `serve`).
    let out = vla_serve()
        .args(["bench", "--model", "tiny", "--acts", "2", "--warmup", "0"])
        .args(["--rows", "two-step", "--rho", "0.3", "--adapter"])
        .arg(&adaptor)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("adaptor fitted"),
        "{stdout}"
    );
    assert!(stdout.contains("rho 0.3"), "{stdout}");
}

#[test]
fn calibrate_rtc_fits_on_guided_samples_and_validates_the_adaptor() {
    let dir = tempfile::tempdir().unwrap();
    let adaptor = dir.path().join("adaptor.safetensors");
    let json = dir.path().join("rtc.json");
    let calibrate = |extra: &[&str]| {
        let out = vla_serve()
            .args([
                "calibrate",
                "--model",
                "tiny",
                // Enough samples and steps for the fit to beat plain two-step on the
                // held-out samples (fewer fail: a worse fit is not written).
                "--samples",
                "16",
                "--holdout",
                "4",
                "--epochs",
                "60",
                "--rtc",
                "--json",
            ])
            .arg(&json)
            .args(extra)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let table: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        (String::from_utf8(out.stdout).unwrap(), table)
    };
    let (stdout, fitted) = calibrate(&["--out", adaptor.to_str().unwrap()]);
    for text in [
        "| unguided mean rel. L2 |",
        "| guided mean rel. L2 |",
        "| two-step (fit unguided) |",
        "| two-step (fit guided) |",
        "| two-step (fit guided, no fade) |",
        "| euler-10 (teacher) |",
        "written: fit ",
        "adaptor (hidden",
    ] {
        assert!(stdout.contains(text), "{text} missing:\n{stdout}");
    }
    assert!(adaptor.exists());
    let (stdout, validated) = calibrate(&["--validate", adaptor.to_str().unwrap()]);
    assert!(
        stdout.contains("| two-step (given adaptor) |") && !stdout.contains("adaptor (hidden"),
        "{stdout}"
    );
    // The written fit's rows: fit unguided at 1 and 2, fit guided at 3 and 4.
    let at = match fitted["written"].as_str() {
        Some("fit unguided") => 1,
        Some("fit guided") => 3,
        other => panic!("written: {other:?}"),
    };
    for (row, of) in [(1, at), (2, at + 1)] {
        assert_eq!(
            validated["rows"][row]["guided_mean"],
            fitted["rows"][of]["guided_mean"]
        );
    }
    assert_eq!(validated["held_out_samples"], 4);
}

#[test]
fn bad_model_and_options_fail_with_a_message() {
    let out = vla_serve()
        .args(["bench", "--model", "/no/such/model", "--acts", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("neither a preset"));
    let out = vla_serve()
        .args(["bench", "--model", "tiny", "--acts", "1", "--rho", "1.5"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("rho"));
    for (device, says) in [
        ("gpu", "expected auto, cpu, cuda or cuda:N"),
        ("cuda:0", "CUDA"),
    ] {
        let out = vla_serve()
            .args([
                "bench", "--model", "tiny", "--acts", "1", "--device", device,
            ])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        let stdout = String::from_utf8_lossy(&out.stdout);
        // A CUDA build on a machine with a GPU opens cuda:0 and benches on it; anywhere
        // else the option must fail and say why.
        if device == "cuda:0" && cfg!(feature = "cuda") && out.status.success() {
            assert!(
                stdout.contains("Device cuda"),
                "--device cuda:0 ran: {stdout}"
            );
        } else {
            assert!(!out.status.success(), "--device {device}");
            assert!(stderr.contains(says), "--device {device}: {stderr}");
        }
    }
}

#[test]
fn bench_runs_a_lerobot_directory_given_its_tokenizer() {
    let fixtures = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/lerobot");
    let model = format!("{fixtures}/pi05");
    let out = vla_serve()
        .args(["bench", "--model", &model, "--acts", "1", "--warmup", "0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("google/paligemma-3b-pt-224") && err.contains("--tokenizer"),
        "{err}"
    );
    let out = vla_serve()
        .args(["bench", "--model", &model, "--acts", "2", "--warmup", "0"])
        .args(["--rows", "baseline", "--tokenizer"])
        .arg(format!("{fixtures}/tokenizer.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    // The start-up report names what the directory holds beyond the policy.
    assert!(err.contains("reference.safetensors"), "{err}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("baseline"));
}

/// Reads the server's log until it names the address `what` ("HTTP" or "gRPC") listens on.
fn listening_on(lines: &mut impl Iterator<Item = String>, what: &str) -> String {
    let needle = format!("{what} listening on ");
    for line in lines {
        if let Some(rest) = line.split(&needle).nth(1) {
            return rest.split_whitespace().next().unwrap().to_string();
        }
    }
    panic!("the server never said where {what} listens");
}

#[test]
fn serve_answers_then_exits_0_on_sigterm() {
    use std::io::BufRead;
    let mut child = vla_serve()
        .args([
            "serve",
            "--model",
            "tiny",
            "--http-addr",
            "127.0.0.1:0",
            "--grpc-addr",
            "127.0.0.1:0",
        ])
        .env("NO_COLOR", "1")
        .env("RUST_LOG", "info")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut lines = stderr.lines().map_while(Result::ok);
    let http = listening_on(&mut lines, "HTTP");
    let grpc = listening_on(&mut lines, "gRPC");
    // Keep draining the log so the server never blocks on a full pipe.
    let log = std::thread::spawn(move || lines.collect::<Vec<_>>());
    let mut r = ureq::get(&format!("http://{http}/healthz")).call().unwrap();
    assert_eq!(r.body_mut().read_to_string().unwrap(), "OK\n");
    assert!(std::net::TcpStream::connect(&grpc).is_ok());

    let kill = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "still running 30 s after SIGTERM"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let log = log.join().unwrap().join("\n");
    assert_eq!(status.code(), Some(0), "{log}");
    assert!(log.contains("draining"), "{log}");
}

/// Started with a soft open-file limit of 256 under a hard one of 512, the server raises
/// the soft limit to 512, says so, and lowers its per-listener connection cap to fit.
#[cfg(target_os = "linux")]
#[test]
fn serve_raises_its_open_file_limit_and_fits_the_connection_cap() {
    use std::io::BufRead;
    let mut child = Command::new("sh")
        .args([
            "-c",
            "ulimit -S -n 256 && ulimit -H -n 512 && exec \"$0\" \"$@\"",
        ])
        .arg(env!("CARGO_BIN_EXE_vla-serve"))
        .args(["serve", "--model", "tiny", "--http-addr", "127.0.0.1:0"])
        .args(["--grpc-addr", "127.0.0.1:0", "--max-connections", "1000"])
        .env("NO_COLOR", "1")
        .env("RUST_LOG", "info")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut head = Vec::new();
    for line in stderr.lines().map_while(Result::ok) {
        let done = line.contains("HTTP listening on ");
        head.push(line);
        if done {
            break;
        }
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let log = head.join("\n");
    let limit = log.lines().find(|l| l.contains("open-file limit"));
    let limit = limit.unwrap_or_else(|| panic!("no open-file limit line:\n{log}"));
    assert!(
        limit.contains("open_files=512") && limit.contains("was=256"),
        "{limit}"
    );
    // (512 - 64 kept for the rest) / 2 listeners.
    assert!(
        log.contains("connection cap lowered") && log.contains("max_connections=224"),
        "{log}"
    );
}

/// `vla-serve export --model <preset>` into a fresh directory, and the policy loaded back
/// from it.
fn exported(preset: &str) -> (tempfile::TempDir, vla_serve::model::Policy) {
    let dir = tempfile::tempdir().unwrap();
    let out = vla_serve()
        .args(["export", "--model", preset, "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let policy = vla_serve::model::Policy::load(
        dir.path().to_str().unwrap(),
        &Default::default(),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    (dir, policy)
}

#[test]
fn export_writes_a_model_directory_that_loads() {
    // SmolVLA's preset too: its tensors under LeRobot's names (without the policy's
    // `model.` prefix, as pi0's), its layout in the config.
    let (smol, policy) = exported("smolvla-tiny");
    assert_eq!(
        policy.metadata().variant,
        vla_serve::model::Variant::SmolVla
    );
    let names = vla_serve::model::weights::Weights::from_safetensors(
        &smol.path().join("model.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap()
    .names();
    assert!(
        names
            .iter()
            .any(|n| n == "vlm_with_expert.vlm.model.connector.modality_projection.proj.weight"),
        "{names:?}"
    );

    let (dir, exported) = exported("tiny");
    assert!(
        exported.weights_source().contains("model.safetensors"),
        "{}",
        exported.weights_source()
    );
    assert_eq!(exported.config().name, "tiny");
    #[cfg(unix)]
    for file in ["model.safetensors", "config.json"] {
        let m = mode(&dir.path().join(file));
        assert_eq!(m, created_mode(dir.path()), "{file}: mode {m:o}");
    }
}

#[cfg(unix)]
#[test]
fn export_does_not_write_through_a_symbolic_link() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("precious.txt");
    std::fs::write(&target, "keep me").unwrap();
    let out_dir = dir.path().join("out");
    std::fs::create_dir(&out_dir).unwrap();
    std::os::unix::fs::symlink(&target, out_dir.join("config.json")).unwrap();
    let out = vla_serve()
        .args(["export", "--model", "tiny", "--out"])
        .arg(&out_dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("is a symbolic link"), "{stderr}");
    assert_eq!(std::fs::read_to_string(&target).unwrap(), "keep me");
    assert!(
        !out_dir.join("model.safetensors").exists(),
        "refused before writing"
    );
}

#[test]
fn an_adaptor_keeps_the_mid_time_it_was_fitted_at() {
    let dir = tempfile::tempdir().unwrap();
    let adaptor = dir.path().join("adaptor.safetensors");
    let run = |args: &[&str]| {
        let out = vla_serve().args(args).output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        (out.status.success(), text)
    };
    let path = adaptor.to_str().unwrap();
    let calibrate = [
        "calibrate",
        "--model",
        "tiny",
        "--samples",
        "12",
        "--holdout",
        "4",
    ];
    let fitted = |extra: &[&str]| {
        let args = [
            &calibrate[..],
            &["--epochs", "20", "--force", "--out", path],
            extra,
        ];
        run(&args.concat())
    };
    let (ok, text) = fitted(&["--two-step-mid-time", "0.5"]);
    assert!(ok, "{text}");
    let loaded = vla_serve::model::sampling::adaptor::Adaptor::load(
        &adaptor,
        10,
        8,
        &candle_core::Device::Cpu,
    )
    .unwrap();
    assert_eq!(loaded.mid_time().time(), 0.5);

    // Served at its own mid time; another one asked for is refused, naming both.
    let bench = ["bench", "--model", "tiny", "--acts", "1", "--warmup", "0"];
    let with = |extra: &[&str]| {
        run(&[
            &bench[..],
            &["--rows", "two-step", "--adaptor", path],
            extra,
        ]
        .concat())
    };
    let (ok, text) = with(&[]);
    assert!(ok && text.contains("adaptor fitted"), "{text}");
    let (ok, text) = with(&["--two-step-mid-time", "0.3"]);
    assert!(
        !ok && text.contains("mid time 0.5") && text.contains("0.3"),
        "{text}"
    );
    // Validation scores it at its own mid time unless told another.
    let validate = [&calibrate[..], &["--validate", path]].concat();
    let (ok, text) = run(&validate);
    assert!(ok && text.contains("two-step (fitted)"), "{text}");
    let (ok, text) = run(&[&validate[..], &["--two-step-mid-time", "0.4"]].concat());
    assert!(!ok && text.contains("mid time 0.5"), "{text}");
    // A mid time outside (0, 1) is a usage error naming the flag.
    let (ok, text) = run(&[&bench[..], &["--two-step-mid-time", "1"]].concat());
    assert!(!ok && text.contains("--two-step-mid-time"), "{text}");
}

#[test]
fn calibrate_checks_its_arguments_first_and_keeps_a_worse_fit() {
    // The sample counts fail before the (missing) model would.
    let out = vla_serve()
        .args(["calibrate", "--model", "/no/such/model", "--samples", "2"])
        .args(["--holdout", "2"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("--holdout") && !err.contains("neither a preset"),
        "{err}"
    );

    // One training sample: the fit is worse than plain two-step on the held-out one.
    let dir = tempfile::tempdir().unwrap();
    let adaptor = dir.path().join("adaptor.safetensors");
    let calibrate = |extra: &[&str]| {
        vla_serve()
            .args([
                "calibrate",
                "--model",
                "tiny",
                "--samples",
                "2",
                "--holdout",
                "1",
            ])
            .arg("--out")
            .arg(&adaptor)
            .args(extra)
            .output()
            .unwrap()
    };
    let out = calibrate(&[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("worse than plain two-step") && err.contains("--samples"),
        "{err}"
    );
    assert!(!adaptor.exists());
    let out = calibrate(&["--force"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("worse than plain two-step") && err.contains("written anyway"));
    assert!(adaptor.exists());
}

#[test]
fn a_lerobot_policy_without_its_normaliser_statistics_needs_the_flag() {
    let fixtures = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/lerobot");
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(format!("{fixtures}/pi0")).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_str().unwrap().to_string();
        if !name.starts_with("policy_") {
            std::fs::copy(&path, dir.path().join(name)).unwrap();
        }
    }
    let tokenizer = format!("{fixtures}/tokenizer.json");
    // The server must refuse to start: one that starts is killed after a while (and fails).
    let mut serve = vla_serve()
        .args(["serve", "--model"])
        .arg(dir.path())
        .args(["--tokenizer", &tokenizer, "--http-addr", "127.0.0.1:0"])
        .args(["--grpc-addr", "127.0.0.1:0"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while serve.try_wait().unwrap().is_none() && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let _ = serve.kill();
    let out = serve.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the server started: {err}");
    for says in [
        "policy_preprocessor.json",
        "policy_postprocessor.json",
        "--allow-unnormalized",
    ] {
        assert!(err.contains(says), "{says} missing: {err}");
    }
    for allow in [&["--allow-unnormalized"][..], &[]] {
        let mut bench = vla_serve();
        bench
            .args(["bench", "--model"])
            .arg(dir.path())
            .args(["--tokenizer", &tokenizer, "--acts", "1", "--warmup", "0"])
            .args(["--rows", "baseline"])
            .args(allow);
        if allow.is_empty() {
            bench.env("VLA_ALLOW_UNNORMALIZED", "true");
        }
        let out = bench.output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{allow:?}: {err}");
        assert!(err.contains("un-normalised"), "{err}");
    }
}

#[test]
fn logs_carry_no_colours_when_stderr_is_not_a_terminal() {
    let out = vla_serve()
        .args(["bench", "--model", "tiny", "--acts", "1", "--warmup", "0"])
        .args(["--rows", "baseline"])
        .env_remove("NO_COLOR")
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("INFO"), "{err}");
    assert!(
        !err.contains('\x1b'),
        "ANSI escapes in a piped log: {err:?}"
    );
}

/// `calibrate` fits a two-step adaptor for a LeRobot SmolVLA directory as for pi0, and
/// `bench` runs every row on it (both accelerations and prefix reuse) with that adaptor.
#[test]
fn calibrate_and_bench_run_on_a_smolvla_directory() {
    let model =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot/smolvla");
    let dir = tempfile::tempdir().unwrap();
    let adaptor = dir.path().join("adaptor.safetensors");
    let out = vla_serve()
        .args(["calibrate", "--model"])
        .arg(&model)
        .args(["--samples", "96", "--holdout", "32", "--out"])
        .arg(&adaptor)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("two-step (fitted)"),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = vla_serve()
        .args(["bench", "--model"])
        .arg(&model)
        .args(["--acts", "2", "--warmup", "0", "--json"])
        .arg(dir.path().join("bench.json"))
        .arg("--adaptor")
        .arg(&adaptor)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("bench.json")).unwrap())
            .unwrap();
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 8);
    assert!(rows.iter().all(|r| r["total_ms"].as_f64().unwrap() > 0.0));
    assert!(rows[7]["llm_reuse_ms"].as_f64().is_some(), "{}", rows[7]);
}
