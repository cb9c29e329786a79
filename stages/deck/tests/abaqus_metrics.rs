//! The Abaqus metric code (`workflows/abaqus/tavr_metrics.py`) on results made here: its
//! hand-built cases, and the radial force of a CalculiX frame-alone crimp read from the
//! `.frd` file against the same solve's `.dat` reactions as `tavr_deck::frame_check` reads
//! them.

use std::path::{Path, PathBuf};
use std::process::Command;

use tavr_deck::frame_check::{self, FrameCheckParams};
use tavr_deck::stent::StentParams;

fn workflows() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../workflows/abaqus")
}

fn python(args: &[&str], envs: &[(&str, &str)]) {
    let out = Command::new("python3")
        .args(args)
        .envs(envs.iter().copied())
        .current_dir(workflows())
        .output()
        .expect("python3 runs (scripts/setup.sh installs it with numpy)");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{text}");
    assert!(out.status.success(), "python3 {args:?} failed:\n{text}");
}

#[test]
fn metric_code_holds_on_hand_built_cases() {
    python(&["-m", "unittest", "-v", "test_tavr_metrics"], &[]);
}

#[test]
fn radial_force_from_the_frd_equals_the_dat_reactions() {
    // A coarse frame (1 x 1 hex across each strut, 4 along it) crimped by 1 mm: seconds.
    let p = FrameCheckParams {
        stent: StentParams {
            width_divisions: 1,
            thickness_divisions: 1,
            segments_per_strut: 4,
            ..StentParams::default()
        },
        diameters_mm: vec![StentParams::default().outer_diameter_mm - 1.0],
        ..FrameCheckParams::default()
    };
    let dir = tempfile::tempdir().expect("tmp");
    let r = frame_check::run(&p, dir.path()).expect("ccx frame check");
    let f = &r.forces[0];
    assert!(f.radial_force_n > 0.0, "{f:?}");
    let frd = dir.path().join(format!("{}.frd", frame_check::JOB));
    python(
        &["-m", "unittest", "-v", "test_tavr_metrics.FrdFrameCheck"],
        &[
            ("TAVR_FRAME_FRD", frd.to_str().expect("utf-8 path")),
            ("TAVR_FRAME_FORCE_N", &format!("{:.9e}", f.radial_force_n)),
        ],
    );
}
