//! Compiles `proto/` with protox (pure Rust, no system `protoc`) into `OUT_DIR`: the
//! tonic server and client of vla-serve's API and of LeRobot's async-inference service, and
//! the encoded descriptor set that server reflection serves.

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["proto/vla/v1/policy.proto", "proto/lerobot/transport.proto"];
    for p in protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("descriptor_set.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .codec_path("crate::transport::grpc_codec::InvalidArgumentCodec")
        .compile_fds(fds)?;
    Ok(())
}
