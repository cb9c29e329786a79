//! Stage groups and array layout: which stages one array task runs, and how the cohort's
//! studies are cut into arrays. Pure.
//!
//! Groups come from the registry's resource classes, so a new stage joins a group by
//! declaring its class: the `gpu` group is every GPU-class stage plus everything upstream of
//! one (so `load` goes with the first group); the `cpu` group is the rest. Upstream never
//! points from `gpu` into `cpu`, so `gpu` then `cpu` is a valid order. Without GPU stages
//! there is one group, `cpu`.
//!
//! Every group uses the same chunking and packing of the same study list, so task `i` of
//! chunk `k` holds the same studies in every group and downstream arrays can wait with
//! `aftercorr` (per task). A task holds `per_task` consecutive studies (`--studies-per-task`,
//! default [`default_studies_per_task`]).

use crate::stages::{Registry, ResourceClass};

/// Stages run by one array task, in topological order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Group {
    /// `gpu` or `cpu` (also the profile key and part of the job name).
    pub name: &'static str,
    /// What the tasks ask for.
    pub class: ResourceClass,
    /// Stage ids, topological.
    pub stages: Vec<&'static str>,
}

/// The stage groups of a registry, in submission order.
pub fn stage_groups(registry: &Registry) -> Vec<Group> {
    let gpu_ids: Vec<String> = registry
        .stages()
        .filter(|s| s.resources() == ResourceClass::Gpu)
        .map(|s| s.id().to_string())
        .collect();
    let gpu_side = registry.with_upstream(&gpu_ids);
    let (gpu, cpu): (Vec<&'static str>, Vec<&'static str>) = registry
        .ids()
        .into_iter()
        .partition(|id| gpu_side.contains(id));
    let mut groups = Vec::new();
    if !gpu.is_empty() {
        groups.push(Group {
            name: "gpu",
            class: ResourceClass::Gpu,
            stages: gpu,
        });
    }
    if !cpu.is_empty() {
        groups.push(Group {
            name: "cpu",
            class: ResourceClass::Cpu,
            stages: cpu,
        });
    }
    groups
}

/// One slice of the study list, submitted as one array: task `t` (`0..count`) runs the
/// studies `offset + t·per_task ..` (`per_task` of them, fewer in the last task), and the
/// chunk holds `studies` studies in all.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Chunk {
    /// Index of the first study.
    pub offset: usize,
    /// Number of tasks (≤ `MaxArraySize`).
    pub count: usize,
    /// Studies per task (`--studies-per-task`; 1 in submissions written before packing).
    #[serde(default = "one")]
    pub per_task: usize,
    /// Studies in the chunk (0 in submissions written before packing: then `count`).
    #[serde(default)]
    pub studies: usize,
}

fn one() -> usize {
    1
}

impl Chunk {
    /// Studies in the chunk.
    pub fn n_studies(&self) -> usize {
        if self.studies == 0 {
            self.count
        } else {
            self.studies
        }
    }

    /// Indices (into the submission's study list) of task `t`'s studies.
    pub fn task_studies(&self, t: usize) -> std::ops::Range<usize> {
        let per = self.per_task.max(1);
        let end = self.offset + self.n_studies();
        let start = (self.offset + t * per).min(end);
        start..(start + per).min(end)
    }
}

/// Cuts `n` studies into chunks of at most `max_array_size` tasks of `per_task` studies each.
pub fn chunks(n: usize, max_array_size: usize, per_task: usize) -> Vec<Chunk> {
    let per = per_task.max(1);
    let size = max_array_size.max(1).saturating_mul(per);
    (0..n)
        .step_by(size)
        .map(|offset| {
            let studies = size.min(n - offset);
            Chunk {
                offset,
                count: studies.div_ceil(per),
                per_task: per,
                studies,
            }
        })
        .collect()
}

/// The `--array` value of a chunk: `0-<count-1>`, throttled with `%N` when given.
pub fn array_spec(chunk: Chunk, throttle: Option<usize>) -> String {
    let range = if chunk.count == 1 {
        "0".to_string()
    } else {
        format!("0-{}", chunk.count - 1)
    };
    match throttle {
        Some(n) => format!("{range}%{n}"),
        None => range,
    }
}

/// What a task's studies are expected to cost when nothing better is known: a work dir
/// without an earlier run, or runs that did not time a group's stages. One study of the
/// coarse template bundle takes ≈ 8 s for all nine stages and one of the fine bundle ≈ 390 s,
/// most of it the CalculiX check (README, "Template bundles"); 60 s per group and study sits
/// between them and errs towards more, shorter tasks for the coarse bundle.
pub const FALLBACK_STUDY_S: f64 = 60.0;

/// Default target length of one array task (profile `target_task_minutes`): long enough that
/// queueing and start-up (seconds to minutes per task on a busy cluster) are a small share,
/// short enough that a requeued or killed task loses little.
pub const DEFAULT_TARGET_TASK_MINUTES: f64 = 20.0;

/// The default `--studies-per-task`: as many studies as fit the target task length at the
/// estimated time per study of the slowest group, at least 1 and at most all `n`:
/// `clamp(floor(target_s / study_s), 1, n)`. Every group uses the same packing (so
/// `aftercorr` pairs the same studies), hence the slowest group decides.
pub fn default_studies_per_task(n: usize, target_s: f64, study_s: f64) -> usize {
    let per = if study_s > 0.0 && target_s.is_finite() && target_s > 0.0 {
        (target_s / study_s).floor()
    } else {
        1.0
    };
    // `as` saturates; the clamp keeps it in 1..=n.
    (per as usize).clamp(1, n.max(1))
}

/// Slurm's default `MaxJobCount`: every array task counts as one job.
pub const DEFAULT_MAX_JOB_COUNT: usize = 10_000;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stages::testing;

    #[test]
    fn gpu_group_takes_gpu_stages_and_their_upstream() {
        // a → b (gpu) → c
        let groups = stage_groups(testing::registry());
        assert_eq!(groups.len(), 2);
        assert_eq!(
            groups[0],
            Group {
                name: "gpu",
                class: ResourceClass::Gpu,
                stages: vec!["a", "b"]
            }
        );
        assert_eq!(groups[1].name, "cpu");
        assert_eq!(groups[1].stages, vec!["c"]);
    }

    #[test]
    fn product_registry_groups_cover_every_stage_once() {
        let reg = crate::stages::registry();
        let groups = stage_groups(reg);
        let mut all: Vec<&str> = groups
            .iter()
            .flat_map(|g| g.stages.iter().copied())
            .collect();
        assert_eq!(all.len(), reg.ids().len());
        all.sort_unstable();
        let mut ids = reg.ids();
        ids.sort_unstable();
        assert_eq!(all, ids);
        // `load` runs in the first group.
        assert!(groups[0].stages.contains(&"load"));
        // Upstream of a stage is in its group or an earlier one.
        for (gi, g) in groups.iter().enumerate() {
            for s in &g.stages {
                for up in reg.get(s).map(|s| s.upstream()).unwrap_or_default() {
                    let ug = groups.iter().position(|g| g.stages.contains(up));
                    assert!(
                        ug.is_some_and(|u| u <= gi),
                        "{s} needs {up} from a later group"
                    );
                }
            }
        }
    }

    #[test]
    fn chunks_respect_max_array_size() {
        let c = chunks(2500, 1001, 1);
        let ch = |offset, count| Chunk {
            offset,
            count,
            per_task: 1,
            studies: count,
        };
        assert_eq!(c, vec![ch(0, 1001), ch(1001, 1001), ch(2002, 498)]);
        assert_eq!(chunks(0, 1001, 1), vec![]);
        assert_eq!(chunks(3, 1001, 1), vec![ch(0, 3)]);
        assert_eq!(chunks(1001, 1001, 1).len(), 1);
        assert_eq!(chunks(1002, 1001, 1).len(), 2);
    }

    #[test]
    fn packed_chunks_cover_every_study_once() {
        // 12 studies, 4 per task: one array of 3 tasks.
        let c = chunks(12, 1001, 4);
        assert_eq!(
            c,
            vec![Chunk {
                offset: 0,
                count: 3,
                per_task: 4,
                studies: 12
            }]
        );
        assert_eq!(c[0].task_studies(0), 0..4);
        assert_eq!(c[0].task_studies(2), 8..12);
        // The last task takes the remainder; arrays stay ≤ max_array_size tasks.
        let c = chunks(2500, 100, 7);
        assert!(c.iter().all(|c| c.count <= 100));
        let mut seen = Vec::new();
        for ch in &c {
            for t in 0..ch.count {
                let r = ch.task_studies(t);
                assert!(!r.is_empty() && r.len() <= 7, "{ch:?} task {t}: {r:?}");
                seen.extend(r);
            }
        }
        assert_eq!(seen, (0..2500).collect::<Vec<_>>());
        // A chunk of an old (unpacked) jobs.json.
        let old: Chunk = serde_json::from_str(r#"{"offset": 5, "count": 3}"#).expect("old chunk");
        assert_eq!(old.n_studies(), 3);
        assert_eq!(old.task_studies(2), 7..8);
    }

    #[test]
    fn default_packing_follows_the_target_task_length() {
        // 20 min at 60 s per study: 20 per task, but never more than the cohort.
        assert_eq!(default_studies_per_task(500, 1200.0, 60.0), 20);
        assert_eq!(default_studies_per_task(12, 1200.0, 60.0), 12);
        // A study longer than the target: one per task.
        assert_eq!(default_studies_per_task(500, 1200.0, 4000.0), 1);
        // 5 s studies (the issue's case): 240 per task.
        assert_eq!(default_studies_per_task(500, 1200.0, 5.0), 240);
        assert_eq!(default_studies_per_task(0, 1200.0, 5.0), 1);
        assert_eq!(default_studies_per_task(10, 1200.0, 0.0), 1);
    }

    #[test]
    fn array_spec_is_zero_based_and_throttled() {
        assert_eq!(
            array_spec(
                Chunk {
                    offset: 0,
                    count: 1001,
                    per_task: 1,
                    studies: 1001
                },
                Some(50)
            ),
            "0-1000%50"
        );
        assert_eq!(
            array_spec(
                Chunk {
                    offset: 2002,
                    count: 498,
                    per_task: 1,
                    studies: 498
                },
                None
            ),
            "0-497"
        );
        assert_eq!(
            array_spec(
                Chunk {
                    offset: 7,
                    count: 1,
                    per_task: 4,
                    studies: 3
                },
                None
            ),
            "0"
        );
    }
}
