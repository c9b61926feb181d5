//! Compiles the API's proto (shared with the server, `proto/` at the repository root)
//! with protox into the client stubs in `OUT_DIR`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "../../proto/vla/v1/policy.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["../../proto"])?;
    tonic_prost_build::configure()
        .build_server(false)
        .build_client(true)
        .compile_fds(fds)?;
    Ok(())
}
