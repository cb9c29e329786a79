//! Slurm profiles (`workflows/slurm/<name>.yaml`): where and how big the array tasks are.
//!
//! Pure: parsing and validation only. Every string that ends up in an `#SBATCH` line or a
//! shell line is checked here (single line; no shell metacharacters where a name is
//! expected), so a profile cannot inject commands into the generated scripts.
//!
//! The YAML is read with `serde_yaml_ng`, like the cohort file; the profile is a separate
//! file with its own schema, so it does not go through `cohort/`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Slurm's default `MaxArraySize` (largest index 1000).
pub const DEFAULT_MAX_ARRAY_SIZE: usize = 1001;

/// A parsed, validated profile.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Profile {
    /// Default partition of every job (a group's `partition` overrides it).
    pub partition: Option<String>,
    /// `--account`.
    pub account: Option<String>,
    /// `--qos`.
    pub qos: Option<String>,
    /// Environment modules loaded (`module load <name>`) before the worker starts.
    pub modules: Vec<String>,
    /// Extra shell lines run before the worker (e.g. `export OMP_NUM_THREADS=4`), in order.
    pub setup: Vec<String>,
    /// The `pipeline` binary as seen from the compute nodes (default: the submitting binary).
    pub pipeline: Option<PathBuf>,
    /// The cluster's `MaxArraySize`: arrays get at most this many tasks (indices ≤ size − 1).
    pub max_array_size: usize,
    /// At most this many tasks of one array run at once (`--array=…%N`).
    pub throttle: Option<usize>,
    /// Let Slurm requeue tasks (node failure, preemption). Tasks are idempotent either way;
    /// `false` (default) submits with `--no-requeue` so a failure is visible, not retried.
    pub requeue: bool,
    /// Resources per stage group (`gpu`, `cpu`); a group without an entry uses the defaults.
    pub groups: BTreeMap<String, Resources>,
    /// The cohort report job.
    pub report: Resources,
    /// Abaqus job scripts (`pipeline submit --with-abaqus`).
    pub abaqus: Abaqus,
    /// Extra `sbatch` options put on every job, e.g. `--constraint=skylake`.
    pub extra: Vec<String>,
    /// Studies per array task (`--studies-per-task` overrides); default: chosen from
    /// `target_task_minutes` (see [`super::layout::default_studies_per_task`]).
    pub studies_per_task: Option<usize>,
    /// Target length of one array task in minutes, for the default `studies_per_task`
    /// ([`super::layout::DEFAULT_TARGET_TASK_MINUTES`]).
    pub target_task_minutes: Option<f64>,
}

impl Default for Profile {
    fn default() -> Profile {
        Profile {
            partition: None,
            account: None,
            qos: None,
            modules: Vec::new(),
            setup: Vec::new(),
            pipeline: None,
            max_array_size: DEFAULT_MAX_ARRAY_SIZE,
            throttle: None,
            requeue: false,
            groups: BTreeMap::new(),
            report: Resources {
                time: Some("00:15:00".into()),
                mem: Some("2G".into()),
                cpus: Some(1),
                ..Resources::default()
            },
            abaqus: Abaqus::default(),
            extra: Vec::new(),
            studies_per_task: None,
            target_task_minutes: None,
        }
    }
}

/// What one job (one array task) asks for.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Resources {
    /// Overrides the profile's partition.
    pub partition: Option<String>,
    /// `--time` (`MM`, `HH:MM:SS`, `D-HH:MM:SS`, …).
    pub time: Option<String>,
    /// `--mem` per node (e.g. `8G`, `16000M`).
    pub mem: Option<String>,
    /// `--cpus-per-task`; also the worker's CPU slots.
    pub cpus: Option<u32>,
    /// GPUs per task: `--gres=gpu:N` when N > 0. Unset for the `gpu` group, `pipeline submit`
    /// chooses 0 or 1 from the cluster's GRES and the cohort's heart backend
    /// ([`super::gres`]); [`Profile::group`] alone defaults to 1 there, 0 otherwise. A
    /// cluster without GPUs may set `gpus: 0` (the stages then run on the CPU).
    pub gpus: Option<u32>,
    /// GRES type, e.g. `a100` → `--gres=gpu:a100:1`.
    pub gpu_type: Option<String>,
    /// Extra `sbatch` options for this job only.
    pub extra: Vec<String>,
}

/// Abaqus settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Abaqus {
    /// Module loaded before `abaqus` runs (e.g. `abaqus/2023`).
    pub module: Option<String>,
    /// The Abaqus launcher.
    pub command: String,
    /// Slurm licence of the Abaqus analysis tokens (`--licenses=`): a name such as
    /// `abaqus@flexlm` gets the count [`abaqus_tokens`]`(cpus)` appended; a value with a count
    /// (`abaqus@flexlm:12`) is used as written (a site with another token scheme).
    pub licenses: Option<String>,
    /// Abaqus's `scratch=` directory on the compute node (default `$TMPDIR`, else `/tmp`);
    /// each task uses its own subdirectory of it.
    pub scratch: Option<String>,
    /// Let Slurm requeue an Abaqus task (node failure, preemption, `scontrol requeue`); the
    /// requeued task continues from the restart files with `recover`. Default `true`,
    /// whatever the profile's `requeue` (which is about the pipeline's own tasks).
    pub requeue: Option<bool>,
    /// Resources of one Abaqus task; `cpus` is also Abaqus's `cpus=` (default 4).
    #[serde(flatten)]
    pub resources: Resources,
}

/// Abaqus analysis tokens a job on `cpus` cores checks out: `floor(5 × cpus^0.422)` (SIMULIA,
/// Abaqus Installation and Licensing Guide, the analysis-token rule for parallel jobs: 1 core
/// 5 tokens, 2 → 6, 4 → 8, 8 → 12, 16 → 16, 32 → 21, 64 → 28, 128 → 38).
pub fn abaqus_tokens(cpus: u32) -> u32 {
    let n = f64::from(cpus.max(1));
    // `as` saturates; the value is at most 5 × 4294967295^0.422 ≈ 58,000.
    (5.0 * n.powf(0.422)).floor() as u32
}

impl Abaqus {
    /// The `--licenses=` value for an analysis on `cpus` cores, if a licence is configured.
    pub fn license_option(&self, cpus: u32) -> Option<String> {
        let l = self.licenses.as_deref()?;
        Some(if l.contains(':') {
            l.to_string()
        } else {
            format!("{l}:{}", abaqus_tokens(cpus))
        })
    }
}

impl Default for Abaqus {
    fn default() -> Abaqus {
        Abaqus {
            module: None,
            command: "abaqus".into(),
            licenses: None,
            scratch: None,
            requeue: None,
            resources: Resources {
                cpus: Some(4),
                time: Some("12:00:00".into()),
                ..Resources::default()
            },
        }
    }
}

/// A profile that does not parse or validate.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    #[error("failed to read profile `{path}`")]
    Read {
        path: PathBuf,
        #[source]
        err: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: `{field}`: {message}")]
    Invalid {
        path: PathBuf,
        field: String,
        message: String,
    },
}

impl Profile {
    /// Reads and validates a profile file.
    pub fn load(path: &Path) -> Result<Profile, ProfileError> {
        let text = std::fs::read_to_string(path).map_err(|err| ProfileError::Read {
            path: path.to_owned(),
            err,
        })?;
        Profile::parse(&text, path)
    }

    /// Parses and validates profile text (`path` is for messages).
    pub fn parse(text: &str, path: &Path) -> Result<Profile, ProfileError> {
        let profile: Profile = if text.trim().is_empty() {
            Profile::default()
        } else {
            serde_yaml_ng::from_str(text).map_err(|e| ProfileError::Parse {
                path: path.to_owned(),
                message: e.to_string(),
            })?
        };
        profile
            .validate()
            .map_err(|(field, message)| ProfileError::Invalid {
                path: path.to_owned(),
                field,
                message,
            })?;
        Ok(profile)
    }

    /// Checks every value that reaches a script.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |field: &str, message: &str| Err((field.to_string(), message.to_string()));
        if self.max_array_size == 0 || self.max_array_size > 4_000_001 {
            return bad(
                "max_array_size",
                "must be 1 … 4000001 (Slurm's hard maximum)",
            );
        }
        if self.throttle == Some(0) {
            return bad("throttle", "must be ≥ 1");
        }
        for (field, v) in [
            ("partition", &self.partition),
            ("account", &self.account),
            ("qos", &self.qos),
        ] {
            if let Some(v) = v {
                name_ok(v).or_else(|m| bad(field, m))?;
            }
        }
        for m in &self.modules {
            name_ok(m).or_else(|e| bad("modules", e))?;
        }
        for line in &self.setup {
            single_line(line).or_else(|e| bad("setup", e))?;
        }
        if let Some(p) = &self.pipeline {
            single_line(&p.to_string_lossy()).or_else(|e| bad("pipeline", e))?;
        }
        option_args_ok(&self.extra).or_else(|e| bad("extra", e))?;
        for (name, r) in &self.groups {
            if !matches!(name.as_str(), "gpu" | "cpu") {
                return bad(
                    &format!("groups.{name}"),
                    "unknown stage group (expected `gpu` or `cpu`)",
                );
            }
            r.validate()
                .or_else(|(f, m)| bad(&format!("groups.{name}.{f}"), &m))?;
        }
        self.report
            .validate()
            .or_else(|(f, m)| bad(&format!("report.{f}"), &m))?;
        self.abaqus
            .resources
            .validate()
            .or_else(|(f, m)| bad(&format!("abaqus.{f}"), &m))?;
        if let Some(m) = &self.abaqus.module {
            name_ok(m).or_else(|e| bad("abaqus.module", e))?;
        }
        name_ok(&self.abaqus.command).or_else(|e| bad("abaqus.command", e))?;
        if let Some(l) = &self.abaqus.licenses {
            name_ok(l).or_else(|e| bad("abaqus.licenses", e))?;
        }
        if let Some(d) = &self.abaqus.scratch {
            name_ok(d).or_else(|e| bad("abaqus.scratch", e))?;
            if !d.starts_with('/') {
                return bad("abaqus.scratch", "must be an absolute path");
            }
        }
        if self.studies_per_task == Some(0) {
            return bad("studies_per_task", "must be ≥ 1");
        }
        if let Some(t) = self.target_task_minutes
            && !(t.is_finite() && t > 0.0)
        {
            return bad(
                "target_task_minutes",
                "must be a positive number of minutes",
            );
        }
        Ok(())
    }

    /// The resources of a stage group, defaults filled in.
    pub fn group(&self, name: &str) -> Resources {
        let mut r = self.groups.get(name).cloned().unwrap_or_default();
        if r.gpus.is_none() {
            r.gpus = Some(u32::from(name == "gpu"));
        }
        r
    }
}

impl Resources {
    fn validate(&self) -> Result<(), (String, String)> {
        let bad = |field: &str, message: &str| Err((field.to_string(), message.to_string()));
        if let Some(p) = &self.partition {
            name_ok(p).or_else(|e| bad("partition", e))?;
        }
        if let Some(t) = &self.time
            && (t.is_empty()
                || !t
                    .chars()
                    .all(|c| c.is_ascii_digit() || c == ':' || c == '-'))
        {
            return bad(
                "time",
                "expected a Slurm time such as `30`, `02:00:00` or `1-12:00:00`",
            );
        }
        if let Some(m) = &self.mem {
            let digits = m.trim_end_matches(['K', 'M', 'G', 'T']);
            if digits.is_empty()
                || !digits.chars().all(|c| c.is_ascii_digit())
                || m.len() - digits.len() > 1
            {
                return bad("mem", "expected a size such as `8G` or `16000M`");
            }
        }
        if self.cpus == Some(0) {
            return bad("cpus", "must be ≥ 1");
        }
        if let Some(t) = &self.gpu_type {
            name_ok(t).or_else(|e| bad("gpu_type", e))?;
        }
        option_args_ok(&self.extra).or_else(|e| bad("extra", e))
    }
}

/// Seconds of a Slurm time limit, in the formats sbatch(1) `--time` accepts: `minutes`,
/// `minutes:seconds`, `hours:minutes:seconds`, `days-hours`, `days-hours:minutes`,
/// `days-hours:minutes:seconds`. `None` for anything else (e.g. `UNLIMITED`).
pub fn time_limit_s(t: &str) -> Option<u64> {
    let num = |x: &str| -> Option<u64> {
        (!x.is_empty() && x.chars().all(|c| c.is_ascii_digit()))
            .then(|| x.parse().ok())
            .flatten()
    };
    let (days, rest) = match t.split_once('-') {
        Some((d, r)) => (Some(num(d)?), r),
        None => (None, t),
    };
    let f: Vec<u64> = rest.split(':').map(num).collect::<Option<_>>()?;
    let s = match (days, f.as_slice()) {
        (None, [m]) => m * 60,
        (None, [m, s]) => m * 60 + s,
        (None, [h, m, s]) => h * 3600 + m * 60 + s,
        (Some(d), [h]) => d * 86400 + h * 3600,
        (Some(d), [h, m]) => d * 86400 + h * 3600 + m * 60,
        (Some(d), [h, m, s]) => d * 86400 + h * 3600 + m * 60 + s,
        _ => return None,
    };
    Some(s)
}

/// A name that goes into a directive or a shell word: letters, digits and `._-/+@:,=`.
fn name_ok(v: &str) -> Result<(), &'static str> {
    if v.is_empty() {
        return Err("must not be empty");
    }
    if v.chars()
        .all(|c| c.is_ascii_alphanumeric() || "._-/+@:,=".contains(c))
    {
        Ok(())
    } else {
        Err("may contain only ASCII letters, digits and `._-/+@:,=`")
    }
}

fn single_line(v: &str) -> Result<(), &'static str> {
    if v.contains(['\n', '\r', '\0']) {
        Err("must be a single line")
    } else {
        Ok(())
    }
}

/// Extra sbatch options: each one `--name` or `--name=value`, single-line, no quotes.
fn option_args_ok(args: &[String]) -> Result<(), &'static str> {
    for a in args {
        single_line(a)?;
        if !a.starts_with("--") || a.contains(['\'', '"', '`', '$', ' ', '\\', ';']) {
            return Err(
                "each entry must be one long option such as `--constraint=skylake` (no spaces or quotes)",
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Profile, ProfileError> {
        Profile::parse(text, Path::new("p.yaml"))
    }

    #[test]
    fn empty_profile_is_the_default() {
        let p = parse("").expect("parses");
        assert_eq!(p, Profile::default());
        assert_eq!(p.group("gpu").gpus, Some(1));
        assert_eq!(p.group("cpu").gpus, Some(0));
    }

    #[test]
    fn full_profile_parses() {
        let p = parse(
            "partition: batch\naccount: cardio\nmodules: [gcc/12]\nthrottle: 20\nmax_array_size: 501\n\
             groups:\n  gpu: { partition: gpu, gpus: 2, gpu_type: a100, time: '02:00:00', mem: 32G, cpus: 8 }\n  cpu: { cpus: 4 }\n\
             abaqus: { module: abaqus/2023, licenses: 'abaqus@flex:12', cpus: 16, mem: 64G }\n",
        )
        .expect("parses");
        assert_eq!(p.group("gpu").gpus, Some(2));
        assert_eq!(p.abaqus.resources.cpus, Some(16));
        assert_eq!(p.abaqus.command, "abaqus");
        assert_eq!(p.max_array_size, 501);
    }

    #[test]
    fn abaqus_tokens_follow_the_licensing_formula() {
        let table = [
            (1, 5),
            (2, 6),
            (4, 8),
            (8, 12),
            (16, 16),
            (32, 21),
            (64, 28),
            (128, 38),
        ];
        for (cpus, tokens) in table {
            assert_eq!(abaqus_tokens(cpus), tokens, "{cpus} cores");
        }
        let p = parse("abaqus: { licenses: abaqus@flexlm, cpus: 8 }\n").expect("parses");
        assert_eq!(
            p.abaqus.license_option(8).as_deref(),
            Some("abaqus@flexlm:12")
        );
        assert_eq!(
            p.abaqus.license_option(1).as_deref(),
            Some("abaqus@flexlm:5")
        );
        let p = parse("abaqus: { licenses: 'abaqus:30' }\n").expect("parses");
        assert_eq!(p.abaqus.license_option(8).as_deref(), Some("abaqus:30"));
        assert_eq!(Profile::default().abaqus.license_option(8), None);
    }

    #[test]
    fn slurm_time_limits_parse() {
        assert_eq!(time_limit_s("30"), Some(1800));
        assert_eq!(time_limit_s("10:30"), Some(630));
        assert_eq!(time_limit_s("02:00:00"), Some(7200));
        assert_eq!(time_limit_s("1-12"), Some(129_600));
        assert_eq!(time_limit_s("1-00:30"), Some(88_200));
        assert_eq!(time_limit_s("1-00:00:10"), Some(86_410));
        assert_eq!(time_limit_s("1:2:3:4"), None);
        assert_eq!(time_limit_s(""), None);
    }

    #[test]
    fn packing_fields_parse_and_validate() {
        let p = parse("studies_per_task: 4\ntarget_task_minutes: 30\n").expect("parses");
        assert_eq!(p.studies_per_task, Some(4));
        assert_eq!(p.target_task_minutes, Some(30.0));
        assert!(parse("studies_per_task: 0\n").is_err());
        assert!(parse("target_task_minutes: -1\n").is_err());
        assert!(parse("abaqus: { scratch: relative/dir }\n").is_err());
        assert!(parse("abaqus: { scratch: '/tmp/$(id)' }\n").is_err());
        assert!(parse("abaqus: { scratch: /local/scratch, requeue: false }\n").is_ok());
    }

    #[test]
    fn shipped_profiles_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../workflows/slurm");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).expect("workflows/slurm").flatten() {
            let p = e.path();
            if p.extension().is_some_and(|x| x == "yaml") {
                let profile = Profile::load(&p).unwrap_or_else(|e| panic!("{e}"));
                n += 1;
                if p.ends_with("cpu.yaml") {
                    // The CPU-only profile asks for no GPU.
                    assert_eq!(profile.group("gpu").gpus, Some(0));
                }
                if p.ends_with("example.yaml") {
                    assert_eq!(
                        profile.abaqus.license_option(8).as_deref(),
                        Some("abaqus@flexlm:12")
                    );
                }
            }
        }
        assert!(n >= 3, "{n} profiles");
    }

    #[test]
    fn unknown_fields_and_groups_are_errors() {
        let e = parse("partitions: x\n")
            .expect_err("unknown field")
            .to_string();
        assert!(e.contains("unknown field `partitions`"), "{e}");
        let e = parse("groups: { tpu: {} }\n")
            .expect_err("unknown group")
            .to_string();
        assert!(e.contains("groups.tpu"), "{e}");
    }

    #[test]
    fn values_that_could_inject_shell_are_rejected() {
        for text in [
            "partition: 'a b'\n",
            "modules: ['x; rm -rf /']\n",
            "setup: [\"a\\nb\"]\n",
            "extra: ['--comment=$(id)']\n",
            "groups: { cpu: { time: '1h' } }\n",
            "groups: { cpu: { mem: 8GB } }\n",
            "throttle: 0\n",
            "max_array_size: 0\n",
        ] {
            assert!(parse(text).is_err(), "accepted: {text}");
        }
    }
}
