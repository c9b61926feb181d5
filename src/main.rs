//! The `vla-serve` command line.

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "vla-serve",
    version,
    about = "Inference server for Vision-Language-Action robot policies"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serves the policy over gRPC, HTTP, the openpi websocket and LeRobot's async-inference
    /// service.
    Serve(Box<vla_serve::serve::ServeArgs>),
    /// The paper's ablation table (reuse x sampler) on a synthetic frame stream.
    Bench(vla_serve::bench::BenchArgs),
    /// Fits the two-step adaptor against the 10-step sampler and writes adaptor.safetensors.
    Calibrate(vla_serve::calibrate::CalibrateArgs),
    /// Writes a preset's model directory (config.json and its seeded model.safetensors,
    /// under pi0's tensor names), e.g. to load the same weights into another runtime.
    Export(ExportArgs),
}

#[derive(clap::Args)]
struct ExportArgs {
    #[arg(long, default_value = "small", help = format!(
        "A preset: {}", vla_serve::model::presets::PRESETS.join(", ")
    ))]
    model: String,
    /// The directory to write (created if missing).
    #[arg(long)]
    out: std::path::PathBuf,
}

fn export(args: ExportArgs) -> anyhow::Result<()> {
    use vla_serve::model::load::memory::seeded_weights;
    use vla_serve::model::presets::PRESETS;
    use vla_serve::model::ModelConfig;
    let cfg = ModelConfig::preset(&args.model).ok_or_else(|| {
        let hint = vla_serve::model::load::suggest::closest(&args.model, PRESETS)
            .map(|near| format!(" (did you mean `{near}`?)"))
            .unwrap_or_default();
        anyhow::anyhow!(
            "`{}` is not a preset{hint}: export writes one of {}",
            args.model,
            PRESETS.join(", ")
        )
    })?;
    std::fs::create_dir_all(&args.out)?;
    let (weights_path, config_path) = (
        writable(&args.out.join("model.safetensors"))?,
        writable(&args.out.join("config.json"))?,
    );
    let weights = seeded_weights(&cfg, &candle_core::Device::Cpu)?;
    weights.save(&weights_path)?;
    std::fs::write(config_path, cfg.to_json())?;
    println!("wrote {}", args.out.display());
    Ok(())
}

/// `path`, if export may write it: not a symbolic link (writing through one would
/// overwrite whatever it points at, outside the directory asked for) and not a directory.
fn writable(path: &std::path::Path) -> anyhow::Result<std::path::PathBuf> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => anyhow::bail!(
            "{} is a symbolic link: export writes only files of its own (remove it, or \
             choose another --out)",
            path.display()
        ),
        Ok(m) if m.is_dir() => anyhow::bail!("{} is a directory", path.display()),
        _ => Ok(path.to_path_buf()),
    }
}

/// Whether the log is coloured: only on a terminal (not in a file, a pipe or what
/// `docker logs` keeps), and never with `NO_COLOR` set to anything but empty.
fn log_colours(stderr_is_terminal: bool, no_color: Option<std::ffi::OsString>) -> bool {
    stderr_is_terminal && no_color.is_none_or(|v| v.is_empty())
}

fn main() -> anyhow::Result<()> {
    use std::io::IsTerminal;
    let ansi = log_colours(
        std::io::stderr().is_terminal(),
        std::env::var_os("NO_COLOR"),
    );
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(ansi)
        .init();
    match Cli::parse().command {
        Command::Serve(args) => vla_serve::serve::run(*args),
        Command::Bench(args) => vla_serve::bench::run(args),
        Command::Calibrate(args) => vla_serve::calibrate::run(args),
        Command::Export(args) => export(args),
    }
}

#[cfg(test)]
mod tests {
    use super::{log_colours, Cli};
    use clap::CommandFactory;

    /// Every subcommand that takes `--model` lists the presets the loader takes.
    #[test]
    fn each_model_help_lists_the_presets() {
        let mut cli = Cli::command();
        for sub in ["serve", "bench", "calibrate", "export"] {
            let help = cli
                .find_subcommand_mut(sub)
                .unwrap()
                .render_help()
                .to_string();
            for name in vla_serve::model::presets::PRESETS {
                assert!(help.contains(name), "{sub} --help lacks {name}: {help}");
            }
            assert!(!help.contains("pi0, pi05"), "{sub}: {help}");
        }
    }

    #[test]
    fn colours_only_on_a_terminal_without_no_color() {
        assert!(log_colours(true, None));
        assert!(log_colours(true, Some("".into())));
        assert!(!log_colours(true, Some("1".into())));
        assert!(!log_colours(false, None));
        assert!(!log_colours(false, Some("".into())));
    }
}
