//! TensorBoard event-file writer for scalars.

use crate::event::{Event, Summary, SummaryValue};
use crate::tfrecord::{encode_record, parse_records};
use crate::{io_error, Result, TelemetryError};
use prost::Message;
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// `file_version` of the first event of every file this crate writes.
pub const FILE_VERSION: &str = "brain.Event:2";

/// Writes scalar summaries to a TensorBoard event file.
///
/// [`TensorBoardWriter::new`] creates `events.out.tfevents.<unix_secs>.<host>`
/// in the given directory (created if missing; `<host>` is the machine's host
/// name, or `preco` when it cannot be found; a `.N` suffix is added if that
/// name is taken) and writes the file-version event. Each
/// [`TensorBoardWriter::add_scalar`] writes one event and flushes it, so
/// TensorBoard sees scalars while training runs.
///
/// ```
/// use preco_telemetry::{read_events, TensorBoardWriter};
/// let dir = std::env::temp_dir().join(format!("preco-tb-doc-{}", std::process::id()));
/// let mut tb = TensorBoardWriter::new(&dir)?;
/// tb.add_scalar("loss", 0.5, 10)?;
/// let events = read_events(tb.path())?;
/// assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
/// assert_eq!(events[1].scalars(), [(10, "loss".to_string(), 0.5)]);
/// # std::fs::remove_dir_all(&dir).unwrap();
/// # Ok::<(), preco_telemetry::TelemetryError>(())
/// ```
#[derive(Debug)]
pub struct TensorBoardWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl TensorBoardWriter {
    /// Creates a new event file in `dir` and writes its file-version event.
    pub fn new(dir: impl AsRef<Path>) -> Result<TensorBoardWriter> {
        let dir = dir.as_ref();
        fs::create_dir_all(dir).map_err(io_error("create directory", dir))?;
        let now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default();
        let base = format!("events.out.tfevents.{}.{}", now.as_secs(), host_name());
        let (path, file) = create_unique(dir, &base)?;
        let mut writer = TensorBoardWriter {
            path,
            out: BufWriter::new(file),
        };
        writer.write_event(&Event {
            wall_time: now.as_secs_f64(),
            step: 0,
            file_version: Some(FILE_VERSION.to_string()),
            summary: None,
        })?;
        Ok(writer)
    }

    /// Writes one scalar `value` of the series `tag` at training step `step`,
    /// stamped with the current wall time, and flushes the file.
    pub fn add_scalar(&mut self, tag: &str, value: f32, step: i64) -> Result<()> {
        self.add_scalars(step, &[(tag, value)])
    }

    /// Writes several scalars of one step as a single event (one summary with
    /// one value per pair), and flushes the file.
    pub fn add_scalars(&mut self, step: i64, values: &[(&str, f32)]) -> Result<()> {
        let summary = Summary {
            value: values
                .iter()
                .map(|&(tag, v)| SummaryValue {
                    tag: tag.to_string(),
                    simple_value: Some(v),
                })
                .collect(),
        };
        self.write_event(&Event {
            wall_time: wall_time(),
            step,
            file_version: None,
            summary: Some(summary),
        })
    }

    /// Writes any event as one record and flushes the file.
    pub fn write_event(&mut self, event: &Event) -> Result<()> {
        let record = encode_record(&event.encode_to_vec());
        self.out
            .write_all(&record)
            .and_then(|()| self.out.flush())
            .map_err(io_error("write", &self.path))
    }

    /// Flushes buffered bytes to the file (every write already does).
    pub fn flush(&mut self) -> Result<()> {
        self.out.flush().map_err(io_error("flush", &self.path))
    }

    /// Path of the event file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Reads every event of an event file, checking each record's checksums.
///
/// Fails with [`TelemetryError::CorruptRecord`] on a bad or truncated record
/// and [`TelemetryError::Decode`] on a record that is no `Event`.
pub fn read_events(path: impl AsRef<Path>) -> Result<Vec<Event>> {
    let path = path.as_ref();
    let bytes = fs::read(path).map_err(io_error("read", path))?;
    let records = parse_records(&bytes).map_err(|e| TelemetryError::CorruptRecord {
        path: path.to_path_buf(),
        offset: e.offset,
        reason: e.reason,
    })?;
    records
        .into_iter()
        .map(|(offset, data)| {
            Event::decode(data.as_slice()).map_err(|source| TelemetryError::Decode {
                path: path.to_path_buf(),
                offset,
                source,
            })
        })
        .collect()
}

fn wall_time() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default()
        .as_secs_f64()
}

/// Creates `dir/base`, or `dir/base.1`, `dir/base.2`, ... if taken.
fn create_unique(dir: &Path, base: &str) -> Result<(PathBuf, File)> {
    let mut last_err = None;
    for n in 0..1000u32 {
        let name = if n == 0 {
            base.to_string()
        } else {
            format!("{base}.{n}")
        };
        let path = dir.join(name);
        match OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(f) => return Ok((path, f)),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => last_err = Some((path, e)),
            Err(e) => return Err(io_error("create", path)(e)),
        }
    }
    let (path, e) = last_err.unwrap_or_else(|| {
        (
            dir.join(base),
            io::Error::new(io::ErrorKind::AlreadyExists, "no free file name"),
        )
    });
    Err(io_error("create", path)(e))
}

/// The machine's host name made safe for a file name, or `"preco"`.
fn host_name() -> String {
    let raw = fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| fs::read_to_string("/etc/hostname"))
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .or_else(|| std::env::var("COMPUTERNAME").ok())
        .unwrap_or_default();
    sanitize_host(&raw)
}

fn sanitize_host(raw: &str) -> String {
    let clean: String = raw
        .trim()
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        .collect();
    let clean = clean.trim_matches('.');
    if clean.is_empty() {
        "preco".to_string()
    } else {
        clean.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tfrecord::masked_crc32c;

    fn temp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("preco-tb-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    /// Reads a TFRecord file by hand, independently of `parse_records`
    /// (the mask is spelled as TensorFlow writes it, hence the allow).
    #[allow(clippy::manual_rotate)]
    fn raw_records(bytes: &[u8]) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut pos = 0;
        while pos < bytes.len() {
            let len = u64::from_le_bytes(bytes[pos..pos + 8].try_into().unwrap()) as usize;
            let len_crc = u32::from_le_bytes(bytes[pos + 8..pos + 12].try_into().unwrap());
            let crc = crc32c::crc32c(&bytes[pos..pos + 8]);
            let masked = ((crc >> 15) | (crc << 17)).wrapping_add(0xa282_ead8);
            assert_eq!(len_crc, masked, "length CRC of record at {pos}");
            let data = &bytes[pos + 12..pos + 12 + len];
            let data_crc =
                u32::from_le_bytes(bytes[pos + 12 + len..pos + 16 + len].try_into().unwrap());
            assert_eq!(data_crc, masked_crc32c(data), "data CRC of record at {pos}");
            out.push(data.to_vec());
            pos += 16 + len;
        }
        assert_eq!(pos, bytes.len());
        out
    }

    #[test]
    fn scalars_round_trip_through_the_file() {
        let dir = temp_dir("scalars");
        let before = wall_time();
        let mut tb = TensorBoardWriter::new(&dir).unwrap();
        let name = tb.path().file_name().unwrap().to_str().unwrap().to_string();
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        let secs: u64 = name["events.out.tfevents.".len()..]
            .split('.')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        assert!(secs.abs_diff(before as u64) <= 2);

        let written = [
            ("loss", 0.5f32, 0i64),
            ("loss", -1.25, 10),
            ("reward/mean", 0.0, 10),
            ("reward/mean", 3.0e7, -1),
            ("loss", f32::INFINITY, 1 << 40),
        ];
        for &(tag, v, step) in &written {
            tb.add_scalar(tag, v, step).unwrap();
        }
        // Flushed after each scalar: readable while the writer is alive.
        let bytes = fs::read(tb.path()).unwrap();
        let records = raw_records(&bytes);
        assert_eq!(records.len(), 1 + written.len());

        let first = Event::decode(records[0].as_slice()).unwrap();
        assert_eq!(first.file_version.as_deref(), Some(FILE_VERSION));
        assert!(first.summary.is_none());
        assert!((first.wall_time - before).abs() < 5.0);

        for (rec, &(tag, v, step)) in records[1..].iter().zip(&written) {
            let e = Event::decode(rec.as_slice()).unwrap();
            assert_eq!(e.step, step);
            assert!(e.file_version.is_none());
            assert!(e.wall_time >= first.wall_time - 1e-3);
            let s = e.summary.as_ref().unwrap();
            assert_eq!(s.value.len(), 1);
            assert_eq!(s.value[0].tag, tag);
            assert_eq!(s.value[0].simple_value, Some(v));
        }

        // The public reader agrees.
        let events = read_events(tb.path()).unwrap();
        let scalars: Vec<_> = events.iter().flat_map(Event::scalars).collect();
        let expected: Vec<_> = written
            .iter()
            .map(|&(t, v, s)| (s, t.to_string(), v))
            .collect();
        assert_eq!(scalars, expected);
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn several_scalars_in_one_event() {
        let dir = temp_dir("multi");
        let mut tb = TensorBoardWriter::new(&dir).unwrap();
        tb.add_scalars(7, &[("a", 1.0), ("b", 2.0)]).unwrap();
        let events = read_events(tb.path()).unwrap();
        assert_eq!(events.len(), 2);
        assert_eq!(
            events[1].scalars(),
            [(7, "a".to_string(), 1.0), (7, "b".to_string(), 2.0)]
        );
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn two_writers_in_one_second_get_distinct_files() {
        let dir = temp_dir("unique");
        let a = TensorBoardWriter::new(&dir).unwrap();
        let b = TensorBoardWriter::new(&dir).unwrap();
        assert_ne!(a.path(), b.path());
        assert_eq!(fs::read_dir(&dir).unwrap().count(), 2);
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn corrupt_files_are_reported() {
        let dir = temp_dir("corrupt");
        let mut tb = TensorBoardWriter::new(&dir).unwrap();
        tb.add_scalar("x", 1.0, 1).unwrap();
        let path = tb.path().to_path_buf();
        drop(tb);
        let mut bytes = fs::read(&path).unwrap();
        let n = bytes.len();
        bytes[n - 6] ^= 0x40; // inside the last record's data
        fs::write(&path, &bytes).unwrap();
        let err = read_events(&path).unwrap_err();
        assert!(matches!(err, TelemetryError::CorruptRecord { .. }), "{err}");
        assert!(err.to_string().contains("tfevents"), "{err}");

        // Valid framing around bytes that are no protobuf.
        fs::write(&path, crate::tfrecord::encode_record(&[0xff, 0xff])).unwrap();
        assert!(matches!(
            read_events(&path),
            Err(TelemetryError::Decode { offset: 0, .. })
        ));
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn host_names_are_sanitized() {
        assert_eq!(sanitize_host("node-1.example\n"), "node-1.example");
        assert_eq!(sanitize_host(""), "preco");
        assert_eq!(sanitize_host("../"), "preco");
        assert_eq!(sanitize_host("a/b c"), "abc");
        assert!(!host_name().is_empty());
    }
}
