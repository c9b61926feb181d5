//! Code generated from `proto/` at build time, and the descriptor set reflection serves.

tonic::include_proto!("vla.v1");

/// The encoded descriptor set of `proto/` (both services), served by reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/descriptor_set.bin"));
