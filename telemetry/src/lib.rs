//! # preco-telemetry
//!
//! Writers for training metrics:
//!
//! - [`CsvLog`]: a CSV file with a fixed header row, one row of numbers per call,
//!   flushed after each row; reopening appends after checking the header.
//! - [`TensorBoardWriter`]: a TensorBoard event file
//!   (`events.out.tfevents.<unix_secs>.<hostname>`) of scalar summaries, in
//!   TFRecord framing with masked CRC32C checksums ([`tfrecord`]) around
//!   protobuf-encoded [`event::Event`]s.
//! - [`MetricsSink`]: both at once, one CSV row and one scalar per metric.
//!
//! ```
//! use preco_telemetry::{read_events, MetricsSink};
//!
//! let dir = std::env::temp_dir().join(format!("preco-telemetry-doc-{}", std::process::id()));
//! let mut sink = MetricsSink::new(&dir, &["reward", "loss"])?;
//! sink.record(0, &[("reward", 1.5), ("loss", 0.25)])?;
//! sink.record(1, &[("reward", 2.0)])?; // missing metrics: NaN in the CSV, no scalar
//!
//! let csv = std::fs::read_to_string(sink.csv_path()).unwrap();
//! assert_eq!(csv, "step,reward,loss\n0,1.5,0.25\n1,2,NaN\n");
//! let scalars: Vec<_> = read_events(sink.event_path())?
//!     .iter()
//!     .flat_map(|e| e.scalars())
//!     .collect();
//! assert_eq!(scalars, [(0, "reward".to_string(), 1.5), (0, "loss".into(), 0.25), (1, "reward".into(), 2.0)]);
//! # std::fs::remove_dir_all(&dir).unwrap();
//! # Ok::<(), preco_telemetry::TelemetryError>(())
//! ```

#![warn(missing_docs)]

mod csv;
pub mod event;
mod sink;
mod tensorboard;
pub mod tfrecord;

pub use csv::{read_csv, CsvLog, CsvTable};
pub use sink::{MetricsSink, CSV_FILE_NAME, STEP_COLUMN};
pub use tensorboard::{read_events, TensorBoardWriter, FILE_VERSION};

use std::io;
use std::path::PathBuf;
use thiserror::Error;

/// Why a metrics file could not be opened, written or read.
#[derive(Debug, Error)]
pub enum TelemetryError {
    /// A file-system operation failed.
    #[error("{action} {}: {source}", path.display())]
    Io {
        /// What was being done ("open", "write", ...).
        action: &'static str,
        /// The file or directory concerned.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: io::Error,
    },
    /// An existing CSV file's header differs from the columns asked for.
    #[error("{}: existing header {found:?} does not match the columns {expected:?}", path.display())]
    HeaderMismatch {
        /// The CSV file.
        path: PathBuf,
        /// The header line these columns produce.
        expected: String,
        /// The first line found in the file.
        found: String,
    },
    /// A row with a different number of values than there are columns.
    #[error("{}: row has {got} values, the header has {expected} columns", path.display())]
    RowLength {
        /// The CSV file.
        path: PathBuf,
        /// Number of columns.
        expected: usize,
        /// Number of values given.
        got: usize,
    },
    /// A metrics file read back is not what [`CsvLog`] writes.
    #[error("{}: line {line}: {why}", path.display())]
    Malformed {
        /// The file.
        path: PathBuf,
        /// Its 1-based line.
        line: usize,
        /// What is wrong.
        why: String,
    },
    /// No columns were given.
    #[error("a metrics log needs at least one column")]
    NoColumns,
    /// The same column name was given twice.
    #[error("column {0:?} is given more than once")]
    DuplicateColumn(String),
    /// A column name that is empty or holds a line break or another control character.
    #[error("column name {0:?} is empty or contains a control character")]
    InvalidColumnName(String),
    /// A metric that is not one of the sink's columns.
    #[error("metric {0:?} is not one of the columns")]
    UnknownColumn(String),
    /// The same metric was given twice in one record.
    #[error("metric {0:?} is given more than once in one record")]
    DuplicateValue(String),
    /// A TFRecord with a bad length, a bad checksum or a truncated body.
    #[error("{}: corrupt record at byte {offset}: {reason}", path.display())]
    CorruptRecord {
        /// The event file.
        path: PathBuf,
        /// Byte offset of the record's start.
        offset: u64,
        /// What is wrong.
        reason: String,
    },
    /// A record whose data is not a valid `Event` protobuf.
    #[error("{}: record at byte {offset} is not a valid Event: {source}", path.display())]
    Decode {
        /// The event file.
        path: PathBuf,
        /// Byte offset of the record's start.
        offset: u64,
        /// The protobuf error.
        #[source]
        source: prost::DecodeError,
    },
}

/// Result type of this crate.
pub type Result<T, E = TelemetryError> = std::result::Result<T, E>;

pub(crate) fn io_error(
    action: &'static str,
    path: impl Into<PathBuf>,
) -> impl FnOnce(io::Error) -> TelemetryError {
    let path = path.into();
    move |source| TelemetryError::Io {
        action,
        path,
        source,
    }
}
