//! Whether the `gpu` group asks Slurm for a GPU when the profile does not say
//! (`groups.gpu.gpus` unset, e.g. `pipeline submit` without `--profile`).
//!
//! A GPU is asked for (`--gres=gpu:1`) only when all of these hold, and each one that does
//! not is said on stderr as the reason the group runs on CPUs:
//! - the cohort runs the heart net on a GPU backend (`heart.backend: wgpu`; the default
//!   `flex` is the CPU);
//! - this build has that backend (cargo feature `wgpu`);
//! - some node of the cluster has a `gpu` GRES (`sinfo -h -o '%P|%G'`: partition, `*` on the
//!   default one, and the nodes' generic resources, e.g. `gpu:a100:4(S:0-1)` or `(null)`;
//!   sinfo(1), "-o, --format": `%P`, `%G`). When the group's partition (the profile's, else
//!   the cluster's default) has none but another partition has, the group goes there.
//!
//! Parsing and the decision are pure; [`query_sinfo`] runs `sinfo`.

use std::process::Command;

/// One `sinfo` line: a partition and whether its nodes (of that line) have GPUs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PartitionGres {
    /// Partition name (without the default marker).
    pub partition: String,
    /// The cluster's default partition (`*` in `%P`).
    pub default: bool,
    /// A `gpu` GRES with a count > 0.
    pub gpus: bool,
}

/// Parses `sinfo -h -o '%P|%G'`.
pub fn parse_sinfo_gres(text: &str) -> Vec<PartitionGres> {
    text.lines()
        .filter_map(|l| {
            let (p, g) = l.trim().split_once('|')?;
            let p = p.trim();
            let (partition, default) = match p.strip_suffix('*') {
                Some(n) => (n.to_string(), true),
                None => (p.to_string(), false),
            };
            (!partition.is_empty()).then(|| PartitionGres {
                partition,
                default,
                gpus: has_gpu(g.trim()),
            })
        })
        .collect()
}

/// Whether a `%G` value names a GPU: `gpu:2`, `gpu:a100:4(S:0-1)`, `mps:100,gpu:v100:2`;
/// not `(null)` or `gpu:0`.
fn has_gpu(gres: &str) -> bool {
    // Split at commas outside parentheses (`(S:0,1)` lists sockets).
    let mut items = Vec::new();
    let (mut depth, mut start) = (0usize, 0usize);
    for (i, c) in gres.char_indices() {
        match c {
            '(' => depth += 1,
            ')' => depth = depth.saturating_sub(1),
            ',' if depth == 0 => {
                items.push(&gres[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    items.push(&gres[start..]);
    items.iter().any(|item| {
        let item = item.split('(').next().unwrap_or_default().trim();
        if item.split(':').next() != Some("gpu") {
            return false;
        }
        // The count is the last field (`gpu:a100:4`); `gpu` alone counts one.
        match item.rsplit(':').next().map(str::parse::<u64>) {
            Some(Ok(n)) => n > 0,
            _ => true,
        }
    })
}

/// What the `gpu` group asks for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GpuDecision {
    /// GPUs per task (0 or 1).
    pub gpus: u32,
    /// A partition to send the group to (one with GPUs, when the group's own has none).
    pub partition: Option<String>,
    /// What to tell the user (why CPUs, or where the GPUs are).
    pub note: String,
}

/// Decides; `sinfo` is `Err(why)` when it could not be asked.
pub fn decide(
    sinfo: Result<&[PartitionGres], &str>,
    partition: Option<&str>,
    cohort_uses_gpu_backend: bool,
    backend_built: bool,
    stages: &str,
) -> GpuDecision {
    let mut why_not = Vec::new();
    if !cohort_uses_gpu_backend {
        why_not.push(
            "the cohort runs the heart net on the CPU (`heart.backend` is `flex`, the default; `wgpu` uses a GPU)"
                .to_string(),
        );
    } else if !backend_built {
        why_not.push(
            "this build of pipeline has no GPU backend (built without the `wgpu` feature)"
                .to_string(),
        );
    }
    let mut target = None;
    match sinfo {
        Ok(rows) => {
            let with_gpu: Vec<&PartitionGres> = rows.iter().filter(|r| r.gpus).collect();
            let own = |r: &&PartitionGres| match partition {
                Some(p) => r.partition == p,
                None => r.default,
            };
            if with_gpu.is_empty() {
                let gres: Vec<&str> = rows.iter().map(|r| r.partition.as_str()).collect();
                why_not.push(format!(
                    "no node of this cluster has a `gpu` GRES (sinfo, partitions: {})",
                    if gres.is_empty() {
                        "none listed".to_string()
                    } else {
                        gres.join(", ")
                    }
                ));
            } else if !with_gpu.iter().any(own) {
                let mut names: Vec<&str> = with_gpu.iter().map(|r| r.partition.as_str()).collect();
                names.sort_unstable();
                names.dedup();
                target = names.first().map(|s| s.to_string());
            }
        }
        Err(e) if why_not.is_empty() => {
            return GpuDecision {
                gpus: 1,
                partition: None,
                note: format!(
                    "could not ask sinfo for the cluster's GPUs ({e}); the gpu group ({stages}) asks for one GPU (set `groups.gpu.gpus` in a profile to decide)"
                ),
            };
        }
        Err(_) => {}
    }
    if !why_not.is_empty() {
        return GpuDecision {
            gpus: 0,
            partition: None,
            note: format!(
                "the gpu group ({stages}) runs on CPUs without --gres: {}",
                why_not.join("; ")
            ),
        };
    }
    match target {
        Some(p) => GpuDecision {
            gpus: 1,
            note: format!(
                "the gpu group ({stages}) goes to partition `{p}`, which has GPUs (the {} has none)",
                partition.map_or_else(
                    || "default partition".to_string(),
                    |q| format!("partition `{q}`")
                )
            ),
            partition: Some(p),
        },
        None => GpuDecision {
            gpus: 1,
            partition: None,
            note: format!("the gpu group ({stages}) asks for one GPU per task (--gres=gpu:1)"),
        },
    }
}

/// Runs `sinfo -h -o '%P|%G'`.
pub fn query_sinfo() -> Result<Vec<PartitionGres>, String> {
    let out = Command::new("sinfo")
        .args(["-h", "-o", "%P|%G"])
        .output()
        .map_err(|e| format!("cannot run sinfo: {e}"))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        return Err(format!(
            "sinfo failed: {}",
            err.lines().last().unwrap_or_default().trim()
        ));
    }
    Ok(parse_sinfo_gres(&String::from_utf8_lossy(&out.stdout)))
}

#[cfg(test)]
mod tests {
    use super::*;

    const CPU_ONLY: &str = "debug*|(null)\n";
    const MIXED: &str = "batch*|(null)\nbatch*|(null)\ngpu|gpu:a100:4(S:0-1)\nviz|gpu:0\n";

    #[test]
    fn sinfo_gres_lines_parse() {
        let rows = parse_sinfo_gres(MIXED);
        assert_eq!(rows.len(), 4);
        assert_eq!(
            rows[0],
            PartitionGres {
                partition: "batch".into(),
                default: true,
                gpus: false
            }
        );
        assert!(rows[2].gpus && !rows[2].default);
        assert!(!rows[3].gpus, "gpu:0 is no GPU");
        assert!(has_gpu("mps:100,gpu:v100:2(S:0,1)"));
        assert!(has_gpu("gpu:2"));
        assert!(!has_gpu("(null)"));
        assert!(!has_gpu("gpfs:1"));
    }

    #[test]
    fn cpu_only_cluster_runs_the_gpu_group_on_cpus_and_says_why() {
        let rows = parse_sinfo_gres(CPU_ONLY);
        let d = decide(Ok(&rows), None, true, true, "load, crop, heart");
        assert_eq!(d.gpus, 0);
        assert!(
            d.note.contains("no node of this cluster has a `gpu` GRES"),
            "{}",
            d.note
        );
        assert!(d.note.contains("load, crop, heart"), "{}", d.note);
        // The CPU backend needs no GPU, whatever the cluster has.
        let rows = parse_sinfo_gres(MIXED);
        let d = decide(Ok(&rows), None, false, true, "x");
        assert_eq!(d.gpus, 0);
        assert!(d.note.contains("`flex`"), "{}", d.note);
        let d = decide(Ok(&rows), None, true, false, "x");
        assert_eq!(d.gpus, 0);
        assert!(d.note.contains("without the `wgpu` feature"), "{}", d.note);
    }

    #[test]
    fn gpus_are_asked_for_where_they_are() {
        let rows = parse_sinfo_gres(MIXED);
        // The default partition has none: the group goes to the one that has.
        let d = decide(Ok(&rows), None, true, true, "x");
        assert_eq!((d.gpus, d.partition.as_deref()), (1, Some("gpu")));
        // Its own partition has GPUs: stays.
        let d = decide(Ok(&rows), Some("gpu"), true, true, "x");
        assert_eq!((d.gpus, d.partition), (1, None));
        // sinfo unreachable: the documented default (one GPU), said so.
        let d = decide(Err("no controller"), None, true, true, "x");
        assert_eq!(d.gpus, 1);
        assert!(d.note.contains("could not ask sinfo"), "{}", d.note);
        // ... but a CPU-backend cohort needs no sinfo to know.
        let d = decide(Err("no controller"), None, false, true, "x");
        assert_eq!(d.gpus, 0);
    }
}
