//! The generated gRPC types of `proto/skilldiffuser/v1/policy.proto`.
#![allow(missing_docs, clippy::all, clippy::pedantic)]

tonic::include_proto!("skilldiffuser.v1");

/// The encoded file descriptor set, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    tonic::include_file_descriptor_set!("skilldiffuser_descriptor");
