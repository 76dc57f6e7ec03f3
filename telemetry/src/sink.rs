//! CSV and TensorBoard together.

use crate::csv::header_line;
use crate::{io_error, CsvLog, Result, TelemetryError, TensorBoardWriter};
use std::fs;
use std::path::{Path, PathBuf};

/// Name of the CSV file a [`MetricsSink`] writes in its directory.
pub const CSV_FILE_NAME: &str = "metrics.csv";

/// One metrics destination for a training run: `metrics.csv` (columns
/// `step` followed by the metric columns) plus a TensorBoard event file, both in
/// one directory.
///
/// Each [`MetricsSink::record`] writes one CSV row and one scalar per metric
/// given; a metric left out of a record is `NaN` in that CSV row and absent from
/// TensorBoard at that step. Reopening a directory appends to its
/// `metrics.csv` (the columns must match) and starts a new event file.
///
/// See the crate-level example.
#[derive(Debug)]
pub struct MetricsSink {
    columns: Vec<String>,
    csv: CsvLog,
    tensorboard: TensorBoardWriter,
    row: Vec<f64>,
    given: Vec<bool>,
    scalars: Vec<(usize, f32)>,
}

/// The first column of every metrics CSV: the iteration ("step").
pub const STEP_COLUMN: &str = "step";

impl MetricsSink {
    /// Opens the sink in `dir` (created if missing) for the metric `columns`,
    /// which must be distinct, non-empty, free of control characters, and
    /// not `"step"`.
    pub fn new(dir: impl AsRef<Path>, columns: &[&str]) -> Result<MetricsSink> {
        let dir = dir.as_ref();
        if columns.is_empty() {
            return Err(TelemetryError::NoColumns);
        }
        let mut all = Vec::with_capacity(columns.len() + 1);
        all.push(STEP_COLUMN);
        all.extend_from_slice(columns);
        // Validate before touching the file system.
        header_line(&all)?;
        fs::create_dir_all(dir).map_err(io_error("create directory", dir))?;
        let csv = CsvLog::open(dir.join(CSV_FILE_NAME), &all)?;
        let tensorboard = TensorBoardWriter::new(dir)?;
        Ok(MetricsSink {
            columns: columns.iter().map(|c| c.to_string()).collect(),
            csv,
            tensorboard,
            row: vec![0.0; columns.len() + 1],
            given: vec![false; columns.len()],
            scalars: Vec::with_capacity(columns.len()),
        })
    }

    /// Opens the sink like [`MetricsSink::new`] for a run resumed at step
    /// `step`: rows of `metrics.csv` from `step` on (written after the
    /// checkpoint the run resumes from) are cut first, so every step has one
    /// row.
    pub fn resume_at(dir: impl AsRef<Path>, columns: &[&str], step: i64) -> Result<MetricsSink> {
        let path = dir.as_ref().join(CSV_FILE_NAME);
        if let Ok(text) = fs::read_to_string(&path) {
            let mut kept = String::with_capacity(text.len());
            for (i, line) in text.lines().enumerate() {
                let row_step = line.split(',').next().and_then(|s| s.parse::<f64>().ok());
                let keep = i == 0 || row_step.is_some_and(|s| s < step as f64);
                if keep {
                    kept.push_str(line);
                    kept.push('\n');
                }
            }
            if kept.len() != text.len() {
                preco_fsio::write_atomic(&path, kept.as_bytes()).map_err(|e| {
                    TelemetryError::Io {
                        action: e.action,
                        path: e.path,
                        source: e.source,
                    }
                })?;
            }
        }
        MetricsSink::new(dir, columns)
    }

    /// Records the metrics of training step `step`: one CSV row and, for each
    /// `(name, value)` pair, one TensorBoard scalar tagged `name` (all in one
    /// event, as `f32`). Each name must be one of the columns, at most once;
    /// nothing is written if one is not.
    pub fn record(&mut self, step: i64, values: &[(&str, f64)]) -> Result<()> {
        self.given.fill(false);
        self.scalars.clear();
        self.row[0] = step as f64;
        self.row[1..].fill(f64::NAN);
        for &(name, value) in values {
            let i = self
                .columns
                .iter()
                .position(|c| c == name)
                .ok_or_else(|| TelemetryError::UnknownColumn(name.to_string()))?;
            if std::mem::replace(&mut self.given[i], true) {
                return Err(TelemetryError::DuplicateValue(name.to_string()));
            }
            self.row[i + 1] = value;
            self.scalars.push((i, value as f32));
        }
        self.csv.write_row(&self.row)?;
        let tagged: Vec<(&str, f32)> = self
            .scalars
            .iter()
            .map(|&(i, v)| (self.columns[i].as_str(), v))
            .collect();
        self.tensorboard.add_scalars(step, &tagged)
    }

    /// The metric columns (without `step`).
    pub fn columns(&self) -> &[String] {
        &self.columns
    }

    /// Path of the CSV file.
    pub fn csv_path(&self) -> &Path {
        self.csv.path()
    }

    /// Path of the TensorBoard event file.
    pub fn event_path(&self) -> &Path {
        self.tensorboard.path()
    }

    /// The directory holding both files.
    pub fn dir(&self) -> PathBuf {
        self.csv
            .path()
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::read_events;

    fn temp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("preco-sink-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn writes_csv_rows_and_scalars() {
        let dir = temp_dir("basic");
        let mut sink = MetricsSink::new(&dir, &["loss", "reward"]).unwrap();
        assert_eq!(sink.dir(), dir);
        sink.record(0, &[("loss", 1.0), ("reward", -2.0)]).unwrap();
        sink.record(5, &[("reward", 3.5), ("loss", 0.75)]).unwrap(); // any order
        sink.record(9, &[]).unwrap();
        assert_eq!(
            fs::read_to_string(sink.csv_path()).unwrap(),
            "step,loss,reward\n0,1,-2\n5,0.75,3.5\n9,NaN,NaN\n"
        );
        let events = read_events(sink.event_path()).unwrap();
        assert_eq!(events.len(), 4);
        let scalars: Vec<_> = events.iter().flat_map(|e| e.scalars()).collect();
        assert_eq!(
            scalars,
            [
                (0, "loss".to_string(), 1.0),
                (0, "reward".to_string(), -2.0),
                (5, "reward".to_string(), 3.5),
                (5, "loss".to_string(), 0.75),
            ]
        );
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_records_write_nothing() {
        let dir = temp_dir("bad");
        let mut sink = MetricsSink::new(&dir, &["loss"]).unwrap();
        assert!(matches!(
            sink.record(1, &[("los", 1.0)]),
            Err(TelemetryError::UnknownColumn(n)) if n == "los"
        ));
        assert!(matches!(
            sink.record(1, &[("loss", 1.0), ("loss", 2.0)]),
            Err(TelemetryError::DuplicateValue(_))
        ));
        assert_eq!(fs::read_to_string(sink.csv_path()).unwrap(), "step,loss\n");
        assert_eq!(read_events(sink.event_path()).unwrap().len(), 1);
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_columns_and_reopening() {
        let dir = temp_dir("reopen");
        assert!(matches!(
            MetricsSink::new(&dir, &[]),
            Err(TelemetryError::NoColumns)
        ));
        assert!(matches!(
            MetricsSink::new(&dir, &[STEP_COLUMN]),
            Err(TelemetryError::DuplicateColumn(_))
        ));
        assert!(!dir.exists(), "validation happens before creating anything");

        MetricsSink::new(&dir, &["a"])
            .unwrap()
            .record(1, &[("a", 1.0)])
            .unwrap();
        MetricsSink::new(&dir, &["a"])
            .unwrap()
            .record(2, &[("a", 2.0)])
            .unwrap();
        assert_eq!(
            fs::read_to_string(dir.join(CSV_FILE_NAME)).unwrap(),
            "step,a\n1,1\n2,2\n"
        );
        let err = MetricsSink::new(&dir, &["b"]).unwrap_err();
        assert!(matches!(err, TelemetryError::HeaderMismatch { .. }));
        assert!(err.to_string().contains(CSV_FILE_NAME), "{err}");
        fs::remove_dir_all(&dir).unwrap();
    }
}
