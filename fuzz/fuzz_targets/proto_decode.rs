//! Arbitrary bytes decoded as every message a peer sends, then converted to
//! domain types (as the learner and the actor do): nothing may panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use preco_policy::PolicyConfig;
use preco_proto::chunks::Reassembly;
use preco_proto::conversions::{trajectory_from_wire, BatchShape, SlotAssignment, SlotId};
use preco_proto::v1;
use prost::Message;

fuzz_target!(|data: &[u8]| {
    let Some((&kind, bytes)) = data.split_first() else {
        return;
    };
    let shape = BatchShape {
        task: "Walker-v0".into(),
        shard: 0,
        version: 3,
        n_envs: 2,
        horizon: 2,
        policy: PolicyConfig {
            token_dim: 10,
            ..PolicyConfig::reference_small(4, 2)
        },
    };
    match kind % 5 {
        0 => {
            if let Ok(t) = v1::Trajectory::decode(bytes) {
                let _ = trajectory_from_wire(t, &shape);
            }
        }
        1 => {
            if let Ok(u) = v1::BatchUpload::decode(bytes) {
                if let Some(t) = u.batch {
                    let _ = trajectory_from_wire(t, &shape);
                }
                let _ = preco_policy::TensorFile::from_bytes(
                    &u.worker_state,
                    std::path::Path::new("worker_state"),
                );
            }
        }
        2 => {
            if let Ok(a) = v1::Assignment::decode(bytes) {
                if let Ok(s) = SlotAssignment::try_from(a) {
                    let _ = SlotAssignment::try_from(s.to_wire());
                }
            }
        }
        3 => {
            if let Ok(c) = v1::BatchChunk::decode(bytes) {
                if let Some(h) = c.header {
                    let _ = SlotId::try_from(h.slot);
                    if let Ok(mut r) = Reassembly::new("header.total_size", h.total_size, 1 << 24) {
                        let _ = r.push(0, &c.data).and_then(|()| r.finish());
                    }
                }
            }
        }
        _ => {
            if let Ok(c) = v1::DataChunk::decode(bytes) {
                if let Ok(mut r) = Reassembly::new("total_size", c.total_size, 1 << 24) {
                    let _ = r.push(c.offset, &c.data).and_then(|()| r.finish());
                }
            }
        }
    }
});
