//! `vla-serve calibrate` (being written).
#[derive(clap::Args, Debug)]
pub struct CalibrateArgs {}
pub fn run(_args: CalibrateArgs) -> anyhow::Result<()> {
    anyhow::bail!("not written yet")
}
