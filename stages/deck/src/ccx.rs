//! The CalculiX check: a linear static deck of the study's heart + calcification mesh with the
//! TAVR boundary conditions (distal aorta and LV base free to move radially only), a lumen
//! pressure, a `ccx` run in its own directory with a timeout, and a verdict read from the
//! outputs (the rules at [`fea_check_stage`]).
//!
//! The check exists to catch meshes that look fine but do not solve: inverted elements (ccx 2.20
//! reports `nonpositive jacobian determinant` and fails the run), calcification that is not
//! stitched to the tissue (a floating piece makes the stiffness matrix singular), or ids and sets
//! that do not resolve.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use rustc_hash::{FxHashMap, FxHashSet};

use serde::{Deserialize, Serialize};
use tavr_mesh::{ElementKind, Mesh};
use tavr_template::bundle::Bundle;

use crate::error::DeckError;
use crate::geom::{V3, add, fit_plane, scale};
use crate::materials::{Linear, TissueMaterials};
use crate::study::{self, CA_ELSET, Split};
use crate::text::{DeckWriter, check_deck, num};

/// Hex formulation for the ccx check.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum HexType {
    /// Full integration (locks in bending of the one-layer leaflets).
    C3D8,
    /// Incompatible modes: bending-accurate with one layer through a thin wall; in ccx 2.20's
    /// element list (CalculiX 2.20 User's Manual §6.2) and accepted when we ran it.
    C3D8I,
}

/// Linear solver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Solver {
    /// Direct; the Debian default (Debian's `calculix-ccx` 2.20 package is built with SPOOLES and
    /// ARPACK only, no PARDISO or PaStiX).
    Spooles,
    /// `SOLVER=ITERATIVE CHOLESKY`: 2.8× faster and 13× less memory at 150k nodes, 0.7 % off in
    /// max |u| (our measurement: ccx 2.20, linear static tube, 2 threads).
    IterativeCholesky,
}

/// Parameters of the FEA check (hashed into its cache key).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeaCheckParams {
    /// Lumen pressure (MPa): 16 kPa ≈ 120 mmHg, systolic (the example).
    pub pressure_mpa: f64,
    pub hex_type: HexType,
    pub solver: Solver,
    pub materials: TissueMaterials,
    /// Wall-clock limit of the ccx run (s). SPOOLES needs ≈ 133 s at 100k nodes on 2 CPUs (our
    /// measurement, ccx 2.20); 900 s leaves room for the fine template on a loaded node.
    pub timeout_s: u64,
    /// `OMP_NUM_THREADS` for ccx (the timings above were measured with 2).
    pub threads: usize,
    /// ccx executable.
    pub ccx: String,
    /// A converged run whose max |u| over the walls the boundary conditions hold (AORTA and
    /// LV nodes) exceeds this (mm) is judged failed: a near-singular system (e.g. a piece held
    /// only by round-off) "solves" with absurd displacements. 20 mm is about the annulus radius;
    /// 40 full-size phantoms (`pipeline phantom --size full`, seeds 777 × 12 and 778 × 28) reach
    /// 0.7–1.8 mm in the LV and 3.0–9.6 mm in the aortic wall.
    pub max_displacement_mm: f64,
    /// The same bound for every node, the leaflets and calcification included (mm). Leaflets
    /// hang from the root as cantilevers, so their free edges swing with the dilating wall:
    /// 5.8–15.1 mm on those phantoms (calcium on them up to 11.6 mm), 21.7 mm on one in an
    /// earlier run (issue 25, item 8), which the 20 mm bound used to fail although its mesh was
    /// sound. 100 mm is the size of the whole mesh: no node of a connected linear model moves
    /// that far under 16 kPa.
    pub max_any_displacement_mm: f64,
}

impl Default for FeaCheckParams {
    fn default() -> FeaCheckParams {
        FeaCheckParams {
            pressure_mpa: 0.016,
            hex_type: HexType::C3D8I,
            solver: Solver::Spooles,
            materials: TissueMaterials::default(),
            timeout_s: 900,
            threads: 2,
            ccx: "ccx".into(),
            max_displacement_mm: 20.0,
            max_any_displacement_mm: 100.0,
        }
    }
}

/// Result of the FEA check (`summary.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeaSummary {
    pub converged: bool,
    /// Why not, one line each (empty when converged).
    pub reasons: Vec<String>,
    pub n_nodes: usize,
    pub n_elements: usize,
    pub n_ca_elements: usize,
    /// Connected pieces of the mesh that no boundary condition reaches.
    pub floating_pieces: usize,
    pub exit_code: Option<i32>,
    pub timed_out: bool,
    pub wall_time_s: f64,
    pub max_displacement_mm: Option<f64>,
    /// Max |u| (mm) per element set (template components, then `CA`), as judged by
    /// `max_displacement_mm` (AORTA, LV) and `max_any_displacement_mm` (all).
    #[serde(default)]
    pub max_displacement_by_set_mm: Vec<(String, f64)>,
    /// Max nodal von Mises stress (MPa) per element set (nodal values from the .frd, i.e.
    /// extrapolated and averaged at shared nodes).
    pub max_von_mises_mpa: Vec<(String, f64)>,
    /// Step time reached (.sta) and the period asked for.
    pub step_time: Option<f64>,
    pub step_period: f64,
    pub params: FeaCheckParams,
}

/// Step period written on the `*STATIC` line (linear static: one increment of 1.0).
const STEP_PERIOD: f64 = 1.0;

/// Material role of a template component name.
fn material_of(name: &str, m: &TissueMaterials) -> Linear {
    let up = name.to_ascii_uppercase();
    if up.starts_with("LEAFLET") {
        m.leaflet
    } else if up == "AORTA" {
        m.aorta
    } else if up == CA_ELSET {
        m.calcium
    } else {
        m.lv
    }
}

/// Cylindrical transform axis for a ring node set: least-squares plane of the ring nodes,
/// points a (centroid) and b (centroid + 10 mm along the normal) on its axis.
pub fn ring_axis(nodes: &[V3], set: &[u32], name: &str) -> Result<(V3, V3), DeckError> {
    let pts: Vec<V3> = set.iter().map(|&i| nodes[i as usize]).collect();
    let (c, n) = fit_plane(&pts).ok_or_else(|| DeckError::Placement {
        reason: format!("node set {name} is not a ring"),
    })?;
    Ok((c, add(c, scale(n, 10.0))))
}

/// The two rings that get radial-only conditions (Pak et al. 2024 §V-F: "nodes at the distal end
/// of the aorta and bottom of the left ventricle ... allow radial expansion only").
pub const RADIAL_RINGS: [&str; 2] = ["AORTA_OUTLET", "LV_BASE"];

/// Lumen faces: the S1 face (nodes 1–4) of every AORTA hex whose S1 face lies on the
/// component boundary (the innermost layer; see `Mesh::base_hexes`).
pub fn lumen_faces(t: &Mesh) -> Result<Vec<u64>, DeckError> {
    let c = t
        .component_index("AORTA")
        .ok_or_else(|| DeckError::Template {
            path: PathBuf::from("template.inp"),
            reason: "no AORTA component".into(),
        })?;
    let out: Vec<u64> = t
        .base_hexes(c)
        .into_iter()
        .map(|e| t.element_ids[e as usize])
        .collect();
    Ok(out)
}

fn ccx_type(kind: ElementKind, hex: HexType) -> Result<&'static str, DeckError> {
    Ok(match kind {
        ElementKind::Tet4 => "C3D4",
        ElementKind::Wedge6 => "C3D6",
        ElementKind::Hex8 => match hex {
            HexType::C3D8 => "C3D8",
            HexType::C3D8I => "C3D8I",
        },
        // ccx 2.20: "C3D5 is an unknown element type" (not in CalculiX 2.20 User's Manual §6.2).
        ElementKind::Pyramid5 => {
            return Err(DeckError::MeshMismatch {
                reason: "pyramids (C3D5) cannot be solved by CalculiX".into(),
            });
        }
    })
}

/// Writes the heart and calcification mesh blocks shared by both decks: one `*NODE` block
/// (template ids with study coordinates, then calcification nodes, then `extra_nodes`, then the
/// optional `node_marker` comment: meshio keeps only the last `*NODE` block it reads, meshio
/// issue #1528, so all nodes go in one), one `*ELEMENT` block per template component and kind, the
/// calcification tets, the template node sets.
pub(crate) fn write_mesh_blocks(
    w: &mut DeckWriter,
    bundle: &Bundle,
    split: &Split,
    extra_nodes: &[(u64, V3)],
    node_marker: Option<&str>,
    type_of: &dyn Fn(ElementKind) -> Result<&'static str, DeckError>,
) -> Result<(), DeckError> {
    let t = &bundle.mesh;
    w.keyword("*NODE");
    w.node_lines("node", &t.node_ids, &split.heart_nodes)?;
    for (what, list) in [
        ("calcification node", &split.ca.nodes),
        ("device node", &extra_nodes.to_vec()),
    ] {
        let ids: Vec<u64> = list.iter().map(|n| n.0).collect();
        let xs: Vec<V3> = list.iter().map(|n| n.1).collect();
        w.node_lines(what, &ids, &xs)?;
    }
    if let Some(m) = node_marker {
        w.out.push_str(m);
        w.out.push('\n');
    }
    for (ci, comp) in t.components.iter().enumerate() {
        crate::text::check_name("component", &comp.name)?;
        for kind in ElementKind::ALL {
            let els: Vec<usize> = (0..t.elements.len())
                .filter(|&e| t.element_component[e] as usize == ci && t.elements[e].kind == kind)
                .collect();
            if els.is_empty() {
                continue;
            }
            w.keyword(&format!(
                "*ELEMENT, TYPE={}, ELSET={}",
                type_of(kind)?,
                comp.name
            ));
            for e in els {
                w.element_line(
                    t.element_ids[e],
                    t.elements[e]
                        .nodes()
                        .iter()
                        .map(|&n| t.node_ids[n as usize]),
                );
            }
        }
    }
    if !split.ca.tets.is_empty() {
        w.keyword(&format!(
            "*ELEMENT, TYPE={}, ELSET={CA_ELSET}",
            type_of(ElementKind::Tet4)?
        ));
        for (id, n) in &split.ca.tets {
            w.element_line(*id, n.iter().copied());
        }
    }
    for (name, set) in &t.node_sets {
        crate::text::check_name("node set", name)?;
        w.keyword(&format!("*NSET, NSET={name}"));
        w.list(set.iter().map(|&i| t.node_ids[i as usize]));
    }
    Ok(())
}

/// Checks ids are in range and unique across heart and calcification.
pub(crate) fn check_ids(
    bundle: &Bundle,
    split: &Split,
    reserved_from: u64,
) -> Result<(), DeckError> {
    let mut nodes: FxHashSet<u64> = bundle.mesh.node_ids.iter().copied().collect();
    for &(id, _) in &split.ca.nodes {
        if id == 0 || id >= reserved_from {
            return Err(DeckError::IdCollision {
                what: "calcification node",
                id,
                other: "the reserved device id range",
            });
        }
        if !nodes.insert(id) {
            return Err(DeckError::IdCollision {
                what: "calcification node",
                id,
                other: "a template node",
            });
        }
    }
    let mut elems: FxHashSet<u64> = bundle.mesh.element_ids.iter().copied().collect();
    for &(id, _) in &split.ca.tets {
        if id == 0 || id >= reserved_from {
            return Err(DeckError::IdCollision {
                what: "calcification element",
                id,
                other: "the reserved device id range",
            });
        }
        if !elems.insert(id) {
            return Err(DeckError::IdCollision {
                what: "calcification element",
                id,
                other: "a template element",
            });
        }
    }
    Ok(())
}

/// Builds the CalculiX deck text. Returns the text and the number of calcification elements.
pub fn ccx_deck(
    mesh: &Mesh,
    bundle: &Bundle,
    p: &FeaCheckParams,
) -> Result<(String, Split), DeckError> {
    if !(p.pressure_mpa.is_finite() && p.pressure_mpa > 0.0) {
        return Err(DeckError::Param {
            field: "pressure_mpa",
            reason: format!("{} is not a positive number", p.pressure_mpa),
        });
    }
    let split = study::split(mesh, bundle)?;
    check_ids(bundle, &split, tavr_mesh::inp::MAX_ID + 1)?;
    let t = &bundle.mesh;
    let mut w = DeckWriter::with_capacity(t.nodes.len() * 80 + t.elements.len() * 70 + 4096);
    w.keyword("*HEADING");
    w.data("TAVR pipeline FEA check: linear static lumen pressurisation (CalculiX 2.20)");
    w.comment("generated by tavr-deck; units mm, N, MPa; do not edit");
    let hex = p.hex_type;
    write_mesh_blocks(&mut w, bundle, &split, &[], None, &|k| ccx_type(k, hex))?;

    w.comment("aortic lumen: S1 faces (nodes 1-4) of the innermost AORTA hex layer");
    w.keyword("*SURFACE, NAME=LUMEN, TYPE=ELEMENT");
    for id in lumen_faces(t)? {
        w.data(&format!("{id}, S1"));
    }

    let mut sets: Vec<String> = t.components.iter().map(|c| c.name.clone()).collect();
    if !split.ca.tets.is_empty() {
        sets.push(CA_ELSET.to_string());
    }
    crate::text::check_unique(
        "element set",
        sets.iter()
            .map(String::as_str)
            .chain(t.node_sets.keys().map(String::as_str))
            .chain(["LUMEN"]),
    )?;
    for s in &sets {
        let m = material_of(s, &p.materials);
        w.comment("linear elastic equivalent; sources in tavr-deck materials.rs");
        w.keyword(&format!("*MATERIAL, NAME=M_{s}"));
        w.keyword("*ELASTIC");
        w.data(&format!("{}, {}", num("E", m.e_mpa)?, num("nu", m.nu)?));
        w.keyword(&format!("*SOLID SECTION, ELSET={s}, MATERIAL=M_{s}"));
    }

    w.comment("radial-only rings: cylindrical systems (1 = r, 2 = theta, 3 = axial); theta and axial fixed");
    for ring in RADIAL_RINGS {
        let (a, b) = ring_axis(&split.heart_nodes, study::template_set(bundle, ring)?, ring)?;
        w.keyword(&format!("*TRANSFORM, NSET={ring}, TYPE=C"));
        w.data(&axis_line(a, b)?);
    }
    w.keyword("*BOUNDARY");
    for ring in RADIAL_RINGS {
        w.data(&format!("{ring}, 2, 3"));
    }

    w.keyword("*STEP");
    match p.solver {
        Solver::Spooles => w.keyword("*STATIC, SOLVER=SPOOLES"),
        Solver::IterativeCholesky => w.keyword("*STATIC, SOLVER=ITERATIVE CHOLESKY"),
    }
    w.data(&format!(
        "{}, {}",
        num("increment", STEP_PERIOD)?,
        num("period", STEP_PERIOD)?
    ));
    w.keyword("*DSLOAD");
    w.data(&format!(
        "LUMEN, P, {}",
        num("pressure_mpa", p.pressure_mpa)?
    ));
    w.keyword("*NODE FILE");
    w.data("U");
    w.keyword("*EL FILE");
    w.data("S");
    w.keyword("*END STEP");
    check_deck(&w.out, w.keyword_count())?;
    Ok((w.out, split))
}

/// `max` that keeps a NaN (`f64::max` drops it, so a NaN displacement would pass a bound).
fn nan_max(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.max(b)
    }
}

/// Why a converged run's displacements say the system was near-singular (empty when they do
/// not): `max_u` over every node against `max_any_displacement_mm`, the AORTA and LV sets of
/// `by_set` against `max_displacement_mm`.
#[allow(clippy::neg_cmp_op_on_partial_ord)] // a NaN displacement fails too, on purpose
fn displacement_verdict(max_u: f64, by_set: &[(String, f64)], p: &FeaCheckParams) -> Vec<String> {
    let mut out = Vec::new();
    let wall = by_set
        .iter()
        .filter(|(n, _)| n == "AORTA" || n == "LV")
        .map(|s| s.1)
        .fold(0.0, nan_max);
    if !(wall <= p.max_displacement_mm) {
        out.push(format!(
            "max displacement of the aortic wall and LV {wall:.3e} mm exceeds {} mm \
             (near-singular system)",
            p.max_displacement_mm
        ));
    }
    if !(max_u <= p.max_any_displacement_mm) {
        let worst = by_set
            .iter()
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map_or("?", |s| s.0.as_str());
        out.push(format!(
            "max displacement {max_u:.3e} mm (in {worst}) exceeds {} mm (near-singular system)",
            p.max_any_displacement_mm
        ));
    }
    out
}

/// `*TRANSFORM` data line: two points on the cylinder axis.
pub(crate) fn axis_line(a: V3, b: V3) -> Result<String, DeckError> {
    let mut s = String::with_capacity(150);
    for (k, v) in a.iter().chain(b.iter()).enumerate() {
        if !crate::text::writable(*v) {
            return Err(DeckError::NonFinite {
                field: "transform axis",
                id: 0,
                value: *v,
            });
        }
        if k > 0 {
            s.push(',');
        }
        crate::text::push_coord(&mut s, *v);
    }
    Ok(s)
}

/// Connected pieces of the heart + calcification mesh that contain no node of a radial ring.
pub fn floating_pieces(bundle: &Bundle, split: &Split) -> usize {
    let t = &bundle.mesh;
    let mut index: FxHashMap<u64, usize> = t
        .node_ids
        .iter()
        .enumerate()
        .map(|(i, &id)| (id, i))
        .collect();
    for (k, (id, _)) in split.ca.nodes.iter().enumerate() {
        index.insert(*id, t.nodes.len() + k);
    }
    let n = t.nodes.len() + split.ca.nodes.len();
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(p: &mut [usize], mut i: usize) -> usize {
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    let mut used = vec![false; n];
    let mut join = |nodes: &[usize], parent: &mut Vec<usize>| {
        for &a in nodes {
            used[a] = true;
            let (ra, rb) = (find(parent, nodes[0]), find(parent, a));
            if ra != rb {
                parent[ra.max(rb)] = ra.min(rb);
            }
        }
    };
    for e in &t.elements {
        let v: Vec<usize> = e.nodes().iter().map(|&i| i as usize).collect();
        join(&v, &mut parent);
    }
    for (_, tet) in &split.ca.tets {
        let v: Vec<usize> = tet.iter().map(|id| index[id]).collect();
        join(&v, &mut parent);
    }
    let mut held: HashSet<usize> = HashSet::new();
    for ring in RADIAL_RINGS {
        if let Some(s) = t.node_sets.get(ring) {
            for &i in s {
                held.insert(find(&mut parent, i as usize));
            }
        }
    }
    let mut roots: HashSet<usize> = HashSet::new();
    #[allow(clippy::needless_range_loop)] // i is the node index into used and parent
    for i in 0..n {
        if used[i] {
            let r = find(&mut parent, i);
            if !held.contains(&r) {
                roots.insert(r);
            }
        }
    }
    roots.len()
}

/// Outcome of one ccx run.
#[derive(Debug, Clone)]
pub struct CcxRun {
    pub exit_code: Option<i32>,
    pub timed_out: bool,
    pub wall_time_s: f64,
    pub stdout: String,
}

/// Runs `ccx -i <job>` in `dir` (its own cwd: ccx 2.20 with SPOOLES appends to `spooles.out` in
/// the working directory), stdout and stderr to `<job>.log`, killed after the timeout.
pub fn run_ccx(dir: &Path, job: &str, p: &FeaCheckParams) -> Result<CcxRun, DeckError> {
    let log_path = dir.join(format!("{job}.log"));
    let log = std::fs::File::create(&log_path).map_err(|source| DeckError::Write {
        path: log_path.clone(),
        source,
    })?;
    let log2 = log.try_clone().map_err(|source| DeckError::Write {
        path: log_path.clone(),
        source,
    })?;
    let start = Instant::now();
    let mut child = Command::new(&p.ccx)
        .arg("-i")
        .arg(job)
        .current_dir(dir)
        .env("OMP_NUM_THREADS", p.threads.max(1).to_string())
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(log2)
        .spawn()
        .map_err(|source| DeckError::Spawn {
            program: p.ccx.clone(),
            source,
        })?;
    let limit = Duration::from_secs(p.timeout_s);
    let mut timed_out = false;
    let status = loop {
        match child.try_wait() {
            Ok(Some(s)) => break Some(s),
            Ok(None) if start.elapsed() > limit => {
                timed_out = true;
                let _ = child.kill();
                break child.wait().ok();
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            Err(source) => {
                return Err(DeckError::Spawn {
                    program: p.ccx.clone(),
                    source,
                });
            }
        }
    };
    let wall_time_s = start.elapsed().as_secs_f64();
    let stdout =
        String::from_utf8_lossy(&std::fs::read(&log_path).unwrap_or_default()).into_owned();
    Ok(CcxRun {
        exit_code: status.and_then(|s| s.code()),
        timed_out,
        wall_time_s,
        stdout,
    })
}

/// Last STEP TIME in a `.sta` file (6th column of the last data row).
pub fn last_step_time(sta: &str) -> Option<f64> {
    sta.lines()
        .filter_map(|l| {
            let t: Vec<&str> = l.split_whitespace().collect();
            (t.len() >= 7 && t[0].parse::<u32>().is_ok())
                .then(|| t[5].parse::<f64>().ok())
                .flatten()
        })
        .next_back()
}

/// Last nodal result block `name` of a `.frd` file: node id → values.
pub fn frd_last_block(frd: &str, name: &str) -> Option<HashMap<u64, Vec<f64>>> {
    let mut last: Option<HashMap<u64, Vec<f64>>> = None;
    let mut cur: Option<HashMap<u64, Vec<f64>>> = None;
    for line in frd.lines() {
        if let Some(rest) = line.strip_prefix(" -4") {
            cur = (rest.split_whitespace().next() == Some(name)).then(HashMap::new);
            continue;
        }
        let Some(map) = cur.as_mut() else { continue };
        if line.starts_with(" -3") {
            last = cur.take();
            continue;
        }
        if line.starts_with(" -1") && line.len() >= 13 {
            // Fixed format (1X, I2, I10, 6E12.5).
            let Ok(id) = line[3..13].trim().parse::<u64>() else {
                continue;
            };
            let vals: Vec<f64> = line.as_bytes()[13..]
                .chunks(12)
                .filter_map(|c| std::str::from_utf8(c).ok()?.trim().parse::<f64>().ok())
                .collect();
            map.insert(id, vals);
        }
    }
    last
}

fn von_mises(s: &[f64]) -> f64 {
    let (sx, sy, sz, sxy, syz, szx) = (s[0], s[1], s[2], s[3], s[4], s[5]);
    (0.5 * ((sx - sy).powi(2) + (sy - sz).powi(2) + (sz - sx).powi(2))
        + 3.0 * (sxy * sxy + syz * syz + szx * szx))
        .sqrt()
}

/// `fea_check` writes: the CalculiX deck it solves (also copied into the `ccx/` work folder).
pub const FEA_INP: &str = "fea.inp";
/// `fea_check` writes: its summary ([`FeaSummary`]), last.
pub const FEA_SUMMARY_JSON: &str = "summary.json";

/// The FEA-check stage: writes `fea.inp`, runs ccx in `out_dir/ccx/`, writes `summary.json`
/// (last, atomically). A run passes only when ccx exits 0, prints `Job finished` and no `*ERROR`,
/// prints neither `Card image cannot be interpreted` nor `parameter not recognized` (ccx skips
/// such cards and still exits 0), `fea.frd` ends with `9999` and the last `fea.sta` row reached
/// the step period. A run that fails any of these (or the floating-piece and displacement
/// checks) is [`DeckError::NotConverged`] with the reasons;
/// `summary.json` is written either way.
pub fn fea_check_stage(
    mesh: &Mesh,
    bundle: &Bundle,
    p: &FeaCheckParams,
    out_dir: &Path,
) -> Result<FeaSummary, DeckError> {
    let (text, split) = ccx_deck(mesh, bundle, p)?;
    let work = write_inputs(out_dir, &text)?;

    let mut reasons = Vec::new();
    let floating = floating_pieces(bundle, &split);
    if floating > 0 {
        reasons.push(format!(
            "{floating} mesh piece(s) not connected to the constrained heart (unstitched calcification?): the stiffness matrix is singular"
        ));
    }
    let run = run_ccx(&work, "fea", p)?;
    reasons.extend(ccx_problems(&run, p));
    let frd = std::fs::read_to_string(work.join("fea.frd")).unwrap_or_default();
    if !frd.trim_end().ends_with("9999") {
        reasons.push("fea.frd is incomplete (no closing 9999)".into());
    }
    let step_time =
        last_step_time(&std::fs::read_to_string(work.join("fea.sta")).unwrap_or_default());
    if step_time.is_none_or(|s| (s - STEP_PERIOD).abs() > 1e-6 * STEP_PERIOD) {
        reasons.push(format!("step time reached {step_time:?} of {STEP_PERIOD}"));
    }
    let disp = frd_last_block(&frd, "DISP");
    let norm = |v: &Vec<f64>| (v.iter().take(3).map(|x| x * x).sum::<f64>()).sqrt();
    let max_u = disp
        .as_ref()
        .map(|d| d.values().map(norm).fold(0.0, nan_max));
    let sets = node_sets(bundle, &split);
    let by_set: Vec<(String, f64)> = disp.as_ref().map_or_else(Vec::new, |d| {
        sets.iter()
            .map(|(name, ids)| {
                let m = ids.iter().filter_map(|id| d.get(id)).map(norm);
                (name.clone(), m.fold(0.0, nan_max))
            })
            .collect()
    });
    match max_u {
        None => reasons.push("no displacement results in fea.frd".into()),
        Some(u) => reasons.extend(displacement_verdict(u, &by_set, p)),
    }
    let max_vm = max_von_mises(&frd, &sets);
    let summary = FeaSummary {
        converged: reasons.is_empty(),
        reasons: reasons.clone(),
        n_nodes: bundle.mesh.nodes.len() + split.ca.nodes.len(),
        n_elements: bundle.mesh.elements.len() + split.ca.tets.len(),
        n_ca_elements: split.ca.tets.len(),
        floating_pieces: floating,
        exit_code: run.exit_code,
        timed_out: run.timed_out,
        wall_time_s: run.wall_time_s,
        max_displacement_mm: max_u,
        max_displacement_by_set_mm: by_set,
        max_von_mises_mpa: max_vm,
        step_time,
        step_period: STEP_PERIOD,
        params: p.clone(),
    };
    let path = out_dir.join(FEA_SUMMARY_JSON);
    let json = serde_json::to_vec_pretty(&summary).map_err(|source| DeckError::Json {
        path: path.clone(),
        source,
    })?;
    write_atomic(path, &json)?;
    if reasons.is_empty() {
        Ok(summary)
    } else {
        Err(DeckError::NotConverged {
            dir: out_dir.to_path_buf(),
            reasons,
        })
    }
}

/// Writes `path` atomically, as a [`DeckError::Write`] on failure.
fn write_atomic(path: PathBuf, bytes: &[u8]) -> Result<(), DeckError> {
    tavr_mesh::fsutil::atomic_write(&path, bytes)
        .map_err(|source| DeckError::Write { path, source })
}

/// Writes `fea.inp` into `out_dir` and into a fresh `out_dir/ccx/` work folder; returns the
/// work folder.
fn write_inputs(out_dir: &Path, text: &str) -> Result<PathBuf, DeckError> {
    write_atomic(out_dir.join(FEA_INP), text.as_bytes())?;
    let work = out_dir.join("ccx");
    if work.exists() {
        std::fs::remove_dir_all(&work).map_err(|source| DeckError::Write {
            path: work.clone(),
            source,
        })?;
    }
    std::fs::create_dir_all(&work).map_err(|source| DeckError::Write {
        path: work.clone(),
        source,
    })?;
    write_atomic(work.join(FEA_INP), text.as_bytes())?;
    Ok(work)
}

/// What the ccx run says is wrong: a timeout, a non-zero exit or a signal, `*ERROR` lines, no
/// `Job finished`, an ignored card.
fn ccx_problems(run: &CcxRun, p: &FeaCheckParams) -> Vec<String> {
    let mut reasons = Vec::new();
    if run.timed_out {
        reasons.push(format!("ccx timed out after {} s", p.timeout_s));
    }
    match run.exit_code {
        Some(0) => {}
        Some(c) => reasons.push(format!(
            "ccx exit code {c} (201: fatal *ERROR, 255: crash without *ERROR)"
        )),
        None => reasons.push("ccx was killed by a signal".into()),
    }
    let errors: Vec<&str> = run
        .stdout
        .lines()
        .filter(|l| l.contains("*ERROR"))
        .take(3)
        .collect();
    if !errors.is_empty() {
        reasons.push(format!(
            "ccx reported: {}",
            errors
                .iter()
                .map(|l| l.trim())
                .collect::<Vec<_>>()
                .join(" | ")
        ));
    }
    if !run.stdout.contains("Job finished") {
        reasons.push("no `Job finished` in the ccx output".into());
    }
    for pat in [
        "Card image cannot be interpreted",
        "parameter not recognized",
    ] {
        if run.stdout.contains(pat) {
            reasons.push(format!(
                "ccx ignored a card (`{pat}`): the deck is not what was meant"
            ));
        }
    }
    reasons
}

/// Node ids per element set: the template components, then the calcification (when it has
/// tets).
fn node_sets(bundle: &Bundle, split: &Split) -> Vec<(String, Vec<u64>)> {
    let t = &bundle.mesh;
    let ca_ids: HashSet<u64> = split
        .ca
        .tets
        .iter()
        .flat_map(|(_, n)| n.iter().copied())
        .collect();
    // Node ids per element set: template components, then the calcification.
    let mut sets: Vec<(String, Vec<u64>)> = t
        .components
        .iter()
        .enumerate()
        .map(|(ci, c)| {
            let ids = t.component_nodes(ci as u16);
            (
                c.name.clone(),
                ids.iter().map(|&i| t.node_ids[i as usize]).collect(),
            )
        })
        .collect();
    if !ca_ids.is_empty() {
        sets.push((CA_ELSET.to_string(), ca_ids.iter().copied().collect()));
    }
    sets
}

/// The largest von Mises stress of each node set in the last `STRESS` block of `fea.frd`
/// (none without one).
fn max_von_mises(frd: &str, sets: &[(String, Vec<u64>)]) -> Vec<(String, f64)> {
    let mut max_vm = Vec::new();
    if let Some(st) = frd_last_block(frd, "STRESS") {
        for (name, ids) in sets {
            let m = ids
                .iter()
                .filter_map(|id| st.get(id))
                .filter(|v| v.len() >= 6)
                .map(|v| von_mises(v))
                .fold(0.0, f64::max);
            max_vm.push((name.clone(), m));
        }
    }
    max_vm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sta_and_frd_parsing() {
        let sta = "SUMMARY OF JOB INFORMATION\n  STEP      INC     ATT  ITRS     TOT TIME     STEP TIME           INC TIME\n   1       1     1     1  0.1000000E+01  0.1000000E+01  0.1000000E+01\n";
        assert_eq!(last_step_time(sta), Some(1.0));
        assert_eq!(last_step_time("SUMMARY\n STEP INC\n"), None);
        let frd = "  100CL  101 1.000000000\n -4  DISP        4    1\n -5  D1          1    2    1    0\n -1         1 1.00000E-01-2.00000E-01 2.00000E-01 0.00000E+00\n -1        12 3.00000E+00 0.00000E+00 4.00000E+00 0.00000E+00\n -3\n 9999\n";
        let d = frd_last_block(frd, "DISP").expect("block");
        assert_eq!(d[&1][1], -0.2);
        assert_eq!(d[&12][2], 4.0);
        assert!(frd_last_block(frd, "STRESS").is_none());
        assert!((von_mises(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn leaflet_edges_may_swing_where_the_walls_may_not() {
        let p = FeaCheckParams::default();
        let sets = |aorta: f64, leaflet: f64| {
            vec![
                ("LV".to_string(), 1.2),
                ("AORTA".to_string(), aorta),
                ("LEAFLET1".to_string(), leaflet),
            ]
        };
        // The earlier run's phantom-011 (issue 25, item 8): leaflet tips at 21.7 mm, walls fine.
        assert!(displacement_verdict(21.7, &sets(6.6, 21.7), &p).is_empty());
        let v = displacement_verdict(25.0, &sets(25.0, 10.0), &p);
        assert!(v.len() == 1 && v[0].contains("aortic wall and LV"), "{v:?}");
        let v = displacement_verdict(3.0e4, &sets(6.0, 3.0e4), &p);
        assert!(v.len() == 1 && v[0].contains("in LEAFLET1"), "{v:?}");
        assert_eq!(
            displacement_verdict(f64::NAN, &sets(f64::NAN, 1.0), &p).len(),
            2
        );
        // A NaN stays NaN whatever follows it (f64::max alone would let 1.0 win).
        assert!(nan_max(nan_max(0.0, f64::NAN), 1.0).is_nan());
    }
}
