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
    }
}
