//! Compiles `ts2c/v1/*.proto` with protox (pure Rust, no system protoc) and
//! generates prost messages and tonic clients/servers; also writes the
//! descriptor set that server reflection serves.

use std::path::PathBuf;

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["ts2c/v1/ts2c.proto"];
    for p in &protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["."])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("ts2c_descriptor.bin"), fds.encode_to_vec())?;
    // No generated `Client::connect(addr)`: it would clash with the rpc
    // `Teacher.Connect`; clients are built from a `Channel` with `new`.
    // Decode errors are INVALID_ARGUMENT and counted (see src/codec.rs).
    tonic_prost_build::configure()
        .build_transport(false)
        .codec_path("crate::codec::Ts2cCodec")
        .compile_fds(fds)?;
    Ok(())
}
