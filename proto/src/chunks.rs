//! Payloads larger than one message (weights, trajectory batches, worker
//! states, artifacts) travel as a stream of chunks, so no message limit is
//! ever raised: each chunk stays far below gRPC's 4 MiB default, and the
//! receiver checks every offset and the announced total against a limit
//! it computes from what it expects.

use crate::conversions::WireError;

/// Bytes per chunk (1 MiB).
pub const CHUNK_BYTES: usize = 1 << 20;

/// `bytes` as (offset, piece) chunks of at most [`CHUNK_BYTES`]; one empty
/// chunk for an empty payload, so the receiver always sees a first chunk.
pub fn split(bytes: &[u8]) -> Vec<(u64, &[u8])> {
    if bytes.is_empty() {
        return vec![(0, bytes)];
    }
    bytes
        .chunks(CHUNK_BYTES)
        .enumerate()
        .map(|(i, c)| ((i * CHUNK_BYTES) as u64, c))
        .collect()
}

/// Collects chunks of a payload of announced size, in order.
#[derive(Debug)]
pub struct Reassembly {
    field: &'static str,
    total: usize,
    buf: Vec<u8>,
}

impl Reassembly {
    /// A payload of `total` bytes, refused beyond `limit`; `field` names the
    /// size field in errors.
    pub fn new(field: &'static str, total: u64, limit: usize) -> Result<Reassembly, WireError> {
        let total = usize::try_from(total).unwrap_or(usize::MAX);
        if total > limit {
            return Err(WireError::too_large(field, total, limit));
        }
        Ok(Reassembly {
            field,
            total,
            // The announced size is only the peer's word: reserve one chunk
            // and grow as the bytes arrive, so a stream that announces the
            // limit and sends nothing costs nothing (a limit beyond memory
            // would otherwise abort the process on the first chunk).
            buf: Vec::with_capacity(total.min(CHUNK_BYTES)),
        })
    }

    /// Appends the chunk at `offset`.
    pub fn push(&mut self, offset: u64, data: &[u8]) -> Result<(), WireError> {
        if offset != self.buf.len() as u64 {
            return Err(WireError::new(
                "offset",
                format!("chunk at offset {offset}, expected {}", self.buf.len()),
            ));
        }
        if self.buf.len() + data.len() > self.total {
            return Err(WireError::new(
                "data",
                format!(
                    "chunks carry more than the announced {} = {} bytes",
                    self.field, self.total
                ),
            ));
        }
        self.buf.extend_from_slice(data);
        Ok(())
    }

    /// The payload, once complete.
    pub fn finish(self) -> Result<Vec<u8>, WireError> {
        if self.buf.len() != self.total {
            return Err(WireError::new(
                self.field,
                format!(
                    "the stream ended after {} of {} bytes",
                    self.buf.len(),
                    self.total
                ),
            ));
        }
        Ok(self.buf)
    }
}

/// A message that carries one chunk of a payload.
pub trait Chunk {
    /// Where the chunk starts in the payload.
    fn offset(&self) -> u64;
    /// The payload's announced size.
    fn total_size(&self) -> u64;
    /// The chunk's bytes.
    fn data(&self) -> &[u8];
}

impl Chunk for crate::v1::DataChunk {
    fn offset(&self) -> u64 {
        self.offset
    }
    fn total_size(&self) -> u64 {
        self.total_size
    }
    fn data(&self) -> &[u8] {
        &self.data
    }
}

impl Chunk for crate::v1::ArtifactChunk {
    fn offset(&self) -> u64 {
        self.offset
    }
    fn total_size(&self) -> u64 {
        self.total_size
    }
    fn data(&self) -> &[u8] {
        &self.data
    }
}

/// Why a chunked payload could not be received.
#[derive(Debug, thiserror::Error)]
pub enum ReceiveError {
    /// The stream failed.
    #[error("{}", .0.message())]
    Rpc(Box<tonic::Status>),
    /// The chunks did not make the announced payload.
    #[error(transparent)]
    Wire(#[from] WireError),
}

/// Receives a whole chunked payload of at most `limit` bytes (`field` names
/// the stream in errors); also returns the first chunk, for its other
/// fields (a version).
pub async fn receive<T: Chunk>(
    stream: &mut tonic::Streaming<T>,
    field: &'static str,
    limit: usize,
) -> Result<(T, Vec<u8>), ReceiveError> {
    let rpc = |s: tonic::Status| ReceiveError::Rpc(Box::new(s));
    let first = stream
        .message()
        .await
        .map_err(rpc)?
        .ok_or_else(|| WireError::new(field, "empty stream"))?;
    let mut data = Reassembly::new("total_size", first.total_size(), limit)?;
    data.push(first.offset(), first.data())?;
    while let Some(chunk) = stream.message().await.map_err(rpc)? {
        data.push(chunk.offset(), chunk.data())?;
    }
    Ok((first, data.finish()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_payloads_reassemble_and_bad_offsets_or_sizes_are_refused() {
        let payload: Vec<u8> = (0..(CHUNK_BYTES * 2 + 17)).map(|i| i as u8).collect();
        let pieces = split(&payload);
        assert_eq!(pieces.len(), 3);
        let mut r = Reassembly::new("total_size", payload.len() as u64, 1 << 30).unwrap();
        for (o, d) in &pieces {
            r.push(*o, d).unwrap();
        }
        assert_eq!(r.finish().unwrap(), payload);
        let e = Reassembly::new("total_size", 100, 10).unwrap_err();
        assert!(e.to_string().contains("total_size"), "{e}");
        let mut r = Reassembly::new("total_size", 10, 10).unwrap();
        assert!(r.push(3, b"abc").is_err());
        r.push(0, b"abc").unwrap();
        assert!(r.push(3, b"0123456789").is_err());
        assert!(r.finish().unwrap_err().to_string().contains("3 of 10"));
        assert_eq!(split(&[]).len(), 1);
    }
}
