//! ts2c wire types: the `ts2c.v1` protobuf package as prost messages and tonic
//! services, generated at build time from `proto/ts2c/v1/*.proto` by protox, so
//! no system protoc is needed.
//!
//! The same messages are the gRPC payloads and the zenoh payloads. Generated
//! code stays in [`v1`]; conversions to domain types live with the services.

pub mod codec;

/// The `ts2c.v1` package (generated code).
#[allow(missing_docs, unreachable_pub)]
pub mod v1 {
    tonic::include_proto!("ts2c.v1");
}

/// The encoded `FileDescriptorSet` of the schema, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/ts2c_descriptor.bin"));
