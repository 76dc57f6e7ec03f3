//! CSV metrics log with a fixed header.

use crate::{io_error, Result, TelemetryError};
use std::collections::HashSet;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// A CSV file of numeric rows under a fixed header.
///
/// [`CsvLog::open`] creates the file with its header row, or, if it already
/// exists and is not empty, checks that its first line is the same header and
/// appends to it. Each [`CsvLog::write_row`] writes one whole line and flushes it.
/// Column names holding a comma or a double quote are quoted as CSV requires;
/// values are written with Rust's shortest round-trip formatting (`NaN`, `inf`
/// and `-inf` for non-finite values).
///
/// ```
/// use preco_telemetry::CsvLog;
/// let path = std::env::temp_dir().join(format!("preco-csv-doc-{}.csv", std::process::id()));
/// # let _ = std::fs::remove_file(&path);
/// let mut log = CsvLog::open(&path, &["step", "reward"])?;
/// log.write_row(&[0.0, 1.25])?;
/// drop(log);
/// let mut log = CsvLog::open(&path, &["step", "reward"])?; // appends
/// log.write_row(&[1.0, 2.5])?;
/// assert_eq!(std::fs::read_to_string(&path).unwrap(), "step,reward\n0,1.25\n1,2.5\n");
/// assert!(CsvLog::open(&path, &["step", "loss"]).is_err()); // header differs
/// # std::fs::remove_file(&path).unwrap();
/// # Ok::<(), preco_telemetry::TelemetryError>(())
/// ```
#[derive(Debug)]
pub struct CsvLog {
    path: PathBuf,
    columns: Vec<String>,
    file: File,
    line: String,
}

impl CsvLog {
    /// Opens `path` for appending rows under the header `columns`, creating the
    /// file (not its directory) with the header row if it does not exist or is
    /// empty.
    ///
    /// Fails with [`TelemetryError::HeaderMismatch`] if the file's first line
    /// is not exactly the header these columns produce, and with
    /// [`TelemetryError::NoColumns`], [`TelemetryError::DuplicateColumn`] or
    /// [`TelemetryError::InvalidColumnName`] for bad column lists.
    pub fn open(path: impl AsRef<Path>, columns: &[&str]) -> Result<CsvLog> {
        let path = path.as_ref().to_path_buf();
        let header = header_line(columns)?;
        let mut file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(&path)
            .map_err(io_error("open", &path))?;
        let len = file.metadata().map_err(io_error("inspect", &path))?.len();
        if len == 0 {
            file.write_all(header.as_bytes())
                .and_then(|()| file.write_all(b"\n"))
                .and_then(|()| file.flush())
                .map_err(io_error("write", &path))?;
        } else {
            let mut first = String::new();
            BufReader::new(&mut file)
                .take(header.len() as u64 + 4096)
                .read_line(&mut first)
                .map_err(io_error("read", &path))?;
            let found = first.trim_end_matches(['\n', '\r']);
            if found != header {
                return Err(TelemetryError::HeaderMismatch {
                    path,
                    expected: header,
                    found: found.to_string(),
                });
            }
            // A file cut off mid-row (a crash) gets its last line ended, so the
            // next row starts on a line of its own.
            let mut last = [0u8; 1];
            file.seek(SeekFrom::End(-1))
                .and_then(|_| file.read_exact(&mut last))
                .map_err(io_error("read", &path))?;
            if last[0] != b'\n' {
                file.write_all(b"\n").map_err(io_error("write", &path))?;
            }
        }
        Ok(CsvLog {
            path,
            columns: columns.iter().map(|c| c.to_string()).collect(),
            file,
            line: String::new(),
        })
    }

    /// Appends one row; `values` must have one value per column.
    pub fn write_row(&mut self, values: &[f64]) -> Result<()> {
        if values.len() != self.columns.len() {
            return Err(TelemetryError::RowLength {
                path: self.path.clone(),
                expected: self.columns.len(),
                got: values.len(),
            });
        }
        self.line.clear();
        push_row_line(&mut self.line, values);
        self.file
            .write_all(self.line.as_bytes())
            .and_then(|()| self.file.flush())
            .map_err(io_error("write", &self.path))
    }

    /// The column names, in order.
    pub fn columns(&self) -> &[String] {
        &self.columns
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// A metrics CSV read back: its columns and numeric rows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CsvTable {
    /// Column names, in order.
    pub columns: Vec<String>,
    /// Rows, each one value per column.
    pub rows: Vec<Vec<f64>>,
}

impl CsvTable {
    /// Adds a row of named values: a name not seen before becomes a new last
    /// column (NaN in the rows before), and a column the row does not name
    /// is NaN in it. A name given twice keeps its last value.
    pub fn push_named_row(&mut self, values: impl IntoIterator<Item = (String, f64)>) {
        let mut row = vec![f64::NAN; self.columns.len()];
        for (name, value) in values {
            match self.columns.iter().position(|c| *c == name) {
                Some(k) => row[k] = value,
                None => {
                    self.columns.push(name);
                    for r in &mut self.rows {
                        r.push(f64::NAN);
                    }
                    row.push(value);
                }
            }
        }
        self.rows.push(row);
    }

    /// The table as the text [`CsvLog`] writes: the header line, then one
    /// line per row. Fails as [`CsvLog::open`] does for bad column names.
    pub fn to_csv(&self) -> Result<String> {
        let names: Vec<&str> = self.columns.iter().map(String::as_str).collect();
        let mut text = header_line(&names)?;
        text.push('\n');
        for row in &self.rows {
            push_row_line(&mut text, row);
        }
        Ok(text)
    }

    /// The values of column `name`, row by row; `None` if there is no such
    /// column.
    pub fn column(&self, name: &str) -> Option<Vec<f64>> {
        let k = self.columns.iter().position(|c| c == name)?;
        Some(self.rows.iter().map(|r| r[k]).collect())
    }
}

/// Reads a file [`CsvLog`] wrote. A last line without its line break (cut
/// off by a crash, or being written now) is left out; any other row that is
/// not one number per column is an error naming its line and column.
pub fn read_csv(path: impl AsRef<Path>) -> Result<CsvTable> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(io_error("read", path))?;
    let malformed = |line: usize, why: String| TelemetryError::Malformed {
        path: path.to_path_buf(),
        line,
        why,
    };
    let mut lines = text.split_terminator('\n');
    let header = lines
        .next()
        .ok_or_else(|| malformed(1, "the file is empty (no header)".into()))?;
    let columns = parse_header(header.trim_end_matches('\r'))
        .ok_or_else(|| malformed(1, format!("header {header:?} is not a CSV line")))?;
    let mut lines: Vec<&str> = lines.collect();
    if !text.ends_with('\n') {
        // Every row is written as one whole line: one without its line
        // break was cut off (or is being written).
        lines.pop();
    }
    let mut rows = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate() {
        let cells: Vec<&str> = line.trim_end_matches('\r').split(',').collect();
        if cells.len() != columns.len() {
            return Err(malformed(
                i + 2,
                format!("{} values under {} columns", cells.len(), columns.len()),
            ));
        }
        let row: std::result::Result<Vec<f64>, String> = cells
            .iter()
            .zip(&columns)
            .map(|(c, name)| {
                c.trim()
                    .parse::<f64>()
                    .map_err(|_| format!("column {name:?}: {c:?} is not a number"))
            })
            .collect();
        rows.push(row.map_err(|why| malformed(i + 2, why))?);
    }
    Ok(CsvTable { columns, rows })
}

/// The names of a header line [`header_line`] wrote: fields split at
/// commas, a quoted field's doubled quotes undone.
fn parse_header(line: &str) -> Option<Vec<String>> {
    let mut out = Vec::new();
    let mut chars = line.chars().peekable();
    loop {
        let mut field = String::new();
        if chars.peek() == Some(&'"') {
            chars.next();
            loop {
                match chars.next()? {
                    '"' if chars.peek() == Some(&'"') => {
                        chars.next();
                        field.push('"');
                    }
                    '"' => break,
                    c => field.push(c),
                }
            }
            match chars.next() {
                None => {
                    out.push(field);
                    return Some(out);
                }
                Some(',') => out.push(field),
                Some(_) => return None,
            }
        } else {
            let mut comma = false;
            for c in chars.by_ref() {
                if c == ',' {
                    comma = true;
                    break;
                }
                field.push(c);
            }
            out.push(field);
            if !comma {
                return Some(out);
            }
        }
    }
}

/// Checks the column list and returns its CSV header line (no line break).
/// One row's line, as every CSV here writes it: shortest round-trip values
/// separated by commas, then a line break.
fn push_row_line(out: &mut String, values: &[f64]) {
    use std::fmt::Write as _;
    for (i, v) in values.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        // Writing into a String cannot fail.
        let _ = write!(out, "{v}");
    }
    out.push('\n');
}

pub(crate) fn header_line(columns: &[&str]) -> Result<String> {
    if columns.is_empty() {
        return Err(TelemetryError::NoColumns);
    }
    let mut seen = HashSet::new();
    let mut out = String::new();
    for (i, &c) in columns.iter().enumerate() {
        if c.is_empty() || c.chars().any(char::is_control) {
            return Err(TelemetryError::InvalidColumnName(c.to_string()));
        }
        if !seen.insert(c) {
            return Err(TelemetryError::DuplicateColumn(c.to_string()));
        }
        if i > 0 {
            out.push(',');
        }
        if c.contains([',', '"']) || c.starts_with(' ') || c.ends_with(' ') {
            out.push('"');
            out.push_str(&c.replace('"', "\"\""));
            out.push('"');
        } else {
            out.push_str(c);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    #[test]
    fn named_rows_make_a_column_per_name_and_write_back_as_the_log_would() {
        let mut t = CsvTable::default();
        let row = |pairs: &[(&str, f64)]| -> Vec<(String, f64)> {
            pairs.iter().map(|(n, v)| (n.to_string(), *v)).collect()
        };
        t.push_named_row(row(&[("step", 0.0), ("train_score", 0.5)]));
        t.push_named_row(row(&[("step", 1.0), ("eval_score", 2.25)]));
        t.push_named_row(row(&[("eval_score", 3.0), ("step", 2.0)]));
        assert_eq!(t.columns, ["step", "train_score", "eval_score"]);
        let text = t.to_csv().unwrap();
        assert_eq!(
            text,
            "step,train_score,eval_score\n0,0.5,NaN\n1,NaN,2.25\n2,NaN,3\n"
        );
        let path = std::env::temp_dir().join(format!("preco-csv-named-{}.csv", std::process::id()));
        std::fs::write(&path, &text).unwrap();
        let back = read_csv(&path).unwrap();
        assert_eq!(back.to_csv().unwrap(), text, "read back, written again");
        std::fs::remove_file(&path).unwrap();
        assert!(CsvTable::default().to_csv().is_err(), "no columns");
    }

    fn temp_path(name: &str) -> PathBuf {
        let p = std::env::temp_dir().join(format!("preco-csv-{}-{name}", std::process::id()));
        let _ = fs::remove_file(&p);
        p
    }

    #[test]
    fn what_a_log_wrote_reads_back_with_quoted_names_and_non_finite_values() {
        let path = temp_path("read.csv");
        let names = ["step", "eval/Walker-v0", "a,b", "say \"hi\""];
        let mut log = CsvLog::open(&path, &names).unwrap();
        log.write_row(&[0.0, f64::NAN, 1.5, -2.0]).unwrap();
        log.write_row(&[1.0, 0.25, f64::INFINITY, 1e-300]).unwrap();
        drop(log);
        let t = read_csv(&path).unwrap();
        assert_eq!(t.columns, names);
        assert_eq!(t.rows.len(), 2);
        assert!(t.rows[0][1].is_nan());
        assert_eq!(t.rows[1], vec![1.0, 0.25, f64::INFINITY, 1e-300]);
        assert_eq!(t.column("a,b"), Some(vec![1.5, f64::INFINITY]));
        assert_eq!(t.column("nope"), None);
        fs::remove_file(&path).unwrap();
    }

    #[test]
    fn a_row_cut_off_at_the_end_is_left_out_and_a_bad_row_elsewhere_is_named() {
        let path = temp_path("cut.csv");
        fs::write(&path, "step,loss\n0,0.5\n1,0.2\n2,0.").unwrap();
        assert_eq!(
            read_csv(&path).unwrap().rows,
            vec![vec![0.0, 0.5], vec![1.0, 0.2]]
        );
        fs::write(&path, "step,loss\n0,0.5\n1\n2,0.1\n").unwrap();
        let e = read_csv(&path).unwrap_err().to_string();
        assert!(e.contains("line 3: 1 values under 2 columns"), "{e}");
        fs::write(&path, "step,loss\n0,x\n").unwrap();
        let e = read_csv(&path).unwrap_err().to_string();
        assert!(
            e.contains("line 2: column \"loss\": \"x\" is not a number"),
            "{e}"
        );
        fs::write(&path, "").unwrap();
        let e = read_csv(&path).unwrap_err().to_string();
        assert!(e.contains("line 1: the file is empty"), "{e}");
        fs::write(&path, "step,loss\n0,0.5").unwrap();
        assert_eq!(read_csv(&path).unwrap().rows, Vec::<Vec<f64>>::new());
        fs::write(&path, "\"unclosed,loss\n").unwrap();
        assert!(read_csv(&path).is_err());
        fs::write(&path, "a,\n1,2\n").unwrap();
        assert_eq!(read_csv(&path).unwrap().columns, ["a", ""]);
        fs::remove_file(&path).unwrap();
    }

    #[test]
    fn creates_appends_and_checks_header() {
        let path = temp_path("append.csv");
        let mut log = CsvLog::open(&path, &["step", "loss"]).unwrap();
        assert_eq!(log.columns(), ["step", "loss"]);
        log.write_row(&[0.0, 0.5]).unwrap();
        // Flushed after each row: visible before the log is dropped.
        assert_eq!(fs::read_to_string(&path).unwrap(), "step,loss\n0,0.5\n");
        drop(log);

        let mut log = CsvLog::open(&path, &["step", "loss"]).unwrap();
        log.write_row(&[1.0, f64::NAN]).unwrap();
        log.write_row(&[2.0, f64::NEG_INFINITY]).unwrap();
        assert_eq!(
            fs::read_to_string(&path).unwrap(),
            "step,loss\n0,0.5\n1,NaN\n2,-inf\n"
        );

        let err = CsvLog::open(&path, &["step", "reward"]).unwrap_err();
        match &err {
            TelemetryError::HeaderMismatch {
                path: p,
                expected,
                found,
            } => {
                assert_eq!(p, &path);
                assert_eq!(expected, "step,reward");
                assert_eq!(found, "step,loss");
            }
            other => panic!("unexpected error {other:?}"),
        }
        assert!(err.to_string().contains("append.csv"), "{err}");
        // Fewer columns (a prefix of the header) is a mismatch too.
        assert!(matches!(
            CsvLog::open(&path, &["step"]),
            Err(TelemetryError::HeaderMismatch { .. })
        ));
        fs::remove_file(&path).unwrap();
    }

    #[test]
    fn row_length_is_checked() {
        let path = temp_path("len.csv");
        let mut log = CsvLog::open(&path, &["a", "b", "c"]).unwrap();
        let err = log.write_row(&[1.0, 2.0]).unwrap_err();
        assert!(matches!(
            err,
            TelemetryError::RowLength {
                expected: 3,
                got: 2,
                ..
            }
        ));
        assert_eq!(fs::read_to_string(&path).unwrap(), "a,b,c\n");
        fs::remove_file(&path).unwrap();
    }

    #[test]
    fn bad_column_lists_are_rejected() {
        let path = temp_path("bad.csv");
        assert!(matches!(
            CsvLog::open(&path, &[]),
            Err(TelemetryError::NoColumns)
        ));
        assert!(matches!(
            CsvLog::open(&path, &["a", "a"]),
            Err(TelemetryError::DuplicateColumn(c)) if c == "a"
        ));
        assert!(matches!(
            CsvLog::open(&path, &["a\nb"]),
            Err(TelemetryError::InvalidColumnName(_))
        ));
        assert!(matches!(
            CsvLog::open(&path, &[""]),
            Err(TelemetryError::InvalidColumnName(_))
        ));
        // Nothing was created by the failed attempts.
        assert!(!path.exists());
    }

    #[test]
    fn quoted_header_round_trips() {
        let path = temp_path("quoted.csv");
        let cols = ["loss/policy", "a,b", "say \"hi\""];
        CsvLog::open(&path, &cols)
            .unwrap()
            .write_row(&[1.0, 2.0, 3.0])
            .unwrap();
        assert_eq!(
            fs::read_to_string(&path).unwrap(),
            "loss/policy,\"a,b\",\"say \"\"hi\"\"\"\n1,2,3\n"
        );
        // Reopening with the same columns matches the quoted header.
        CsvLog::open(&path, &cols).unwrap();
        fs::remove_file(&path).unwrap();
    }

    #[test]
    fn truncated_last_row_is_terminated() {
        let path = temp_path("trunc.csv");
        fs::write(&path, "x,y\n1,2\n3,").unwrap();
        CsvLog::open(&path, &["x", "y"])
            .unwrap()
            .write_row(&[5.0, 6.0])
            .unwrap();
        assert_eq!(fs::read_to_string(&path).unwrap(), "x,y\n1,2\n3,\n5,6\n");
        fs::remove_file(&path).unwrap();
    }

    #[test]
    fn missing_directory_names_the_file() {
        let path = std::env::temp_dir()
            .join("preco-no-such-dir-xyz")
            .join("m.csv");
        let err = CsvLog::open(&path, &["a"]).unwrap_err();
        assert!(matches!(err, TelemetryError::Io { .. }));
        assert!(err.to_string().contains("m.csv"), "{err}");
    }
}
