//! TFRecord framing, the container format of TensorBoard event files.
//!
//! Each record is
//!
//! | bytes | content |
//! |---|---|
//! | 8 | data length `n`, `u64` little-endian |
//! | 4 | [`masked_crc32c`] of those 8 bytes, `u32` little-endian |
//! | `n` | the data |
//! | 4 | [`masked_crc32c`] of the data, `u32` little-endian |
//!
//! ```
//! use preco_telemetry::tfrecord::{encode_record, parse_records};
//! let mut bytes = encode_record(b"hello");
//! bytes.extend(encode_record(b""));
//! let records = parse_records(&bytes).unwrap();
//! assert_eq!(records, [(0, b"hello".to_vec()), (21, Vec::new())]);
//! ```

/// Added to the rotated CRC by [`masked_crc32c`].
pub const MASK_DELTA: u32 = 0xa282_ead8;

/// Bytes of framing around each record's data (8 + 4 + 4).
pub const RECORD_OVERHEAD: usize = 16;

/// TensorFlow's masked CRC32C (Castagnoli) of `data`:
/// `((crc >> 15) | (crc << 17)) + 0xa282ead8`, with wrapping arithmetic.
///
/// ```
/// use preco_telemetry::tfrecord::{mask, masked_crc32c};
/// assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
/// assert_eq!(masked_crc32c(b"123456789"), mask(0xe306_9283));
/// ```
pub fn masked_crc32c(data: &[u8]) -> u32 {
    mask(crc32c::crc32c(data))
}

/// The masking step of [`masked_crc32c`] applied to a plain CRC32C.
pub fn mask(crc: u32) -> u32 {
    crc.rotate_right(15).wrapping_add(MASK_DELTA)
}

/// The inverse of [`mask`].
pub fn unmask(masked: u32) -> u32 {
    masked.wrapping_sub(MASK_DELTA).rotate_left(15)
}

/// Frames `data` as one TFRecord.
pub fn encode_record(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len() + RECORD_OVERHEAD);
    let len = (data.len() as u64).to_le_bytes();
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

/// Why [`parse_records`] stopped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("record at byte {offset}: {reason}")]
pub struct RecordError {
    /// Byte offset of the bad record's start.
    pub offset: u64,
    /// What is wrong with it.
    pub reason: String,
}

/// Splits a whole TFRecord file into `(offset, data)` pairs, checking both
/// checksums of every record; fails on the first bad or truncated record.
pub fn parse_records(bytes: &[u8]) -> Result<Vec<(u64, Vec<u8>)>, RecordError> {
    let mut out = Vec::new();
    let mut pos = 0usize;
    while pos < bytes.len() {
        let offset = pos as u64;
        let fail = |reason: String| RecordError { offset, reason };
        let rest = &bytes[pos..];
        if rest.len() < 12 {
            return Err(fail(format!("truncated header ({} bytes)", rest.len())));
        }
        let (len_bytes, len_crc) = (&rest[..8], read_u32(&rest[8..12]));
        if masked_crc32c(len_bytes) != len_crc {
            return Err(fail("length checksum mismatch".into()));
        }
        let mut len_arr = [0u8; 8];
        len_arr.copy_from_slice(len_bytes);
        let len = u64::from_le_bytes(len_arr);
        let body = &rest[12..];
        let total = usize::try_from(len)
            .ok()
            .and_then(|n| n.checked_add(4))
            .filter(|&n| n <= body.len())
            .ok_or_else(|| {
                fail(format!(
                    "truncated data: length {len}, {} bytes left",
                    body.len()
                ))
            })?;
        let data = &body[..total - 4];
        if masked_crc32c(data) != read_u32(&body[total - 4..total]) {
            return Err(fail("data checksum mismatch".into()));
        }
        out.push((offset, data.to_vec()));
        pos += 12 + total;
    }
    Ok(out)
}

fn read_u32(b: &[u8]) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[..4]);
    u32::from_le_bytes(a)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_test_vectors() {
        // RFC 3720 B.4 and the common check value.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(crc32c::crc32c(&[0u8; 32]), 0x8a91_36aa);
        assert_eq!(crc32c::crc32c(&[0xffu8; 32]), 0x62a8_ab43);
        // Masking by hand for the check value:
        // 0xe3069283 rotated right by 15 = 0x2507_c60d; + 0xa282ead8 = 0xc78a_b0e5.
        assert_eq!(0xe306_9283u32.rotate_right(15), 0x2507_c60d);
        assert_eq!(masked_crc32c(b"123456789"), 0xc78a_b0e5);
    }

    #[test]
    #[allow(clippy::manual_rotate)] // the spec's formula, spelled out
    fn mask_round_trips_and_wraps() {
        for crc in [0u32, 1, 0xe306_9283, u32::MAX, 0x8000_0000] {
            assert_eq!(unmask(mask(crc)), crc);
            assert_eq!(
                mask(crc),
                ((crc >> 15) | (crc << 17)).wrapping_add(MASK_DELTA)
            );
        }
    }

    #[test]
    fn empty_record_framing() {
        // Length 0: eight zero bytes, their masked CRC, no data, masked CRC of "".
        let r = encode_record(b"");
        assert_eq!(r.len(), 16);
        assert_eq!(&r[..8], &[0u8; 8]);
        assert_eq!(read_u32(&r[8..12]), mask(crc32c::crc32c(&[0u8; 8])));
        assert_eq!(read_u32(&r[12..16]), mask(0));
        assert_eq!(mask(0), MASK_DELTA);
    }

    #[test]
    fn corruption_is_detected() {
        let mut bytes = encode_record(b"abc");
        bytes.extend(encode_record(b"defg"));
        assert_eq!(parse_records(&bytes).unwrap().len(), 2);

        let mut bad = bytes.clone();
        bad[13] ^= 1; // data of the first record
        let err = parse_records(&bad).unwrap_err();
        assert_eq!(err.offset, 0);
        assert!(err.reason.contains("data checksum"), "{err}");

        let mut bad = bytes.clone();
        bad[19] ^= 1; // length of the second record (starts at 19)
        let err = parse_records(&bad).unwrap_err();
        assert_eq!(err.offset, 19);
        assert!(err.reason.contains("length checksum"), "{err}");

        let err = parse_records(&bytes[..bytes.len() - 1]).unwrap_err();
        assert!(err.reason.contains("truncated data"), "{err}");
        let err = parse_records(&bytes[..25]).unwrap_err();
        assert!(err.reason.contains("truncated header"), "{err}");
    }
}
