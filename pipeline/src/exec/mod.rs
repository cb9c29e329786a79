//! The local executor: a dispatcher over the plan's dependency queue.
//!
//! The dispatcher (the calling thread) owns all state. Ready jobs are started on scoped
//! worker threads while slots are free (CPU slots = `--jobs`, GPU slots = `resources.gpus`);
//! each worker runs its job (in-thread or in a child process), publishes it, and reports back
//! over a channel. A failed job skips only its own downstream jobs; other studies go on
//! unless `--fail-fast`.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use crate::plan::{Action, Job, Plan};
use crate::stages::{Isolation, Registry, ResourceClass, StageError, StageErrorKind};
use crate::store::Store;

// Job outcomes and progress events are defined in `report` (which consumes them and imports
// nothing from this module); the `exec::` paths are kept.
pub use crate::report::{ExecEvent, Outcome, Status};

pub mod slurm;
pub mod worker;

/// Executor settings.
#[derive(Clone, Debug)]
pub struct ExecOptions {
    /// CPU slots.
    pub jobs: usize,
    /// GPU slots.
    pub gpus: usize,
    /// Stop starting new jobs after the first failure.
    pub fail_fast: bool,
}

struct Finished {
    index: usize,
    result: Result<(), StageError>,
    duration: Duration,
}

/// Runs the plan; returns one outcome per job, in plan order.
pub fn execute(
    plan: &Plan,
    registry: &Registry,
    store: &Store,
    opts: &ExecOptions,
    on_event: &mut dyn FnMut(ExecEvent<'_>),
) -> Vec<Outcome> {
    let n = plan.jobs.len();
    let mut outcomes: Vec<Option<Outcome>> = vec![None; n];
    let Pending {
        mut waiting,
        dependents,
        mut ready_cpu,
        mut ready_gpu,
        mut failed_any,
    } = first_pass(plan, store, on_event, &mut outcomes);

    let (tx, rx) = mpsc::channel::<Finished>();
    let (mut cpu_free, mut gpu_free) = (opts.jobs.max(1), opts.gpus.max(1));
    let mut running = 0usize;
    std::thread::scope(|scope| {
        loop {
            // After a failure under --fail-fast nothing new starts; running jobs finish.
            loop {
                if opts.fail_fast && failed_any {
                    break;
                }
                let next = if gpu_free > 0 { ready_gpu.pop() } else { None }
                    .map(|i| (i, ResourceClass::Gpu))
                    .or_else(|| {
                        if cpu_free > 0 { ready_cpu.pop() } else { None }
                            .map(|i| (i, ResourceClass::Cpu))
                    });
                let Some((Reverse(i), class)) = next else {
                    break;
                };
                match class {
                    ResourceClass::Gpu => gpu_free -= 1,
                    ResourceClass::Cpu => cpu_free -= 1,
                }
                running += 1;
                let job = &plan.jobs[i];
                on_event(ExecEvent::Started { index: i, job });
                let worker_tx = tx.clone();
                let store = store.clone();
                let spawned = std::thread::Builder::new()
                    .name(format!("{}/{}", job.study, job.name()))
                    .spawn_scoped(scope, move || {
                        let t0 = Instant::now();
                        let result = run_job(registry, &store, job);
                        let _ = worker_tx.send(Finished {
                            index: i,
                            result,
                            duration: t0.elapsed(),
                        });
                    });
                if let Err(e) = spawned {
                    let _ =
                        tx.send(Finished {
                            index: i,
                            result: Err(
                                StageError::external(e).context("cannot start a worker thread")
                            ),
                            duration: Duration::ZERO,
                        });
                }
            }
            if running == 0 {
                break;
            }
            let Ok(done) = rx.recv() else { break };
            running -= 1;
            match plan.jobs[done.index].resources {
                ResourceClass::Gpu => gpu_free += 1,
                ResourceClass::Cpu => cpu_free += 1,
            }
            let i = done.index;
            match done.result {
                Ok(()) => {
                    settle(
                        plan,
                        on_event,
                        i,
                        Status::Done { cached: false },
                        Some(done.duration),
                        &mut outcomes,
                    );
                    for &d in &dependents[i] {
                        waiting[d] -= 1;
                        if waiting[d] == 0 {
                            push_ready(&plan.jobs[d], d, &mut ready_cpu, &mut ready_gpu);
                        }
                    }
                }
                Err(error) => {
                    failed_any = true;
                    settle(
                        plan,
                        on_event,
                        i,
                        Status::Failed { error },
                        Some(done.duration),
                        &mut outcomes,
                    );
                    skip_downstream(plan, on_event, i, &mut outcomes);
                    ready_cpu.retain(|Reverse(j)| outcomes[*j].is_none());
                    ready_gpu.retain(|Reverse(j)| outcomes[*j].is_none());
                }
            }
        }
    });
    settle_unstarted(plan, on_event, outcomes)
}

/// Settles job `i`: records its outcome and reports it.
/// Settles job `i` as skipped because its upstream stage `up` did not finish.
fn skip_after(
    plan: &Plan,
    on_event: &mut dyn FnMut(ExecEvent<'_>),
    i: usize,
    up: &str,
    outcomes: &mut [Option<Outcome>],
) {
    let reason = format!("upstream `{up}` did not finish");
    settle(
        plan,
        on_event,
        i,
        Status::Skipped { reason },
        None,
        outcomes,
    );
}

fn settle(
    plan: &Plan,
    on_event: &mut dyn FnMut(ExecEvent<'_>),
    i: usize,
    status: Status,
    duration: Option<Duration>,
    outcomes: &mut [Option<Outcome>],
) {
    let o = Outcome {
        status,
        duration_s: duration.map(|d| d.as_secs_f64()),
    };
    on_event(ExecEvent::Finished {
        index: i,
        job: &plan.jobs[i],
        outcome: &o,
    });
    outcomes[i] = Some(o);
}

/// What the first pass leaves to run: how many unsettled upstream jobs each job waits for, the
/// jobs waiting on each, the ready queues per resource class, and whether a job failed.
struct Pending {
    waiting: Vec<usize>,
    dependents: Vec<Vec<usize>>,
    ready_cpu: BinaryHeap<Reverse<usize>>,
    ready_gpu: BinaryHeap<Reverse<usize>>,
    failed_any: bool,
}

/// Jobs are in topological order, so one forward pass settles everything that does not
/// run and counts what each runnable job waits for.
fn first_pass(
    plan: &Plan,
    store: &Store,
    on_event: &mut dyn FnMut(ExecEvent<'_>),
    outcomes: &mut [Option<Outcome>],
) -> Pending {
    let n = plan.jobs.len();
    let mut waiting = vec![0usize; n];
    let mut dependents: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut ready_cpu: BinaryHeap<Reverse<usize>> = BinaryHeap::new();
    let mut ready_gpu: BinaryHeap<Reverse<usize>> = BinaryHeap::new();
    let mut failed_any = false;
    for (i, job) in plan.jobs.iter().enumerate() {
        let upstream_bad =
            job.deps
                .iter()
                .find_map(|&d| match outcomes[d].as_ref().map(|o| &o.status) {
                    Some(Status::Failed { .. }) | Some(Status::Skipped { .. })
                        if matches!(job.action, Action::Run { .. } | Action::Blocked { .. }) =>
                    {
                        Some(plan.jobs[d].stage)
                    }
                    _ => None,
                });
        // A job to run, or blocked, whose upstream failed or was skipped: skipped itself.
        if let Some(up) = upstream_bad {
            skip_after(plan, on_event, i, up, outcomes);
            continue;
        }
        match &job.action {
            Action::Fresh => settle(
                plan,
                on_event,
                i,
                Status::Done { cached: true },
                None,
                outcomes,
            ),
            Action::NotSelected => settle(
                plan,
                on_event,
                i,
                Status::Skipped {
                    reason: "not selected (--only or not configured)".into(),
                },
                None,
                outcomes,
            ),
            Action::Blocked { error } => {
                failed_any = true;
                let error = StageError::new(StageErrorKind::InvalidInput, error.clone());
                record_failure(store, job, &error);
                settle(plan, on_event, i, Status::Failed { error }, None, outcomes);
            }
            Action::Run { .. } => {
                for &d in &job.deps {
                    if outcomes[d].is_none() {
                        waiting[i] += 1;
                        dependents[d].push(i);
                    }
                }
                if waiting[i] == 0 {
                    push_ready(job, i, &mut ready_cpu, &mut ready_gpu);
                }
            }
        }
    }
    Pending {
        waiting,
        dependents,
        ready_cpu,
        ready_gpu,
        failed_any,
    }
}

/// Skips everything downstream of the failed job `i` (dependents are later in plan order, so
/// one pass in order covers transitive ones).
fn skip_downstream(
    plan: &Plan,
    on_event: &mut dyn FnMut(ExecEvent<'_>),
    i: usize,
    outcomes: &mut [Option<Outcome>],
) {
    let n = plan.jobs.len();
    let mut doomed = vec![false; n];
    doomed[i] = true;
    for j in i + 1..n {
        if outcomes[j].is_none() && plan.jobs[j].deps.iter().any(|&d| doomed[d]) {
            doomed[j] = true;
            let up = plan.jobs[j]
                .deps
                .iter()
                .find(|&&d| doomed[d])
                .map(|&d| plan.jobs[d].stage)
                .unwrap_or("?");
            skip_after(plan, on_event, j, up, outcomes);
        }
    }
}

/// Skips whatever is left, never started (fail-fast), and returns the outcomes in plan order.
fn settle_unstarted(
    plan: &Plan,
    on_event: &mut dyn FnMut(ExecEvent<'_>),
    mut outcomes: Vec<Option<Outcome>>,
) -> Vec<Outcome> {
    let n = plan.jobs.len();
    for i in 0..n {
        if outcomes[i].is_none() {
            settle(
                plan,
                on_event,
                i,
                Status::Skipped {
                    reason: "not started (--fail-fast)".into(),
                },
                None,
                &mut outcomes,
            );
        }
    }
    outcomes
        .into_iter()
        .map(|o| {
            o.unwrap_or(Outcome {
                status: Status::Skipped {
                    reason: String::new(),
                },
                duration_s: None,
            })
        })
        .collect()
}

fn push_ready(
    job: &Job,
    i: usize,
    cpu: &mut BinaryHeap<Reverse<usize>>,
    gpu: &mut BinaryHeap<Reverse<usize>>,
) {
    match job.resources {
        ResourceClass::Gpu => gpu.push(Reverse(i)),
        ResourceClass::Cpu => cpu.push(Reverse(i)),
    }
}

/// Runs one job into a fresh temp directory and publishes it; records the outcome in the
/// study × stage's last-key record.
fn run_job(registry: &Registry, store: &Store, job: &Job) -> Result<(), StageError> {
    let result = attempt(registry, store, job);
    if let Err(error) = &result {
        record_failure(store, job, error);
    }
    result
}

fn attempt(registry: &Registry, store: &Store, job: &Job) -> Result<(), StageError> {
    let (Some(key), Some(parts), Some(spec)) = (&job.key, &job.parts, &job.spec) else {
        return Err(StageError::internal("job has no key or spec"));
    };
    let io = |what: &'static str| move |e: std::io::Error| StageError::external(e).context(what);
    let tmp = store
        .new_tmp(key)
        .map_err(io("cannot create the job's temp directory"))?;
    let result = match job.isolation {
        Isolation::Thread => worker::run_spec(registry, spec, &tmp.join("out")),
        Isolation::Process => worker::run_in_child(spec, &tmp),
    };
    if let Err(e) = result {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    store.publish(&tmp, parts).map_err(|e| {
        let _ = std::fs::remove_dir_all(&tmp);
        StageError::external(e).context("cannot publish the job's outputs")
    })?;
    let name = job.name();
    store
        .link_study(&job.study, &name, key)
        .map_err(io("cannot link studies/<id>/<stage>"))?;
    store
        .record_last_key(&job.study, &name, parts, None)
        .map_err(io("cannot write the last-key record"))?;
    Ok(())
}

fn record_failure(store: &Store, job: &Job, error: &StageError) {
    let name = job.name();
    if let Some(parts) = &job.parts {
        let _ = store.record_last_key(&job.study, &name, parts, Some(error.message.clone()));
    }
    let _ = store.unlink_study(&job.study, &name);
}

/// Removes the `studies/<id>/<stage>/<variant>` links of variants `plan` no longer has (for
/// every study × stage with variant jobs in it).
pub fn prune_variant_links(store: &Store, plan: &Plan) -> std::io::Result<()> {
    let mut keep: BTreeMap<(&str, &str), std::collections::BTreeSet<&str>> = BTreeMap::new();
    for j in &plan.jobs {
        if let Some(v) = &j.variant {
            keep.entry((j.study.as_str(), j.stage))
                .or_default()
                .insert(v);
        }
    }
    for ((study, stage), names) in &keep {
        store.prune_variant_links(study, stage, names)?;
    }
    Ok(())
}
