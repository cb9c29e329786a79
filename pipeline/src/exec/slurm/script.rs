//! Batch script text: group tasks, the Abaqus array, the cohort report, and `submit.sh` (the
//! same `sbatch` calls `pipeline submit` makes, for reading or resubmitting by hand). Pure;
//! snapshot-tested against `snapshots/*.sbatch`.
//!
//! Every path is single-quoted for the shell; study ids are validated by the cohort parser
//! (ASCII letters, digits, `-_.`), so they are safe inside double quotes.

use std::fmt::Write as _;
use std::path::Path;

use super::directives::{Step, dependency_options};

/// What every script needs to know.
pub struct ScriptEnv<'a> {
    /// `pipeline` on the compute nodes.
    pub pipeline: &'a Path,
    /// The cohort file (absolute).
    pub cohort: &'a Path,
    /// The cohort's work dir (absolute).
    pub work_dir: &'a Path,
    /// `runs/<id>` (absolute).
    pub run_dir: &'a Path,
    /// `runs/<id>/slurm/studies.txt`: study ids, one per line; line `i + 1` is index `i`.
    pub studies: &'a Path,
    /// `module load` names.
    pub modules: &'a [String],
    /// Raw setup lines.
    pub setup: &'a [String],
}

/// Single-quotes a word for sh (`'` becomes `'\''`).
pub fn quote(s: &str) -> String {
    if !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "/._-+=:,@%".contains(c))
    {
        return s.to_string();
    }
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn q(p: &Path) -> String {
    quote(&p.to_string_lossy())
}

fn header(out: &mut String, directives: &[String], about: &[&str]) {
    out.push_str("#!/bin/bash\n");
    for d in directives {
        let _ = writeln!(out, "#SBATCH {d}");
    }
    for line in about {
        let _ = writeln!(out, "# {line}");
    }
    out.push_str("set -euo pipefail\n");
}

fn environment(out: &mut String, modules: &[String], setup: &[String]) {
    for m in modules {
        let _ = writeln!(out, "module load {m}");
    }
    for s in setup {
        let _ = writeln!(out, "{s}");
    }
}

/// The array-task script of one stage group. Argument 1 is the chunk offset, argument 2 the
/// number of studies per task (default 1).
pub fn task_script(
    env: &ScriptEnv<'_>,
    group: &str,
    stages: &[&str],
    directives: &[String],
) -> String {
    let mut s = String::new();
    let about = format!(
        "`pipeline submit`: one task = the `{group}` stages ({}) of K consecutive studies.",
        stages.join(", ")
    );
    header(
        &mut s,
        directives,
        &[
            &about,
            "Task i runs studies.txt lines OFFSET+i*K+1 .. OFFSET+i*K+K, each under its own lease: finished jobs are skipped",
            "(requeues are idempotent) and a failing study does not stop the others.",
            "Usage: sbatch --array=0-N [--dependency=…] THIS_SCRIPT OFFSET K",
        ],
    );
    environment(&mut s, env.modules, env.setup);
    let _ = writeln!(s, "k=${{2:-1}}");
    let _ = writeln!(
        s,
        "exec {} exec-task --cohort {} --studies {} --group {group} --index \"$(( ${{1:?chunk offset}} + SLURM_ARRAY_TASK_ID * k ))\" --count \"$k\"",
        q(env.pipeline),
        q(env.cohort),
        q(env.studies)
    );
    s
}

/// The cohort report job: `pipeline status --json` into `runs/<id>/report.json`, then the QC
/// report page `runs/<id>/report.html` (`pipeline report`).
pub fn report_script(env: &ScriptEnv<'_>, directives: &[String]) -> String {
    let mut s = String::new();
    header(
        &mut s,
        directives,
        &["`pipeline submit`: cohort report, after every array of this submission (afterany)."],
    );
    environment(&mut s, env.modules, env.setup);
    let report = env.run_dir.join("report.json");
    let tmp = env.run_dir.join(".report.json.tmp");
    let _ = writeln!(
        s,
        "{} status {} --json > {}",
        q(env.pipeline),
        q(env.cohort),
        q(&tmp)
    );
    let _ = writeln!(s, "mv {} {}", q(&tmp), q(&report));
    let _ = writeln!(
        s,
        "{} report {} --out {}",
        q(env.pipeline),
        q(env.cohort),
        q(&env.run_dir.join("report.html"))
    );
    s
}

/// How one Abaqus task runs.
pub struct AbaqusRun<'a> {
    /// Module loaded before the launcher (`abaqus/2023`).
    pub module: Option<&'a str>,
    /// The launcher (`abaqus`).
    pub command: &'a str,
    /// Abaqus `cpus=` when Slurm does not say (`SLURM_CPUS_PER_TASK` wins).
    pub cpus: u32,
    /// The analysis's licence tokens, for the comment (the `--licenses` directive asks Slurm).
    pub tokens: u32,
    /// Scratch base directory (`None`: `$TMPDIR`, else `/tmp`).
    pub scratch: Option<&'a str>,
    /// `runs/<id>/slurm/decks.txt`: the decks, one per line (line `i + 1` is task index `i`):
    /// `<study>` for `studies/<study>/deck/`, `<study> <variant>` for
    /// `studies/<study>/deck/<variant>/`.
    pub decks: &'a Path,
    /// `runs/<id>/slurm/abaqus/`: `extract_odb.py` and `tavr_metrics.py`
    /// (`super::submit::ABAQUS_TOOLS`).
    pub tools: &'a Path,
}

/// The Abaqus array: per deck of `decks.txt`, in `<work_dir>/abaqus/<study>/` (a deck
/// variant's: `<work_dir>/abaqus/<study>@<variant>/`, beside it rather than inside, so that
/// starting a study's plain deck clean never removes its variants' analyses; `@` is in no
/// study id) after the deck is done. The Abaqus execution options used (`job=`, `input=`, `datacheck`, `recover`,
/// `cpus=`, `scratch=`, `interactive`) are those of the Abaqus Analysis User's Guide,
/// "Abaqus/Standard, Abaqus/Explicit, and Abaqus/CFD execution"; the restart files
/// `recover` reads (`.res`, `.abq`, `.mdl`, `.pac`, `.stt`, `.prt`, `.sel`, `.odb`) are
/// listed in its "Restarting an analysis".
///
/// 1. `datacheck` on one core (the fewest licence tokens, 5) as its own job name
///    `tavr_datacheck`: a deck Abaqus refuses fails the task in seconds, before the analysis
///    checks out its tokens. The analysis then starts again from the input rather than with
///    `continue`, because Abaqus/Explicit decomposes the model into domains for the number
///    of CPUs during preprocessing, which the 1-core datacheck would fix at one.
/// 2. The analysis, `job=tavr cpus=N scratch=<per-task dir> interactive` (`interactive`: the
///    launcher waits for the analysis, so the task lasts as long as the analysis does).
/// 3. An analysis of the same deck that had written its restart (`tavr.res`) and state
///    (`tavr.abq`) files and neither finished nor failed continues with `recover`, when the
///    Slurm job that ran it (recorded in `tavr.slurm-job`) is over: this task is its requeue
///    (`SLURM_RESTART_COUNT` > 0, same job id), or `squeue` no longer lists it (cancelled,
///    timed out, node failure; then re-submitted). Its Abaqus is dead, so its `tavr.lck` is
///    removed first. The restart file exists only when the deck asks for it
///    (`*RESTART, WRITE`); otherwise an interrupted analysis starts over.
///
/// A finished analysis of the same deck is not redone; a new or changed deck, or an analysis
/// that failed, starts clean. While the recorded job is still queued or running (a duplicate
/// submission), or `squeue` cannot tell, the task leaves the directory alone (exit 97). The
/// task fails (exit 100) unless `tavr.sta` ends with Abaqus's completion message.
/// 4. After a completed analysis (and on a later task that finds it done without them), the
///    metrics: `abaqus python <tools>/extract_odb.py tavr.odb deck.json tavr_metrics.json`
///    (`workflows/abaqus/`); a failed extraction is reported but does not fail the task.
pub fn abaqus_script(env: &ScriptEnv<'_>, directives: &[String], run: &AbaqusRun<'_>) -> String {
    let mut s = String::new();
    let tokens = format!(
        "The analysis runs on cpus=N (the task's CPUs, {} unless Slurm says) and checks out floor(5 * N^0.422) tokens ({} at {}).",
        run.cpus, run.tokens, run.cpus
    );
    header(
        &mut s,
        directives,
        &[
            "`pipeline submit --with-abaqus`: one task = the Abaqus analysis of one deck (studies/<id>/deck/tavr.inp, or a variant's studies/<id>/deck/<variant>/tavr.inp).",
            "1. datacheck on one core (5 licence tokens): a deck Abaqus refuses fails here, in seconds.",
            &format!("2. {tokens}"),
            "3. An analysis of this deck interrupted (requeued, or its job cancelled or timed out): `recover` continues from the restart files (tavr.res, tavr.abq, ...).",
            "Usage: sbatch --array=0-N [--dependency=…] THIS_SCRIPT OFFSET",
        ],
    );
    environment(&mut s, env.modules, env.setup);
    if let Some(m) = run.module {
        let _ = writeln!(s, "module load {m}");
    }
    let _ = writeln!(s, "i=$(( ${{1:?chunk offset}} + SLURM_ARRAY_TASK_ID ))");
    let _ = writeln!(
        s,
        "read -r study variant <<< \"$(sed -n \"$((i + 1))p\" {})\"",
        q(run.decks)
    );
    let _ = writeln!(
        s,
        "[ -n \"$study\" ] || {{ echo \"abaqus: no deck at index $i\" >&2; exit 96; }}"
    );
    s.push_str("label=$study${variant:+/$variant}\n");
    let _ = writeln!(
        s,
        "deck={}/studies/\"$study\"/deck${{variant:+/\"$variant\"}}",
        q(env.work_dir)
    );
    let _ = writeln!(
        s,
        "dir={}/abaqus/\"$study\"${{variant:+@\"$variant\"}}",
        q(env.work_dir)
    );
    let _ = writeln!(s, "cpus=${{SLURM_CPUS_PER_TASK:-{}}}", run.cpus);
    match run.scratch {
        Some(base) => {
            let _ = writeln!(
                s,
                "scratch={}/abaqus-\"${{SLURM_JOB_ID:-$$}}\"",
                quote(base)
            );
        }
        None => s.push_str("scratch=${TMPDIR:-/tmp}/abaqus-\"${SLURM_JOB_ID:-$$}\"\n"),
    }
    let _ = writeln!(s, "abaqus={}", quote(run.command));
    let _ = writeln!(s, "tools={}", q(run.tools));
    s.push_str(
        r#"[ -f "$deck/tavr.inp" ] || { echo "abaqus: $label has no deck ($deck/tavr.inp)" >&2; exit 100; }
me=${SLURM_JOB_ID:-}
[ -z "${SLURM_ARRAY_JOB_ID:-}" ] || me=${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}
mkdir -p "$dir" "$scratch"
trap 'rm -rf "$scratch"' EXIT
cd "$dir"
finished() { grep -qs 'THE ANALYSIS HAS COMPLETED SUCCESSFULLY' tavr.sta; }
failed() { grep -qs 'THE ANALYSIS HAS NOT BEEN COMPLETED' tavr.sta; }
same_deck() { cmp -s "$deck/tavr.inp" tavr.inp; }
# The Slurm job that last ran Abaqus here (tavr.slurm-job) is over: this is its requeue, or
# squeue no longer lists it (cancelled, timed out, node failure).
previous_over() {
    [ "${SLURM_RESTART_COUNT:-0}" -gt 0 ] && return 0
    local job states
    job=$(cat tavr.slurm-job 2>/dev/null) && [ -n "$job" ] || return 0
    if states=$(squeue -h -j "$job" -o %T 2>"$scratch/squeue.err"); then
        [ -z "$states" ]
    else
        grep -qs 'Invalid job id' "$scratch/squeue.err"
    fi
}
# The metrics of a finished analysis (tavr_metrics.json, which `pipeline report` plots), when
# missing or older than the results; a failed extraction leaves the analysis standing.
metrics() {
    [ -f tavr.odb ] || return 0
    [ tavr_metrics.json -nt tavr.odb ] && return 0
    "$abaqus" python "$tools/extract_odb.py" tavr.odb deck.json tavr_metrics.json ||
        echo "abaqus: $label: metrics not extracted (exit $?); see $tools/extract_odb.py" >&2
}
if same_deck && finished; then
    echo "abaqus: $label already done with this deck"
    metrics
    exit 0
fi
if ! previous_over; then
    echo "abaqus: $label: Slurm job $(cat tavr.slurm-job) still runs Abaqus in $dir (or squeue cannot tell); not touching it" >&2
    exit 97
fi
rc=0
if same_deck && [ -f tavr.res ] && [ -f tavr.abq ] && ! failed; then
    # An analysis of this deck was interrupted (requeue, kill, time limit): go on from its
    # restart files. Its Abaqus is dead, so its lock file is stale.
    if [ "${SLURM_RESTART_COUNT:-0}" -gt 0 ]; then
        echo "abaqus: $label: requeued (restart $SLURM_RESTART_COUNT), recovering from the restart files"
    else
        echo "abaqus: $label: the analysis of Slurm job $(cat tavr.slurm-job) is over unfinished, recovering from the restart files"
    fi
    rm -f tavr.lck
    echo "$me" > tavr.slurm-job
    "$abaqus" job=tavr recover cpus="$cpus" scratch="$scratch" interactive || rc=$?
else
    # A new or changed deck, or a failed analysis: start clean (stale .lck/.odb files make
    # Abaqus refuse to run).
    find . -mindepth 1 -maxdepth 1 -exec rm -rf {} +
    cp -R "$deck"/. .
    "$abaqus" job=tavr_datacheck input=tavr.inp datacheck cpus=1 scratch="$scratch" interactive || {
        echo "abaqus: $label: datacheck failed (exit $?); see $dir/tavr_datacheck.dat" >&2
        exit 100
    }
    echo "$me" > tavr.slurm-job
    "$abaqus" job=tavr input=tavr.inp cpus="$cpus" scratch="$scratch" interactive || rc=$?
fi
if [ "$rc" -ne 0 ] || ! finished; then
    echo "abaqus: $label: the analysis did not complete (exit $rc); see $dir/tavr.sta and tavr.msg" >&2
    exit 100
fi
metrics
echo "abaqus: $label done"
"#,
    );
    s
}

/// `submit.sh`: the submission as shell, each job id captured in a variable.
pub fn submit_sh(steps: &[Step], slurm_conf_hint: &str) -> String {
    let mut s = String::from("#!/bin/bash\n");
    let _ = writeln!(
        s,
        "# The sbatch calls of this submission, in order (written by `pipeline submit`). {slurm_conf_hint}"
    );
    s.push_str("set -euo pipefail\n");
    let vars: Vec<String> = steps.iter().map(|st| format!("${}", st.name)).collect();
    for st in steps {
        let mut words = vec!["sbatch".to_string(), "--parsable".to_string()];
        words.extend(st.options.iter().map(|o| quote(o)));
        // Variables stay unquoted words so the shell expands them.
        words.extend(dependency_options(st, &vars));
        words.push(q(&st.script));
        words.extend(st.script_args.iter().map(|a| quote(a)));
        let _ = writeln!(s, "{}=$({})", st.name, words.join(" "));
        let _ = writeln!(s, "echo \"{0} ${{{0}}}\"", st.name);
    }
    s
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;
    use crate::exec::slurm::directives::{
        StepPaths, job_name, resource_directives, submission_steps,
    };
    use crate::exec::slurm::layout::stage_groups;
    use crate::exec::slurm::profile::Profile;
    use crate::stages::testing;

    /// Compares with `snapshots/<name>`; `UPDATE_SNAPSHOTS=1` rewrites the file instead.
    fn snapshot(name: &str, actual: &str) {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("src/exec/slurm/snapshots")
            .join(name);
        if std::env::var_os("UPDATE_SNAPSHOTS").is_some() {
            std::fs::write(&path, actual).expect("write snapshot");
            return;
        }
        let expected = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            expected == actual,
            "snapshot {name} differs (rerun with UPDATE_SNAPSHOTS=1 to accept):\n--- expected\n{expected}\n--- actual\n{actual}"
        );
    }

    fn profile() -> Profile {
        Profile::parse(
            "partition: batch\naccount: cardio\nmodules: [gcc/12, cuda/12.2]\nsetup: ['export OMP_NUM_THREADS=$SLURM_CPUS_PER_TASK']\nthrottle: 50\n\
             groups:\n  gpu: { partition: gpu, time: '02:00:00', mem: 16G, cpus: 4 }\n  cpu: { time: '04:00:00', mem: 8G, cpus: 2 }\n\
             abaqus: { module: abaqus/2023, licenses: 'abaqus@flex', cpus: 8, mem: 32G }\n",
            Path::new("p.yaml"),
        )
        .expect("profile")
    }

    fn env<'a>(p: &'a Profile) -> ScriptEnv<'a> {
        ScriptEnv {
            pipeline: Path::new("/opt/pipeline/bin/pipeline"),
            cohort: Path::new("/data/cohorts/demo/cohort.yaml"),
            work_dir: Path::new("/scratch/demo work"),
            run_dir: Path::new("/scratch/demo work/runs/20261213T120000Z-42"),
            studies: Path::new("/scratch/demo work/runs/20261213T120000Z-42/slurm/studies.txt"),
            modules: &p.modules,
            setup: &p.setup,
        }
    }

    #[test]
    fn quote_leaves_plain_words_and_escapes_quotes() {
        assert_eq!(quote("/a/b-c.yaml"), "/a/b-c.yaml");
        assert_eq!(quote("a b"), "'a b'");
        assert_eq!(quote("it's"), r"'it'\''s'");
        assert_eq!(quote(""), "''");
    }

    #[test]
    fn gpu_task_script_snapshot() {
        let p = profile();
        let groups = stage_groups(testing::registry());
        let d = resource_directives(&job_name("demo", "gpu"), &p.group("gpu"), &p, None, None);
        snapshot(
            "gpu.sbatch",
            &task_script(&env(&p), "gpu", &groups[0].stages, &d),
        );
    }

    #[test]
    fn report_script_snapshot() {
        let p = profile();
        let d = resource_directives(&job_name("demo", "report"), &p.report, &p, None, None);
        snapshot("report.sbatch", &report_script(&env(&p), &d));
    }

    #[test]
    fn abaqus_script_snapshot() {
        let p = profile();
        let d = resource_directives(
            &job_name("demo", "abaqus"),
            &p.abaqus.resources,
            &p,
            p.abaqus.license_option(8).as_deref(),
            Some(true),
        );
        snapshot(
            "abaqus.sbatch",
            &abaqus_script(
                &env(&p),
                &d,
                &AbaqusRun {
                    module: p.abaqus.module.as_deref(),
                    command: &p.abaqus.command,
                    cpus: 8,
                    tokens: crate::exec::slurm::profile::abaqus_tokens(8),
                    scratch: p.abaqus.scratch.as_deref(),
                    decks: Path::new("/scratch/demo work/runs/20261213T120000Z-42/slurm/decks.txt"),
                    tools: Path::new("/scratch/demo work/runs/20261213T120000Z-42/slurm/abaqus"),
                },
            ),
        );
    }

    #[test]
    fn submit_sh_snapshot() {
        let p = profile();
        let groups = stage_groups(testing::registry());
        let dir = Path::new("/scratch/demo work/runs/20261213T120000Z-42/slurm");
        let decks: Vec<usize> = (0..1500).collect();
        let steps = submission_steps(
            &groups,
            1500,
            1,
            &p,
            &StepPaths { slurm_dir: dir },
            Some(&decks),
        );
        snapshot(
            "submit.sh",
            &submit_sh(
                &steps,
                "Clients need SLURM_CONF if the cluster has no /etc/slurm.",
            ),
        );
    }
}
