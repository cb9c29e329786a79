//! The isolated TetGen call through the crate's test worker binary.

use std::time::Duration;

use tavr_tetgen_sys::{
    TetInput, TetgenError, TetgenStatus, WorkerCommand, cube, tetrahedralize,
    tetrahedralize_unchecked,
};

fn worker() -> WorkerCommand {
    WorkerCommand::new(
        env!("CARGO_BIN_EXE_tavr-tetgen-worker"),
        Vec::<String>::new(),
    )
}

const T: Duration = Duration::from_secs(30);

fn volume(p: &[[f64; 3]], t: &[u32; 4]) -> f64 {
    let [a, b, c, d] = t.map(|i| p[i as usize]);
    let s = |x: [f64; 3], y: [f64; 3]| [x[0] - y[0], x[1] - y[1], x[2] - y[2]];
    let (u, v, w) = (s(b, a), s(c, a), s(d, a));
    (u[0] * (v[1] * w[2] - v[2] * w[1]) - u[1] * (v[0] * w[2] - v[2] * w[0])
        + u[2] * (v[0] * w[1] - v[1] * w[0]))
        / 6.0
}

/// A UV sphere of radius `r` (closed, outward).
fn sphere(r: f64, centre: [f64; 3], n_lat: usize, n_lon: usize) -> TetInput {
    let mut points = vec![[centre[0], centre[1], centre[2] + r]];
    for i in 1..n_lat {
        let th = std::f64::consts::PI * i as f64 / n_lat as f64;
        for j in 0..n_lon {
            let ph = 2.0 * std::f64::consts::PI * j as f64 / n_lon as f64;
            points.push([
                centre[0] + r * th.sin() * ph.cos(),
                centre[1] + r * th.sin() * ph.sin(),
                centre[2] + r * th.cos(),
            ]);
        }
    }
    points.push([centre[0], centre[1], centre[2] - r]);
    let south = (points.len() - 1) as u32;
    let ring = |i: usize, j: usize| (1 + (i - 1) * n_lon + j % n_lon) as u32;
    let mut triangles = Vec::new();
    for j in 0..n_lon {
        triangles.push([0, ring(1, j), ring(1, j + 1)]);
        triangles.push([south, ring(n_lat - 1, j + 1), ring(n_lat - 1, j)]);
    }
    for i in 1..n_lat - 1 {
        for j in 0..n_lon {
            triangles.push([ring(i, j), ring(i + 1, j), ring(i + 1, j + 1)]);
            triangles.push([ring(i, j), ring(i + 1, j + 1), ring(i, j + 1)]);
        }
    }
    TetInput {
        points,
        triangles,
        ..TetInput::default()
    }
}

#[test]
fn tetrahedralize_works() {
    let s = sphere(2.0, [1.0, -3.0, 5.0], 16, 24);
    let m = tetrahedralize("sphere", &s, "pq1.2a0.05YQ", &worker(), T).expect("sphere meshes");
    assert_eq!(m.n_input_points, s.points.len());
    assert_eq!(
        &m.points[..s.points.len()],
        &s.points[..],
        "input points first and unchanged"
    );
    assert!(m.points.len() > s.points.len(), "interior Steiner points");
    let vols: Vec<f64> = m.tets.iter().map(|t| volume(&m.points, t)).collect();
    assert!(vols.iter().all(|&v| v > 0.0), "all tets positive");
    let total: f64 = vols.iter().sum();
    let closed = tavr_tetgen_sys::check_surface(&s).volume;
    assert!(
        (total - closed).abs() < 1e-9 * closed,
        "{total} vs {closed}"
    );
    assert_eq!(m.faces.len(), s.triangles.len(), "Y keeps the boundary");
}

#[test]
fn facet_markers_come_back() {
    let mut c = cube([0.0; 3], [2.0; 3]);
    c.markers = Some((0..12).map(|i| 1 + i / 2).collect());
    let m = tetrahedralize("cube", &c, "pYQ", &worker(), T).expect("cube meshes");
    let mut got = m.face_markers.clone();
    got.sort_unstable();
    assert_eq!(got, vec![1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6]);
}

/// Two interpenetrating cubes as one closed, manifold but self-intersecting surface: the case
/// that segfaults TetGen 1.5 with `Y` (as seen when running it). The call must fail, this process
/// must not.
#[test]
fn self_intersecting_input_fails_only_the_call() {
    let a = cube([0.0; 3], [2.0; 3]);
    let b = cube([1.0, 1.0, 1.0], [3.0, 3.2, 3.4]);
    let mut s = a.clone();
    s.points.extend(&b.points);
    s.triangles
        .extend(b.triangles.iter().map(|t| t.map(|i| i + 8)));
    assert!(
        tavr_tetgen_sys::check_surface(&s).is_valid(),
        "pre-checks cannot see intersections"
    );
    let e = tetrahedralize("phantom-042", &s, "pq1.2YQ", &worker(), T).expect_err("must fail");
    let msg = e.to_string();
    eprintln!("self-intersecting: {msg}");
    assert!(
        msg.contains("phantom-042") && msg.contains("pq1.2YQ"),
        "{msg}"
    );
    assert!(
        matches!(
            e,
            TetgenError::Crashed { .. }
                | TetgenError::Rejected {
                    status: TetgenStatus::TetgenThrew { .. },
                    ..
                }
        ),
        "{e:?}"
    );
    // The `d` pass detects the intersection instead of crashing.
    let d = tetrahedralize("phantom-042", &s, "pdQ", &worker(), T).expect("d pass runs");
    assert!(d.tets.is_empty());
    // And the next call in this process still works.
    tetrahedralize("after", &a, "pQ", &worker(), T).expect("next call fine");
}

#[test]
fn coplanar_input_is_refused_or_isolated() {
    let flat = TetInput {
        points: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]],
        triangles: vec![[0, 1, 2], [1, 3, 2], [0, 2, 1], [1, 2, 3]],
        ..TetInput::default()
    };
    let e = tetrahedralize("flat", &flat, "pQ", &worker(), T).expect_err("refused");
    assert!(matches!(e, TetgenError::InvalidSurface { .. }), "{e:?}");
    // Without pre-checks TetGen aborts (or throws) inside the worker.
    let e = tetrahedralize_unchecked("flat", &flat, "pQ", &worker(), T).expect_err("fails");
    eprintln!("coplanar: {e}");
    assert!(
        matches!(
            e,
            TetgenError::Crashed { .. } | TetgenError::Rejected { .. }
        ),
        "{e:?}"
    );
}

#[test]
fn worker_failures_are_errors() {
    let c = cube([0.0; 3], [1.0; 3]);
    let hang = WorkerCommand::new("/bin/sleep", ["20"]);
    let t0 = std::time::Instant::now();
    let e = tetrahedralize("s", &c, "pQ", &hang, Duration::from_millis(300)).expect_err("timeout");
    assert!(
        matches!(e, TetgenError::Timeout { .. }) && e.is_crash(),
        "{e:?}"
    );
    assert!(t0.elapsed() < Duration::from_secs(5));
    let e = tetrahedralize(
        "s",
        &c,
        "pQ",
        &WorkerCommand::new("/bin/false", Vec::<String>::new()),
        T,
    )
    .expect_err("exit 1");
    assert!(
        matches!(e, TetgenError::WorkerFailed { code: 1, .. }),
        "{e:?}"
    );
    let e = tetrahedralize(
        "s",
        &c,
        "pQ",
        &WorkerCommand::new("/nonexistent/worker", Vec::<String>::new()),
        T,
    )
    .expect_err("spawn");
    assert!(matches!(e, TetgenError::Spawn { .. }), "{e:?}");
    let e = tetrahedralize("s", &c, "pQk", &worker(), T).expect_err("switch");
    assert!(matches!(e, TetgenError::Switches { .. }), "{e:?}");
}

#[test]
fn memory_limit_is_enforced() {
    // 64 MiB of address space is too little for TetGen on a fine request: the worker dies or
    // reports an allocation failure, never this process.
    let s = sphere(5.0, [0.0; 3], 40, 60);
    let mut w = worker();
    w.max_memory_bytes = Some(64 << 20);
    let r = tetrahedralize("mem", &s, "pq1.2a0.00005YQ", &w, T);
    assert!(r.is_err(), "expected a failure under the memory limit");
}

#[test]
fn detect_pass_on_a_clean_surface_finds_nothing() {
    let s = sphere(2.0, [0.0; 3], 8, 12);
    let r = tetrahedralize("clean", &s, "pdQ", &worker(), T);
    match r {
        Ok(m) => assert!(
            m.tets.is_empty() && m.faces.is_empty(),
            "{} faces",
            m.faces.len()
        ),
        Err(e) => panic!("{e:?}"),
    }
}

/// The per-call scratch directory goes where the caller says and is gone after the call.
/// `pipeline run` puts it in the job's temp output dir, so a `kill -9` mid-TetGen leaves
/// nothing in `$TMPDIR` (scripts/soak.sh found such leftovers).
#[test]
fn scratch_goes_into_the_given_dir_and_is_removed() {
    let dir = tempfile::tempdir().expect("tmp");
    let w = worker().scratch_in(dir.path());
    let m = tetrahedralize("s", &cube([0.0; 3], [2.0; 3]), "pQ", &w, T).expect("mesh");
    assert!(!m.tets.is_empty());
    assert_eq!(
        std::fs::read_dir(dir.path()).expect("ls").count(),
        0,
        "scratch left behind"
    );
    // A scratch dir that cannot exist is an error naming it (so it really is used).
    let gone = dir.path().join("missing");
    let err = tetrahedralize(
        "s",
        &cube([0.0; 3], [2.0; 3]),
        "pQ",
        &worker().scratch_in(&gone),
        T,
    )
    .expect_err("no scratch dir");
    assert!(err.to_string().contains("missing"), "{err}");
}

/// A worker whose parent is already gone does nothing (it also gets SIGKILL when the parent
/// dies later, PR_SET_PDEATHSIG): a killed `pipeline run` leaves no TetGen running.
#[test]
fn worker_of_a_dead_parent_exits_at_once() {
    let dir = tempfile::tempdir().expect("tmp");
    let run = |parent: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_tavr-tetgen-worker"))
            .env(
                tavr_tetgen_sys::ENV_REQUEST,
                dir.path().join("no-request.bin"),
            )
            .env(
                tavr_tetgen_sys::ENV_RESPONSE,
                dir.path().join("response.bin"),
            )
            .env(tavr_tetgen_sys::ENV_PARENT, parent)
            .status()
            .expect("spawn")
            .code()
    };
    assert_eq!(
        run("4294967295"),
        Some(i32::from(tavr_tetgen_sys::exit::ORPHANED))
    );
    // With the right parent it gets as far as reading the (missing) request.
    assert_eq!(
        run(&std::process::id().to_string()),
        Some(i32::from(tavr_tetgen_sys::exit::IO))
    );
    assert!(!dir.path().join("response.bin").exists());
}
