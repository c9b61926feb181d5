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
    /// Serves the policy over gRPC, HTTP and the openpi websocket.
    Serve(vla_serve::serve::ServeArgs),
    /// The paper's ablation table (reuse x sampler) on a synthetic frame stream.
    Bench(vla_serve::bench::BenchArgs),
    /// Fits the two-step adaptor against the 10-step sampler and writes adapter.safetensors.
    Calibrate(vla_serve::calibrate::CalibrateArgs),
    /// Writes a preset's model directory (config.json and its seeded model.safetensors,
    /// under pi0's tensor names), e.g. to load the same weights into another runtime.
    Export(ExportArgs),
}

#[derive(clap::Args)]
struct ExportArgs {
    /// A preset name (tiny, small, pi0, pi05).
    #[arg(long, default_value = "small")]
    model: String,
    /// The directory to write (created if missing).
    #[arg(long)]
    out: std::path::PathBuf,
}

fn export(args: ExportArgs) -> anyhow::Result<()> {
    use vla_serve::model::{weights::Weights, ModelConfig};
    let cfg = ModelConfig::preset(&args.model)
        .ok_or_else(|| anyhow::anyhow!("`{}` is not a preset", args.model))?;
    std::fs::create_dir_all(&args.out)?;
    let weights = Weights::seeded(&cfg, &candle_core::Device::Cpu)?;
    weights.save(&args.out.join("model.safetensors"))?;
    std::fs::write(args.out.join("config.json"), cfg.to_json())?;
    println!("wrote {}", args.out.display());
    Ok(())
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Serve(args) => vla_serve::serve::run(args),
        Command::Bench(args) => vla_serve::bench::run(args),
        Command::Calibrate(args) => vla_serve::calibrate::run(args),
        Command::Export(args) => export(args),
    }
}
