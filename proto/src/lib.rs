//! preco's gRPC protocol, in one place: the `.proto` files (`preco/v1/`),
//! the code tonic and prost generate from them ([`v1`]), the validation of
//! wire data into domain types ([`conversions`]) and the chunking of large
//! payloads ([`chunks`]).
//!
//! - `preco/v1/jobs.proto`: the public job API (service `Coordinator`).
//! - `preco/v1/cluster.proto`: the cluster's own protocol (services
//!   `Cluster`, on the coordinator, and `Learner`).

#![warn(missing_docs)]

/// Generated messages, clients and servers of package `preco.v1`.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod v1 {
    tonic::include_proto!("preco.v1");
}

pub mod chunks;
pub mod conversions;

/// The encoded file descriptor set of every preco `.proto` file, for server
/// reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/preco_descriptor.bin"));

pub use conversions::WireError;
