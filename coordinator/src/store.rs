//! The coordinator's durable job store: one redb file (decisions D22).
//! Every change to a job is one committed write transaction, so a restart
//! (or a crash) loses no job and no state change that was acknowledged.

use crate::spec::RunSpec;
use preco_proto::v1;
use prost::Message;
use redb::{Database, ReadableTable, TableDefinition};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

const JOBS: TableDefinition<&str, &[u8]> = TableDefinition::new("jobs");
const META: TableDefinition<&str, u64> = TableDefinition::new("meta");
/// A job's metrics rows by (job, iteration), as the learner reported them
/// (protobuf `IterationMetrics`; decisions D58).
const ITERATIONS: TableDefinition<(&str, u32), &[u8]> = TableDefinition::new("iterations");
/// A job's evaluations by (job, iteration) (protobuf `EvaluationResult`).
const EVALUATIONS: TableDefinition<(&str, u32), &[u8]> = TableDefinition::new("evaluations");

/// One page of a job's history (decisions D58).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HistoryPage {
    /// Metrics rows, by iteration.
    pub iterations: Vec<v1::IterationMetrics>,
    /// Evaluations of the iterations the page covers, by iteration.
    pub evaluations: Vec<v1::EvaluationResult>,
    /// Where the next page starts; `None` on the last page.
    pub next_iteration: Option<u32>,
}

/// Errors of the job store.
#[derive(Debug, thiserror::Error)]
#[error("job store {path}: {message}")]
pub struct StoreError {
    /// The store file.
    pub path: PathBuf,
    /// What failed.
    pub message: String,
}

/// What a job does.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum JobKind {
    /// Training on the job's tasks.
    Pretrain,
    /// A new run from a finished job's weights.
    Finetune,
    /// Evaluation of a finished job's policy.
    Evaluate,
}

/// Where a job is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum JobState {
    /// Waiting for a learner.
    Queued,
    /// On a learner.
    Running,
    /// Finished; artifacts can be fetched.
    Succeeded,
    /// Failed; see the error.
    Failed,
    /// Cancelled by a client.
    Cancelled,
}

impl JobState {
    /// No further changes.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }
}

/// A job as stored.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobRecord {
    /// Id (`job-000001`, ...).
    pub job_id: String,
    /// Kind.
    pub kind: JobKind,
    /// The run as submitted.
    pub spec: RunSpec,
    /// Source job of a fine-tune or evaluate job.
    pub from_job: Option<String>,
    /// The resolved training config (JSON), fixed at submission; a CuCo
    /// job's is its current curriculum stage's (decisions D48).
    pub train_config: String,
    /// A CuCo job's curriculum.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cuco: Option<crate::cuco::CucoConfig>,
    /// State.
    pub state: JobState,
    /// Iterations completed.
    pub iteration: usize,
    /// Iterations planned.
    pub iterations: usize,
    /// Why it failed.
    pub error: String,
    /// Last mean evaluation return.
    pub last_eval: Option<f64>,
    /// The learner running it.
    pub learner: Option<String>,
    /// Artifacts uploaded.
    pub artifacts: Vec<String>,
    /// Who submitted it (a token's name; empty without tokens).
    #[serde(default)]
    pub owner: String,
    /// Milliseconds since the epoch.
    pub created_ms: i64,
    /// Milliseconds since the epoch.
    pub updated_ms: i64,
}

/// The store.
#[derive(Debug)]
pub struct JobStore {
    db: Database,
    path: PathBuf,
}

impl JobStore {
    /// Opens (or creates) the store file.
    pub fn open(path: &Path) -> Result<JobStore, StoreError> {
        let err = |m: String| StoreError {
            path: path.to_path_buf(),
            message: m,
        };
        if let Some(dir) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
        }
        let db = Database::create(path).map_err(|e| err(e.to_string()))?;
        let store = JobStore {
            db,
            path: path.to_path_buf(),
        };
        store.write(|tx| {
            tx.open_table(JOBS)?;
            tx.open_table(META)?;
            tx.open_table(ITERATIONS)?;
            tx.open_table(EVALUATIONS)?;
            Ok(())
        })?;
        Ok(store)
    }

    fn err(&self, e: impl std::fmt::Display) -> StoreError {
        StoreError {
            path: self.path.clone(),
            message: e.to_string(),
        }
    }

    fn write<T>(
        &self,
        f: impl FnOnce(&redb::WriteTransaction) -> Result<T, Box<dyn std::error::Error>>,
    ) -> Result<T, StoreError> {
        let tx = self.db.begin_write().map_err(|e| self.err(e))?;
        let out = f(&tx).map_err(|e| self.err(e))?;
        tx.commit().map_err(|e| self.err(e))?;
        Ok(out)
    }

    /// The next job id (`job-000001`, counting up, never reused).
    pub fn next_id(&self) -> Result<String, StoreError> {
        let n = self.write(|tx| {
            let mut t = tx.open_table(META)?;
            let n = t.get("next_job")?.map_or(1, |v| v.value());
            t.insert("next_job", n + 1)?;
            Ok(n)
        })?;
        Ok(format!("job-{n:06}"))
    }

    /// Writes a job (insert or replace).
    pub fn put(&self, job: &JobRecord) -> Result<(), StoreError> {
        let bytes = serde_json::to_vec(job).map_err(|e| self.err(e))?;
        self.write(|tx| {
            tx.open_table(JOBS)?
                .insert(job.job_id.as_str(), bytes.as_slice())?;
            Ok(())
        })
    }

    /// Writes what a learner reported of one of a job's iterations, with the
    /// job's new record (none for a job that has ended: its late reports
    /// join the history only), in one transaction: the job's progress and
    /// its history never disagree after a crash. A row or evaluation
    /// reported again (a learner that resumed from an earlier checkpoint)
    /// replaces the old.
    pub fn put_progress(
        &self,
        job_id: &str,
        job: Option<&JobRecord>,
        metrics: Option<&v1::IterationMetrics>,
        evaluation: Option<&v1::EvaluationResult>,
    ) -> Result<(), StoreError> {
        let record = job
            .map(serde_json::to_vec)
            .transpose()
            .map_err(|e| self.err(e))?;
        self.write(|tx| {
            if let Some(bytes) = &record {
                tx.open_table(JOBS)?.insert(job_id, bytes.as_slice())?;
            }
            if let Some(m) = metrics {
                tx.open_table(ITERATIONS)?
                    .insert((job_id, m.iteration), m.encode_to_vec().as_slice())?;
            }
            if let Some(e) = evaluation {
                tx.open_table(EVALUATIONS)?
                    .insert((job_id, e.iteration), e.encode_to_vec().as_slice())?;
            }
            Ok(())
        })
    }

    /// Up to `rows` of a job's metrics rows from iteration `from` on, with
    /// the evaluations of the iterations they cover (all later ones too on
    /// the last page).
    pub fn history(&self, job_id: &str, from: u32, rows: usize) -> Result<HistoryPage, StoreError> {
        let tx = self.db.begin_read().map_err(|e| self.err(e))?;
        let range = (job_id, from)..=(job_id, u32::MAX);
        let mut page = HistoryPage::default();
        let t = tx.open_table(ITERATIONS).map_err(|e| self.err(e))?;
        for row in t.range(range.clone()).map_err(|e| self.err(e))? {
            let (k, v) = row.map_err(|e| self.err(e))?;
            let iteration = k.value().1;
            if page.iterations.len() == rows {
                page.next_iteration = Some(iteration);
                break;
            }
            page.iterations.push(
                v1::IterationMetrics::decode(v.value())
                    .map_err(|e| self.err(format!("job {job_id} iteration {iteration}: {e}")))?,
            );
        }
        let end = page.next_iteration.unwrap_or(u32::MAX);
        let t = tx.open_table(EVALUATIONS).map_err(|e| self.err(e))?;
        for row in t.range(range).map_err(|e| self.err(e))? {
            let (k, v) = row.map_err(|e| self.err(e))?;
            let iteration = k.value().1;
            if iteration >= end {
                break;
            }
            page.evaluations.push(
                v1::EvaluationResult::decode(v.value()).map_err(|e| {
                    self.err(format!("job {job_id} evaluation at {iteration}: {e}"))
                })?,
            );
        }
        Ok(page)
    }

    /// A job by id.
    pub fn get(&self, job_id: &str) -> Result<Option<JobRecord>, StoreError> {
        let tx = self.db.begin_read().map_err(|e| self.err(e))?;
        let t = tx.open_table(JOBS).map_err(|e| self.err(e))?;
        match t.get(job_id).map_err(|e| self.err(e))? {
            None => Ok(None),
            Some(v) => serde_json::from_slice(v.value())
                .map(Some)
                .map_err(|e| self.err(format!("job {job_id}: {e}"))),
        }
    }

    /// Every job, by id.
    pub fn list(&self) -> Result<Vec<JobRecord>, StoreError> {
        let tx = self.db.begin_read().map_err(|e| self.err(e))?;
        let t = tx.open_table(JOBS).map_err(|e| self.err(e))?;
        let mut out = Vec::new();
        for row in t.iter().map_err(|e| self.err(e))? {
            let (k, v) = row.map_err(|e| self.err(e))?;
            out.push(
                serde_json::from_slice(v.value())
                    .map_err(|e| self.err(format!("job {}: {e}", k.value())))?,
            );
        }
        Ok(out)
    }
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jobs_survive_reopening_and_ids_count_up() {
        let dir = std::env::temp_dir().join(format!("preco-store-{}", std::process::id()));
        std::fs::remove_dir_all(&dir).ok();
        let path = dir.join("jobs.redb");
        let store = JobStore::open(&path).unwrap();
        let id = store.next_id().unwrap();
        assert_eq!(id, "job-000001");
        let job = JobRecord {
            job_id: id.clone(),
            kind: JobKind::Pretrain,
            spec: RunSpec::default(),
            from_job: None,
            train_config: "{}".into(),
            cuco: None,
            state: JobState::Queued,
            iteration: 0,
            iterations: 3,
            error: String::new(),
            last_eval: None,
            learner: None,
            artifacts: vec![],
            owner: String::new(),
            created_ms: now_ms(),
            updated_ms: now_ms(),
        };
        store.put(&job).unwrap();
        drop(store);
        let store = JobStore::open(&path).unwrap();
        assert_eq!(store.get(&id).unwrap(), Some(job));
        assert_eq!(store.next_id().unwrap(), "job-000002");
        assert_eq!(store.list().unwrap().len(), 1);
        assert!(store.get("nope").unwrap().is_none());
        std::fs::remove_dir_all(&dir).ok();
    }
}
