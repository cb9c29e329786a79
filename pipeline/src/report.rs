//! Run records (`runs/<id>/{plan.json, events.jsonl, summary.json}`, `runs/latest`) and the
//! console: an indicatif bar for the cohort, a line per finished study, or JSON lines.
//!
//! Everything with a timestamp lives here, never in the store, so store artifacts stay
//! byte-identical between a clean run and a resumed one.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use serde::Serialize;

use crate::key::CacheKey;
use crate::plan::{Action, Job, Plan};
use crate::stages::StageError;
use crate::store::Store;

// What the executors (`crate::exec`, local and Slurm) report per job; defined here, where the
// run records consume them, so that this module imports nothing from `exec`.

/// Final state of one job.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum Status {
    /// Output is published (`cached`: it already was).
    Done { cached: bool },
    /// The job (or planning it) failed.
    Failed { error: StageError },
    /// Not run.
    Skipped { reason: String },
}

/// What happened to one job.
#[derive(Clone, Debug, Serialize)]
pub struct Outcome {
    /// Final state.
    #[serde(flatten)]
    pub status: Status,
    /// Wall time of the attempt, if one was made.
    pub duration_s: Option<f64>,
}

/// Progress events, in order, for the reporter.
#[derive(Debug)]
pub enum ExecEvent<'a> {
    /// A job was handed to a worker.
    Started { index: usize, job: &'a Job },
    /// A job reached its final state (including cached, blocked and skipped jobs).
    Finished {
        index: usize,
        job: &'a Job,
        outcome: &'a Outcome,
    },
}

/// Version of `plan.json`, `events.jsonl` and `summary.json`.
pub const RUN_RECORD_FORMAT: u32 = 1;

/// One line of `events.jsonl` (and of `--json` output): `{"event": <name>, "t": <seconds since
/// the run started>, …}` with the fields below, every name in snake case. The closed set of what
/// a run reports; `pipeline/src/README.md` documents it, [`RUN_RECORD_FORMAT`] versions it.
#[derive(Debug, Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum RunEvent<'a> {
    /// The plan is made: how many jobs, how many of them will run.
    RunStarted {
        cohort: &'a str,
        run_id: &'a str,
        jobs: usize,
        to_run: usize,
    },
    /// One planned job and the planner's decision (`run`, `cached`, …).
    JobPlanned {
        study: &'a str,
        stage: &'a str,
        /// The job's variant (`deck/<variant>` jobs only).
        #[serde(skip_serializing_if = "Option::is_none")]
        variant: Option<&'a str>,
        key: Option<&'a CacheKey>,
        decision: String,
    },
    /// A job was handed to a worker.
    JobStarted {
        study: &'a str,
        stage: &'a str,
        /// The job's variant (`deck/<variant>` jobs only).
        #[serde(skip_serializing_if = "Option::is_none")]
        variant: Option<&'a str>,
        key: Option<&'a CacheKey>,
    },
    /// A job reached its final state: the [`Outcome`]'s `status`, its fields and `duration_s`.
    JobFinished {
        study: &'a str,
        stage: &'a str,
        /// The job's variant (`deck/<variant>` jobs only).
        #[serde(skip_serializing_if = "Option::is_none")]
        variant: Option<&'a str>,
        #[serde(flatten)]
        outcome: &'a Outcome,
    },
    /// The run is over: its exit code and job counts.
    RunFinished { exit_code: u8, jobs: &'a Counts },
}

/// How much the console says.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputMode {
    /// Progress bar on stderr, a line per study, a closing summary.
    Human,
    /// Only failures and the closing summary.
    Quiet,
    /// JSON lines on stdout (every event, then the summary); nothing else on stdout.
    Json,
}

/// `runs/<id>/`, open for appending events.
pub struct RunRecord {
    /// `runs/<id>`.
    pub dir: PathBuf,
    /// `<id>`.
    pub id: String,
    /// UTC start time, RFC 3339.
    pub started: String,
    events: std::io::BufWriter<std::fs::File>,
    t0: Instant,
    json: bool,
}

impl RunRecord {
    /// Creates `runs/<UTC timestamp>-<pid>/`.
    pub fn create(store: &Store, mode: OutputMode) -> std::io::Result<RunRecord> {
        let now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default();
        let started = rfc3339(now.as_secs());
        let id = format!("{}-{}", started.replace([':', '-'], ""), std::process::id());
        let dir = store.runs_dir().join(&id);
        std::fs::create_dir_all(&dir)?;
        let events = std::io::BufWriter::new(std::fs::File::create(dir.join("events.jsonl"))?);
        Ok(RunRecord {
            dir,
            id,
            started,
            events,
            t0: Instant::now(),
            json: mode == OutputMode::Json,
        })
    }

    /// Writes `plan.json`.
    pub fn write_plan(&self, plan: &Plan) -> std::io::Result<()> {
        #[derive(Serialize)]
        struct PlanFile<'a> {
            record_format: u32,
            jobs: &'a [crate::plan::Job],
        }
        let bytes = serde_json::to_vec_pretty(&PlanFile {
            record_format: RUN_RECORD_FORMAT,
            jobs: &plan.jobs,
        })
        .map_err(std::io::Error::other)?;
        crate::store::write_atomic(&self.dir.join("plan.json"), &bytes)
    }

    /// Appends one event ([`RunEvent`]) with its time `t`.
    pub fn event(&mut self, event: &RunEvent<'_>) {
        let mut fields = serde_json::to_value(event).unwrap_or_default();
        if let serde_json::Value::Object(m) = &mut fields {
            m.insert(
                "t".into(),
                serde_json::json!((self.t0.elapsed().as_secs_f64() * 1000.0).round() / 1000.0),
            );
        }
        let line = serde_json::to_string(&fields).unwrap_or_default();
        let _ = writeln!(self.events, "{line}");
        if self.json {
            println!("{line}");
        }
    }

    /// Seconds since the run started.
    pub fn elapsed(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    /// Writes `summary.json`, then points `runs/latest` at this run.
    pub fn finish(mut self, summary: &Summary) -> std::io::Result<PathBuf> {
        self.events.flush()?;
        self.events.get_ref().sync_all()?;
        let bytes = serde_json::to_vec_pretty(summary).map_err(std::io::Error::other)?;
        let path = self.dir.join("summary.json");
        crate::store::write_atomic(&path, &bytes)?;
        let runs = self
            .dir
            .parent()
            .ok_or_else(|| std::io::Error::other("run dir has no parent"))?;
        let tmp = runs.join(format!(
            "{}latest.{}",
            crate::store::TEMP_PREFIX,
            std::process::id()
        ));
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(&self.id, &tmp)?;
        std::fs::rename(&tmp, runs.join("latest"))?;
        Ok(path)
    }
}

/// `summary.json`.
#[derive(Debug, Serialize)]
pub struct Summary {
    /// [`RUN_RECORD_FORMAT`].
    pub record_format: u32,
    /// Cohort name.
    pub cohort: String,
    /// Run id (`runs/<id>`).
    pub run_id: String,
    /// UTC start.
    pub started: String,
    /// Wall time.
    pub duration_s: f64,
    /// Process exit code of this run.
    pub exit_code: u8,
    /// Job counts.
    pub jobs: Counts,
    /// One entry per study, in cohort order, each listing every stage.
    pub studies: Vec<StudySummary>,
}

/// Job counts of a run.
#[derive(Debug, Default, Serialize, PartialEq, Eq)]
pub struct Counts {
    /// Ran and succeeded.
    pub ran: usize,
    /// Already done.
    pub cached: usize,
    /// Failed.
    pub failed: usize,
    /// Not run.
    pub skipped: usize,
}

/// One study in `summary.json`.
#[derive(Debug, Serialize)]
pub struct StudySummary {
    /// Study id.
    pub id: String,
    /// `done` (every selected stage done), `failed` (some job failed or was skipped
    /// because of a failure), or `incomplete` (some stage not selected).
    pub status: &'static str,
    /// Source CT.
    pub ct: PathBuf,
    /// Every stage.
    pub stages: Vec<StageSummary>,
}

/// One study × stage in `summary.json`.
#[derive(Debug, Serialize)]
pub struct StageSummary {
    /// Stage id.
    pub stage: &'static str,
    /// The variant a `deck/<variant>` job builds (COHORT.md, "Study variants").
    #[serde(skip_serializing_if = "Option::is_none")]
    pub variant: Option<String>,
    /// `done`, `failed` or `skipped`.
    pub status: &'static str,
    /// Done without running (already in the store).
    pub cached: bool,
    /// Why it ran (plan reason), when it did.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Error text (failed) or skip reason (skipped).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Error class (failed only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error_kind: Option<crate::stages::StageErrorKind>,
    /// Attempt wall time.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// Cache key.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    /// Browsable output, relative to the work dir (done only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub output: Option<String>,
}

/// Builds the summary from the plan and the outcomes.
pub fn summarize(
    cohort: &crate::cohort::Cohort,
    plan: &Plan,
    outcomes: &[Outcome],
    run: &RunRecord,
    exit_code: u8,
) -> Summary {
    let mut counts = Counts::default();
    let mut studies: Vec<StudySummary> = cohort
        .studies
        .iter()
        .map(|s| StudySummary {
            id: s.info.id.clone(),
            status: "done",
            ct: s.info.ct.clone(),
            stages: Vec::new(),
        })
        .collect();
    for (job, o) in plan.jobs.iter().zip(outcomes) {
        let reason = match &job.action {
            Action::Run { reason } => Some(reason.to_string()),
            _ => None,
        };
        let (status, cached, error, error_kind) = match &o.status {
            Status::Done { cached } => {
                if *cached {
                    counts.cached += 1
                } else {
                    counts.ran += 1
                }
                ("done", *cached, None, None)
            }
            Status::Failed { error } => {
                counts.failed += 1;
                (
                    "failed",
                    false,
                    Some(error.message.clone()),
                    Some(error.kind),
                )
            }
            Status::Skipped { reason } => {
                counts.skipped += 1;
                ("skipped", false, Some(reason.clone()), None)
            }
        };
        let st = &mut studies[job.study_index];
        match (&o.status, &job.action) {
            (Status::Failed { .. }, _) => st.status = "failed",
            (Status::Skipped { .. }, Action::NotSelected) if st.status == "done" => {
                st.status = "incomplete"
            }
            (Status::Skipped { .. }, Action::NotSelected) => {}
            (Status::Skipped { .. }, _) => st.status = "failed",
            _ => {}
        }
        st.stages.push(StageSummary {
            stage: job.stage,
            variant: job.variant.clone(),
            status,
            cached,
            reason: if cached { None } else { reason },
            error,
            error_kind,
            duration_s: o.duration_s.map(|d| (d * 1000.0).round() / 1000.0),
            key: job.key.as_ref().map(|k| k.0.clone()),
            output: (status == "done").then(|| format!("studies/{}/{}", job.study, job.name())),
        });
    }
    Summary {
        record_format: RUN_RECORD_FORMAT,
        cohort: cohort.name.clone(),
        run_id: run.id.clone(),
        started: run.started.clone(),
        duration_s: (run.elapsed() * 1000.0).round() / 1000.0,
        exit_code,
        jobs: counts,
        studies,
    }
}

/// The console side of a run.
pub struct Console {
    mode: OutputMode,
    bar: Option<indicatif::ProgressBar>,
    /// Per study: jobs not yet final, first start, failed?
    studies: BTreeMap<String, StudyProgress>,
}

struct StudyProgress {
    pending: usize,
    ran: usize,
    started: Option<Instant>,
    failure: Option<String>,
}

impl Console {
    /// A console for `plan`; the bar counts the jobs that will run.
    pub fn new(mode: OutputMode, plan: &Plan) -> Console {
        let to_run = plan.to_run() as u64;
        let bar = (mode == OutputMode::Human && to_run > 0).then(|| {
            let bar = indicatif::ProgressBar::new(to_run);
            if let Ok(style) = indicatif::ProgressStyle::with_template(
                "{bar:30} {pos}/{len} jobs  {elapsed}  {msg}",
            ) {
                bar.set_style(style);
            }
            bar
        });
        let mut studies = BTreeMap::new();
        for j in &plan.jobs {
            studies
                .entry(j.study.clone())
                .or_insert(StudyProgress {
                    pending: 0,
                    ran: 0,
                    started: None,
                    failure: None,
                })
                .pending += 1;
        }
        Console { mode, bar, studies }
    }

    /// Prints a line above the bar (stderr).
    pub fn line(&self, text: &str) {
        match &self.bar {
            // A hidden bar (stderr is not a terminal) would swallow the line.
            Some(bar) if !bar.is_hidden() => bar.println(text),
            _ => eprintln!("{text}"),
        }
    }

    /// Feeds an executor event.
    pub fn on_event(&mut self, ev: &ExecEvent<'_>) {
        match ev {
            ExecEvent::Started { job, .. } => {
                if let Some(s) = self.studies.get_mut(&job.study) {
                    s.started.get_or_insert_with(Instant::now);
                }
                if let Some(bar) = &self.bar {
                    bar.set_message(format!("{}/{}", job.study, job.name()));
                }
            }
            ExecEvent::Finished { job, outcome, .. } => {
                let ran = outcome.duration_s.is_some();
                if ran && let Some(bar) = &self.bar {
                    bar.inc(1);
                }
                let Some(s) = self.studies.get_mut(&job.study) else {
                    return;
                };
                s.pending -= 1;
                s.ran += usize::from(ran);
                if let Status::Failed { error } = &outcome.status {
                    s.failure
                        .get_or_insert_with(|| format!("{}: {}", job.name(), error.message));
                }
                if s.pending == 0 && (s.ran > 0 || s.failure.is_some()) {
                    let secs = s.started.map(|t| t.elapsed().as_secs_f64()).unwrap_or(0.0);
                    let text = match &s.failure {
                        Some(f) => format!("FAILED {}  {f}", job.study),
                        None => format!("done   {}  {} job(s) in {secs:.2} s", job.study, s.ran),
                    };
                    if self.mode == OutputMode::Human
                        || (self.mode != OutputMode::Human && s.failure.is_some())
                    {
                        self.line(&text);
                    }
                }
            }
        }
    }

    /// Clears the bar and prints the closing line.
    pub fn finish(&self, summary: &Summary, summary_path: &Path) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
        if self.mode == OutputMode::Json {
            return;
        }
        let failed = summary
            .studies
            .iter()
            .filter(|s| s.status == "failed")
            .count();
        let c = &summary.jobs;
        eprintln!(
            "{} studies ({} failed); jobs: {} ran, {} cached, {} failed, {} skipped; {:.2} s\nsummary: {}",
            summary.studies.len(),
            failed,
            c.ran,
            c.cached,
            c.failed,
            c.skipped,
            summary.duration_s,
            summary_path.display()
        );
    }
}

/// Seconds since the epoch as `YYYY-MM-DDTHH:MM:SSZ` (civil-from-days, proleptic Gregorian).
pub fn rfc3339(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The keys of each event's line: the `events.jsonl` format as documented in
    /// `pipeline/src/README.md`, which the closed enum must keep.
    #[test]
    fn every_event_serialises_to_its_documented_line() {
        let key = CacheKey("k1".into());
        let done = Outcome {
            status: Status::Done { cached: false },
            duration_s: Some(1.5),
        };
        let failed = Outcome {
            status: Status::Failed {
                error: StageError::new(crate::stages::StageErrorKind::InvalidInput, "bad"),
            },
            duration_s: None,
        };
        let counts = Counts::default();
        let cases: Vec<(RunEvent, serde_json::Value)> = vec![
            (
                RunEvent::RunStarted {
                    cohort: "c",
                    run_id: "r",
                    jobs: 3,
                    to_run: 2,
                },
                serde_json::json!({"event": "run_started", "cohort": "c", "run_id": "r", "jobs": 3, "to_run": 2}),
            ),
            (
                RunEvent::JobPlanned {
                    study: "s",
                    stage: "crop",
                    variant: None,
                    key: Some(&key),
                    decision: "run".into(),
                },
                serde_json::json!({"event": "job_planned", "study": "s", "stage": "crop", "key": "k1", "decision": "run"}),
            ),
            (
                RunEvent::JobStarted {
                    study: "s",
                    stage: "crop",
                    variant: None,
                    key: None,
                },
                serde_json::json!({"event": "job_started", "study": "s", "stage": "crop", "key": null}),
            ),
            (
                RunEvent::JobFinished {
                    study: "s",
                    stage: "crop",
                    variant: None,
                    outcome: &done,
                },
                serde_json::json!({"event": "job_finished", "study": "s", "stage": "crop", "status": "done", "cached": false, "duration_s": 1.5}),
            ),
            (
                RunEvent::JobFinished {
                    study: "s",
                    stage: "crop",
                    variant: None,
                    outcome: &failed,
                },
                serde_json::json!({"event": "job_finished", "study": "s", "stage": "crop", "status": "failed", "error": {"kind": "invalid_input", "message": "bad"}, "duration_s": null}),
            ),
        ];
        for (event, want) in cases {
            assert_eq!(
                serde_json::to_value(&event).expect("json"),
                want,
                "{event:?}"
            );
        }
        let fin = serde_json::to_value(RunEvent::RunFinished {
            exit_code: 100,
            jobs: &counts,
        })
        .expect("json");
        assert_eq!(fin["event"], "run_finished");
        assert_eq!(fin["exit_code"], 100);
        assert_eq!(fin["jobs"], serde_json::to_value(&counts).expect("json"));
    }

    #[test]
    fn rfc3339_matches_known_instants() {
        assert_eq!(super::rfc3339(0), "1970-01-01T00:00:00Z");
        assert_eq!(super::rfc3339(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(super::rfc3339(1_796_000_000), "2026-11-30T00:53:20Z");
    }
}
