//! The Slurm side of `pipeline status`: the work dir's newest submission, each array task's
//! state from `squeue`/`scontrol`, per study next to its store progress.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use super::parse::{JobId, TaskRow};
use super::submit::{JobsFile, latest_submission};
use crate::plan::{Action, Plan};
use crate::store::Store;

/// What `status` shows about the last submission.
#[derive(Clone, Debug, Serialize)]
pub struct SlurmView {
    /// `runs/<id>` of the submission.
    pub run_id: String,
    /// Per sbatch call: job id and how many tasks are in each state.
    pub steps: Vec<StepView>,
    /// Study → step kind (`gpu`, `cpu`, `abaqus`) → task state (`GONE` once Slurm forgot it).
    pub studies: BTreeMap<String, BTreeMap<String, String>>,
    /// Why Slurm could not be asked (states then unknown).
    pub error: Option<String>,
}

/// One sbatch call.
#[derive(Clone, Debug, Serialize)]
pub struct StepView {
    /// `gpu_0`, `report`, …
    pub name: String,
    /// Job id.
    pub job_id: Option<JobId>,
    /// State → number of tasks.
    pub states: BTreeMap<String, usize>,
}

/// The view, or `None` when the work dir has no real submission.
pub fn view(store: &Store) -> Option<SlurmView> {
    let (_, jobs) = latest_submission(store)?;
    let ids: Vec<JobId> = jobs.steps.iter().filter_map(|s| s.job_id).collect();
    let (rows, error) = match super::queue::query(&ids) {
        Ok(r) => (r, None),
        Err(e) => (BTreeMap::new(), Some(e)),
    };
    Some(build(&jobs, &rows, error))
}

/// Pure part of [`view`].
pub fn build(
    jobs: &JobsFile,
    rows: &BTreeMap<(JobId, Option<u32>), TaskRow>,
    error: Option<String>,
) -> SlurmView {
    let mut steps = Vec::new();
    let mut studies: BTreeMap<String, BTreeMap<String, String>> = BTreeMap::new();
    let state_of = |id: Option<JobId>, task: Option<u32>| -> String {
        let Some(id) = id else {
            return "NOT_SUBMITTED".into();
        };
        match rows.get(&(id, task)) {
            Some(r) => match &r.reason {
                Some(reason) if r.state.is_active() => format!("{}({reason})", r.state.name()),
                _ => r.state.name(),
            },
            None if error.is_some() => "UNKNOWN".into(),
            None => "GONE".into(),
        }
    };
    for s in &jobs.steps {
        let mut states: BTreeMap<String, usize> = BTreeMap::new();
        match s.chunk {
            Some(c) => {
                for t in 0..c.count {
                    let st = state_of(s.job_id, u32::try_from(t).ok());
                    *states
                        .entry(st.split('(').next().unwrap_or_default().to_string())
                        .or_default() += 1;
                    // Abaqus tasks index `decks` when the submission lists them
                    // (`<study>/<variant>` shows as the study's `abaqus/<variant>`).
                    if s.kind == "abaqus" && !jobs.decks.is_empty() {
                        if let Some(deck) = jobs.decks.get(c.offset + t) {
                            let (study, kind) = match deck.split_once('/') {
                                Some((study, v)) => (study, format!("abaqus/{v}")),
                                None => (deck.as_str(), s.kind.clone()),
                            };
                            studies
                                .entry(study.to_string())
                                .or_default()
                                .insert(kind, st.clone());
                        }
                        continue;
                    }
                    for i in c.task_studies(t) {
                        if let Some(study) = jobs.studies.get(i) {
                            studies
                                .entry(study.clone())
                                .or_default()
                                .insert(s.kind.clone(), st.clone());
                        }
                    }
                }
            }
            None => {
                let st = state_of(s.job_id, None);
                *states
                    .entry(st.split('(').next().unwrap_or_default().to_string())
                    .or_default() += 1;
            }
        }
        steps.push(StepView {
            name: s.name.clone(),
            job_id: s.job_id,
            states,
        });
    }
    SlurmView {
        run_id: jobs.run_id.clone(),
        steps,
        studies,
        error,
    }
}

/// Human-readable lines: one per sbatch call, one per study (store progress and task states).
pub fn render(v: &SlurmView, plan: &Plan) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nslurm: submission runs/{}{}",
        v.run_id,
        v.error
            .as_ref()
            .map(|e| format!(" ({e})"))
            .unwrap_or_default()
    );
    for st in &v.steps {
        let counts: Vec<String> = st
            .states
            .iter()
            .map(|(k, n)| format!("{n} {}", k.to_lowercase()))
            .collect();
        let id = st.job_id.map_or_else(|| "-".into(), |i| i.to_string());
        let _ = writeln!(s, "  {:<10} job {:<8} {}", st.name, id, counts.join(", "));
    }
    let width = v.studies.keys().map(String::len).max().unwrap_or(5).max(5);
    for (study, tasks) in &v.studies {
        let mine: Vec<_> = plan
            .jobs
            .iter()
            .filter(|j| &j.study == study && !matches!(j.action, Action::NotSelected))
            .collect();
        let done = mine
            .iter()
            .filter(|j| matches!(j.action, Action::Fresh))
            .count();
        let cells: Vec<String> = tasks.iter().map(|(k, st)| format!("{k}:{st}")).collect();
        let _ = writeln!(
            s,
            "  {study:<width$}  {done}/{} done  {}",
            mine.len(),
            cells.join("  ")
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::exec::slurm::layout::Chunk;
    use crate::exec::slurm::parse::{TaskState, parse_squeue};
    use crate::exec::slurm::submit::StepRecord;

    #[test]
    fn tasks_map_to_studies_through_chunk_offsets() {
        let step = |name: &str, kind: &str, chunk: Option<Chunk>, id: u64| StepRecord {
            name: name.into(),
            kind: kind.into(),
            chunk,
            array: None,
            after: vec![],
            job_id: Some(id),
        };
        let jobs = JobsFile {
            record_format: 1,
            cohort: "c".into(),
            run_id: "r".into(),
            dry_run: false,
            groups: vec![],
            studies: vec!["a".into(), "b".into(), "c".into()],
            decks: Vec::new(),
            studies_per_task: 1,
            packing: String::new(),
            steps: vec![
                step(
                    "cpu_0",
                    "cpu",
                    Some(Chunk {
                        offset: 0,
                        count: 2,
                        per_task: 1,
                        studies: 2,
                    }),
                    10,
                ),
                step(
                    "cpu_1",
                    "cpu",
                    Some(Chunk {
                        offset: 2,
                        count: 1,
                        per_task: 1,
                        studies: 1,
                    }),
                    11,
                ),
                step("report", "report", None, 12),
            ],
        };
        let rows: BTreeMap<_, _> =
            parse_squeue("10|1|RUNNING|None\n11|0|PENDING|Priority\n12|N/A|PENDING|Dependency\n")
                .expect("parses")
                .into_iter()
                .map(|r| ((r.array_job, r.task), r))
                .collect();
        let v = build(&jobs, &rows, None);
        assert_eq!(v.studies["a"]["cpu"], "GONE");
        assert_eq!(v.studies["b"]["cpu"], "RUNNING");
        assert_eq!(v.studies["c"]["cpu"], "PENDING(Priority)");
        assert_eq!(v.steps[2].states["PENDING"], 1);
        assert_eq!(v.steps[0].states.get("GONE"), Some(&1));
        let v = build(&jobs, &BTreeMap::new(), Some("no slurm".into()));
        assert_eq!(v.studies["a"]["cpu"], "UNKNOWN");
        assert!(TaskState::Running.is_active());
    }

    #[test]
    fn a_packed_task_shows_for_each_of_its_studies() {
        let jobs = JobsFile {
            record_format: 2,
            cohort: "c".into(),
            run_id: "r".into(),
            dry_run: false,
            groups: vec![],
            studies: (0..5).map(|i| format!("s{i}")).collect(),
            decks: Vec::new(),
            studies_per_task: 2,
            packing: String::new(),
            steps: vec![StepRecord {
                name: "cpu_0".into(),
                kind: "cpu".into(),
                chunk: Some(Chunk {
                    offset: 0,
                    count: 3,
                    per_task: 2,
                    studies: 5,
                }),
                array: None,
                after: vec![],
                job_id: Some(10),
            }],
        };
        let rows: BTreeMap<_, _> = parse_squeue("10|1|RUNNING|None\n10|2|PENDING|Priority\n")
            .expect("parses")
            .into_iter()
            .map(|r| ((r.array_job, r.task), r))
            .collect();
        let v = build(&jobs, &rows, None);
        assert_eq!(v.studies["s0"]["cpu"], "GONE");
        assert_eq!(v.studies["s2"]["cpu"], "RUNNING");
        assert_eq!(v.studies["s3"]["cpu"], "RUNNING");
        assert_eq!(v.studies["s4"]["cpu"], "PENDING(Priority)");
        assert_eq!(v.steps[0].states["RUNNING"], 1);
    }
}
