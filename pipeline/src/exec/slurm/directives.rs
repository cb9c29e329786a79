//! `sbatch` options and the submission steps (which array, after what). Pure.
//!
//! Resource options live in the scripts as `#SBATCH` lines (so a script can be read and
//! resubmitted by hand); what depends on the submission — `--array`, `--dependency`, the log
//! path — goes on the `sbatch` command line, where no quoting is needed.

use std::path::{Path, PathBuf};

use super::layout::{Chunk, Group, array_spec, chunks};
use super::profile::{Profile, Resources};

/// The `#SBATCH` options of one job: name, requeue policy (the profile's, unless `requeue`
/// overrides it), partition, account, time, memory, CPUs, GPUs, licences, extras, in that
/// order.
pub fn resource_directives(
    job_name: &str,
    res: &Resources,
    profile: &Profile,
    licenses: Option<&str>,
    requeue: Option<bool>,
) -> Vec<String> {
    let mut d = vec![format!("--job-name={job_name}")];
    d.push(if requeue.unwrap_or(profile.requeue) {
        "--requeue".into()
    } else {
        "--no-requeue".into()
    });
    if let Some(p) = res.partition.as_ref().or(profile.partition.as_ref()) {
        d.push(format!("--partition={p}"));
    }
    if let Some(a) = &profile.account {
        d.push(format!("--account={a}"));
    }
    if let Some(q) = &profile.qos {
        d.push(format!("--qos={q}"));
    }
    if let Some(t) = &res.time {
        d.push(format!("--time={t}"));
    }
    if let Some(m) = &res.mem {
        d.push(format!("--mem={m}"));
    }
    if let Some(c) = res.cpus {
        d.push(format!("--cpus-per-task={c}"));
    }
    match (res.gpus.unwrap_or(0), &res.gpu_type) {
        (0, _) => {}
        (n, Some(t)) => d.push(format!("--gres=gpu:{t}:{n}")),
        (n, None) => d.push(format!("--gres=gpu:{n}")),
    }
    if let Some(l) = licenses {
        d.push(format!("--licenses={l}"));
    }
    d.extend(profile.extra.iter().cloned());
    d.extend(res.extra.iter().cloned());
    d
}

/// A job name Slurm and humans can read: `pl-<cohort>-<what>`, cohort reduced to
/// `[A-Za-z0-9._-]` and 40 characters.
pub fn job_name(cohort: &str, what: &str) -> String {
    let clean: String = cohort
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .take(40)
        .collect();
    format!("pl-{clean}-{what}")
}

/// How a step waits for an earlier one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DepKind {
    /// Task `i` waits for task `i` of the other array to exit 0.
    AfterCorr,
    /// Waits until the other job ends in any state.
    AfterAny,
}

/// One `sbatch` call of a submission.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Step {
    /// Shell variable name in `submit.sh` and key in `jobs.json`: `gpu_0`, `cpu_1`, `report`, `abaqus_0`.
    pub name: String,
    /// `gpu`, `cpu`, `report`, `abaqus`.
    pub kind: String,
    /// The study slice (array steps).
    pub chunk: Option<Chunk>,
    /// The batch script.
    pub script: PathBuf,
    /// Command-line options (`--array`, `--output`), without the dependency.
    pub options: Vec<String>,
    /// Arguments after the script (the chunk offset).
    pub script_args: Vec<String>,
    /// Steps (indices into the step list) this one waits for.
    pub after: Vec<(DepKind, usize)>,
}

/// Paths the steps refer to.
pub struct StepPaths<'a> {
    /// `runs/<id>/slurm`.
    pub slurm_dir: &'a Path,
}

/// The steps of one submission: per group, one array per chunk of `per_task` studies per
/// task (chunk `k` of group `g+1` waits `aftercorr` on chunk `k` of group `g`: the same
/// studies); optionally the Abaqus arrays, one deck per task (an analysis takes hours) over
/// `abaqus_decks` (the study index of each deck of `decks.txt`: one per study, or one per
/// variant of a study with deck variants), chunked on their own and each waiting `afterany`
/// for the last group's arrays that hold its decks' studies (with packing their task ids do
/// not correspond, so no `aftercorr`; a study without a deck fails its own task);
/// then the report job, `afterany` on everything.
pub fn submission_steps(
    groups: &[Group],
    n_studies: usize,
    per_task: usize,
    profile: &Profile,
    paths: &StepPaths<'_>,
    abaqus_decks: Option<&[usize]>,
) -> Vec<Step> {
    let mut steps: Vec<Step> = Vec::new();
    let slices = chunks(n_studies, profile.max_array_size, per_task);
    let array_step = |kind: &str, k: usize, c: Chunk, after: Vec<(DepKind, usize)>| Step {
        name: format!("{kind}_{k}"),
        kind: kind.to_string(),
        chunk: Some(c),
        script: paths.slurm_dir.join(format!("{kind}.sbatch")),
        options: vec![
            format!("--array={}", array_spec(c, profile.throttle)),
            format!(
                "--output={}",
                paths.slurm_dir.join("%x-%A_%a.log").display()
            ),
            "--open-mode=append".into(),
        ],
        script_args: if kind == "abaqus" {
            vec![c.offset.to_string()]
        } else {
            vec![c.offset.to_string(), c.per_task.to_string()]
        },
        after,
    };
    let mut previous: Vec<usize> = Vec::new();
    for g in groups {
        let mut this = Vec::new();
        for (k, &c) in slices.iter().enumerate() {
            let after = previous
                .get(k)
                .map(|&p| vec![(DepKind::AfterCorr, p)])
                .unwrap_or_default();
            this.push(steps.len());
            steps.push(array_step(g.name, k, c, after));
        }
        previous = this;
    }
    if let Some(decks) = abaqus_decks {
        for (k, c) in chunks(decks.len(), profile.max_array_size, 1)
            .into_iter()
            .enumerate()
        {
            // The last group's arrays that hold any of this chunk's decks' studies (decks are
            // in study order).
            let of_chunk = &decks[c.offset..c.offset + c.n_studies()];
            let studies =
                of_chunk.first().copied().unwrap_or(0)..of_chunk.last().map_or(0, |&s| s + 1);
            let after = previous
                .iter()
                .zip(&slices)
                .filter(|(_, s)| s.offset < studies.end && studies.start < s.offset + s.n_studies())
                .map(|(&p, _)| (DepKind::AfterAny, p))
                .collect();
            steps.push(array_step("abaqus", k, c, after));
        }
    }
    if !steps.is_empty() {
        let after = (0..steps.len()).map(|i| (DepKind::AfterAny, i)).collect();
        steps.push(Step {
            name: "report".into(),
            kind: "report".into(),
            chunk: None,
            script: paths.slurm_dir.join("report.sbatch"),
            options: vec![
                format!("--output={}", paths.slurm_dir.join("%x-%j.log").display()),
                "--open-mode=append".into(),
            ],
            script_args: Vec::new(),
            after,
        });
    }
    steps
}

/// The `--dependency` option of a step given the job ids of earlier steps (`None` when it
/// waits for nothing). Tasks whose dependency can never be met are cancelled
/// (`--kill-on-invalid-dep=yes`) rather than left pending forever, so `afterany` fires.
pub fn dependency_options(step: &Step, ids: &[String]) -> Vec<String> {
    if step.after.is_empty() {
        return Vec::new();
    }
    let mut corr = Vec::new();
    let mut any = Vec::new();
    for &(kind, i) in &step.after {
        let id = ids.get(i).cloned().unwrap_or_default();
        match kind {
            DepKind::AfterCorr => corr.push(id),
            DepKind::AfterAny => any.push(id),
        }
    }
    let mut parts = Vec::new();
    if !corr.is_empty() {
        parts.push(format!("aftercorr:{}", corr.join(":")));
    }
    if !any.is_empty() {
        parts.push(format!("afterany:{}", any.join(":")));
    }
    vec![
        format!("--dependency={}", parts.join(",")),
        "--kill-on-invalid-dep=yes".into(),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::exec::slurm::layout::stage_groups;
    use crate::stages::testing;

    fn profile() -> Profile {
        Profile::parse(
            "partition: batch\naccount: cardio\nthrottle: 50\ngroups:\n  gpu: { partition: gpu, time: '02:00:00', mem: 16G, cpus: 4 }\n  cpu: { time: '04:00:00', mem: 8G, cpus: 2, extra: ['--constraint=skylake'] }\n",
            Path::new("p.yaml"),
        )
        .expect("profile")
    }

    #[test]
    fn gpu_group_gets_gres_and_its_partition() {
        let p = profile();
        let d = resource_directives("pl-demo-gpu", &p.group("gpu"), &p, None, None);
        assert_eq!(
            d,
            [
                "--job-name=pl-demo-gpu",
                "--no-requeue",
                "--partition=gpu",
                "--account=cardio",
                "--time=02:00:00",
                "--mem=16G",
                "--cpus-per-task=4",
                "--gres=gpu:1"
            ]
        );
        let d = resource_directives("pl-demo-cpu", &p.group("cpu"), &p, None, None);
        assert!(d.contains(&"--partition=batch".to_string()));
        assert!(d.contains(&"--constraint=skylake".to_string()));
        assert!(!d.iter().any(|x| x.starts_with("--gres")));
    }

    #[test]
    fn gpus_zero_omits_gres() {
        let p = Profile::parse("groups: { gpu: { gpus: 0 } }\n", Path::new("ci.yaml"))
            .expect("profile");
        let d = resource_directives("x", &p.group("gpu"), &p, None, None);
        assert!(!d.iter().any(|x| x.starts_with("--gres")), "{d:?}");
    }

    #[test]
    fn job_names_are_sanitised() {
        assert_eq!(job_name("my cohort/2024", "gpu"), "pl-my_cohort_2024-gpu");
    }

    #[test]
    fn steps_chain_groups_per_chunk_and_report_waits_for_all() {
        let groups = stage_groups(testing::registry());
        let p = profile();
        let dir = Path::new("/w/runs/r1/slurm");
        let steps = submission_steps(
            &groups,
            2500,
            1,
            &p,
            &StepPaths { slurm_dir: dir },
            Some(&one_deck_each(2500)),
        );
        let names: Vec<&str> = steps.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "gpu_0", "gpu_1", "gpu_2", "cpu_0", "cpu_1", "cpu_2", "abaqus_0", "abaqus_1",
                "abaqus_2", "report"
            ]
        );
        assert_eq!(steps[3].after, vec![(DepKind::AfterCorr, 0)]);
        // Abaqus waits for the last group's array of the same studies.
        assert_eq!(steps[6].after, vec![(DepKind::AfterAny, 3)]);
        assert_eq!(steps[8].after, vec![(DepKind::AfterAny, 5)]);
        assert_eq!(steps[8].script_args, ["2002"]);
        assert_eq!(steps[9].after.len(), 9);
        assert_eq!(steps[2].options[0], "--array=0-497%50");
        assert_eq!(steps[2].script_args, ["2002", "1"]);
        assert_eq!(steps[4].script, dir.join("cpu.sbatch"));
        let ids: Vec<String> = (100..110).map(|i| i.to_string()).collect();
        assert_eq!(
            dependency_options(&steps[4], &ids),
            ["--dependency=aftercorr:101", "--kill-on-invalid-dep=yes"]
        );
        assert_eq!(dependency_options(&steps[0], &ids), Vec::<String>::new());
        assert_eq!(
            dependency_options(&steps[9], &ids)[0],
            "--dependency=afterany:100:101:102:103:104:105:106:107:108"
        );
    }

    #[test]
    fn packed_groups_share_their_tasks_and_abaqus_gets_one_study_per_task() {
        let groups = stage_groups(testing::registry());
        let p = profile();
        let dir = Path::new("/w/runs/r1/slurm");
        // 12 studies, 4 per task: 3 tasks per group; 12 Abaqus tasks.
        let steps = submission_steps(
            &groups,
            12,
            4,
            &p,
            &StepPaths { slurm_dir: dir },
            Some(&one_deck_each(12)),
        );
        let names: Vec<&str> = steps.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["gpu_0", "cpu_0", "abaqus_0", "report"]);
        assert_eq!(steps[0].options[0], "--array=0-2%50");
        assert_eq!(steps[1].options[0], "--array=0-2%50");
        assert_eq!(steps[0].script_args, ["0", "4"]);
        assert_eq!(steps[1].after, vec![(DepKind::AfterCorr, 0)]);
        assert_eq!(steps[2].options[0], "--array=0-11%50");
        assert_eq!(steps[2].after, vec![(DepKind::AfterAny, 1)]);
        // 2,500 studies, 2 per task, arrays ≤ 1001: group chunks of 2,002 and 498 studies;
        // Abaqus chunks 0..1001 and 1001..2002 wait for the first, 2002..2500 for the second.
        let steps = submission_steps(
            &groups,
            2500,
            2,
            &p,
            &StepPaths { slurm_dir: dir },
            Some(&one_deck_each(2500)),
        );
        let names: Vec<&str> = steps.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "gpu_0", "gpu_1", "cpu_0", "cpu_1", "abaqus_0", "abaqus_1", "abaqus_2", "report"
            ]
        );
        assert_eq!(steps[4].after, vec![(DepKind::AfterAny, 2)]);
        assert_eq!(steps[5].after, vec![(DepKind::AfterAny, 2)]);
        assert_eq!(steps[6].after, vec![(DepKind::AfterAny, 3)]);
    }

    /// One deck per study (a cohort without deck variants).
    fn one_deck_each(n: usize) -> Vec<usize> {
        (0..n).collect()
    }

    #[test]
    fn abaqus_tasks_cover_every_variant_deck() {
        let groups = stage_groups(testing::registry());
        let p = profile();
        let dir = Path::new("/w/runs/r1/slurm");
        // 700 studies, 3 deck variants each: 2,100 Abaqus tasks in arrays ≤ 1001, each
        // waiting for the group chunks holding its decks' studies (700 studies, 1 per task:
        // one chunk per group).
        let decks: Vec<usize> = (0..700).flat_map(|s| [s, s, s]).collect();
        let steps = submission_steps(
            &groups,
            700,
            1,
            &p,
            &StepPaths { slurm_dir: dir },
            Some(&decks),
        );
        let names: Vec<&str> = steps.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "gpu_0", "cpu_0", "abaqus_0", "abaqus_1", "abaqus_2", "report"
            ]
        );
        assert_eq!(steps[2].options[0], "--array=0-1000%50");
        assert_eq!(steps[4].options[0], "--array=0-97%50");
        assert_eq!(steps[4].script_args, ["2002"]);
        assert!(
            steps[2..5]
                .iter()
                .all(|s| s.after == vec![(DepKind::AfterAny, 1)])
        );
        // 2,500 studies, 2 per task (group chunks of 2,002 and 498 studies), 2 decks each:
        // the Abaqus chunk of decks 4,004..5,000 (studies 2,002..2,500) waits for the second.
        let decks: Vec<usize> = (0..2500).flat_map(|s| [s, s]).collect();
        let steps = submission_steps(
            &groups,
            2500,
            2,
            &p,
            &StepPaths { slurm_dir: dir },
            Some(&decks),
        );
        let ab: Vec<&Step> = steps.iter().filter(|s| s.kind == "abaqus").collect();
        assert_eq!(ab.len(), 5);
        assert_eq!(ab[1].after, vec![(DepKind::AfterAny, 2)]);
        // decks 2,002..3,003 are studies 1,001..1,501: the first group chunk
        assert_eq!(ab[2].after, vec![(DepKind::AfterAny, 2)]);
        // decks 3,003..4,004 are studies 1,501..2,002: the first
        assert_eq!(ab[3].after, vec![(DepKind::AfterAny, 2)]);
        assert_eq!(ab[4].after, vec![(DepKind::AfterAny, 3)]);
    }

    #[test]
    fn no_studies_no_steps() {
        let groups = stage_groups(testing::registry());
        assert!(
            submission_steps(
                &groups,
                0,
                1,
                &profile(),
                &StepPaths {
                    slurm_dir: Path::new("/x")
                },
                None
            )
            .is_empty()
        );
    }
}
