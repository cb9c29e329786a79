//! The `heart` stage: crop in, deformed template out (net → control points → velocity → scaling
//! and squaring → vertex warp → world mm, the inference order of the DeepCarve reference
//! implementation's 3D Slicer module, `SlicerDeepCardiac/RoiPred`).
//!
//! ```text
//! heart_stage(crop_dir, Option<CtSource>, &Bundle, &ModelFiles, &HeartParams, out_dir) -> Result<HeartSummary, InferError>
//!     reads  crop_dir/crop.json + crop.nii.gz (tavr_volume::Crop::read)
//!     writes out_dir/heart.vtu  (template connectivity, nodes in world RAS mm)
//!            out_dir/heart.json (HeartSummary), last; every file atomic
//! ```
//!
//! # Frames
//! Template nodes are RAS mm relative to the crop centre (tavr_template::bundle). A node `x` sits
//! at crop voxel `v = x / spacing + size/2` (array axis 0 ↔ R ↔ D, 1 ↔ A ↔ H, 2 ↔ S ↔ W), moves to
//! `v′ = v + d(v)` with `d` the network's displacement in voxels (`move_verts_with_field`), and
//! lands at world `corner + spacing · v′` where `corner = centre − size · spacing / 2` (the crop
//! affine).

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tavr_template::bundle::Bundle;
use tavr_volume::{Crop, CropGeometry};

use crate::InferError;
use crate::backend::BackendKind;
use crate::field::{self, SCALING_STEPS};
use crate::model::{HeartModel, ModelFiles};
use crate::net::NetConfig;
use crate::refine::{RefineParams, RefineRecord};
use crate::thickness::ComponentThickness;

/// Bump when the stage's outputs change for the same inputs (enters cache keys). 4: the
/// refinement's bright-neighbour rule (`refine::RefineParams::bright_factor`); 5: its LV
/// edges (`refine::RefineParams::lv_edges`), a blocked step damped rather than dropped, and
/// the LV fit's lower bar (`refine::ALIGN_LV_MIN_GAIN`); 6: the leaflets' valley passes
/// (`refine::RefineParams::leaflet_valleys`).
pub const HEART_STAGE_VERSION: u32 = 6;
/// `heart.json` format version.
pub const HEART_RECORD_FORMAT: u32 = 1;

/// Parameters of the `heart` stage. Every field has a default; hashed into cache keys.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HeartParams {
    /// Backend for the U-Net (default `flex`).
    pub backend: BackendKind,
    /// Scaling-and-squaring steps (reference: 10).
    pub scaling_steps: u32,
    /// Re-centring passes after the first (the loop the reference's Slicer module offers by hand:
    /// run → re-centre on the prediction's bounding-box centre → run again): each re-crops the CT
    /// around the previous prediction. Needs the CT (the pipeline passes it). Default 0 (keep the
    /// `crop` stage's crop): it helps a model trained on crops placed around the heart
    /// (`pipeline train --centre-jitter-mm`), but a model trained on the automatic locator's crops
    /// (the shipped one) has learnt the locator's bias and drifts by it on every pass.
    pub recentre_passes: u32,
    /// Stop re-centring once the suggested move is shorter than this (mm).
    pub recentre_tol_mm: f64,
    /// Image-driven refinement of the aortic wall after the net ([`crate::refine`]).
    pub refine: RefineParams,
    /// Set the leaflets back to the template's thickness after the warp and the refinement
    /// ([`crate::thickness`]; default on).
    pub keep_leaflet_thickness: bool,
}

impl Default for HeartParams {
    fn default() -> Self {
        HeartParams {
            backend: BackendKind::Flex,
            scaling_steps: SCALING_STEPS,
            recentre_passes: 0,
            recentre_tol_mm: 1.0,
            refine: RefineParams::default(),
            keep_leaflet_thickness: true,
        }
    }
}

/// The CT a heart stage may re-crop for its re-centring passes.
#[derive(Clone, Copy, Debug)]
pub struct CtSource<'a> {
    pub path: &'a Path,
    pub frame: Option<usize>,
    /// The DICOM series when `path` is a series directory (`tavr_volume::ReadOptions::series`).
    pub series: Option<&'a str>,
    /// The cardiac phase among the directory's series (`tavr_volume::ReadOptions::phase`).
    pub phase: Option<f64>,
}

/// One pass of the heart net.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PassRecord {
    /// Crop centre of this pass, world RAS mm.
    pub crop_centre: [f64; 3],
    /// Predicted bounding-box centre − crop centre, mm.
    pub shift_mm: f64,
}

/// Summary statistics of a set of values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub mean: f64,
    pub rms: f64,
    pub p95: f64,
    pub max: f64,
}

impl Stats {
    fn of(mut v: Vec<f64>) -> Stats {
        if v.is_empty() {
            return Stats {
                mean: 0.0,
                rms: 0.0,
                p95: 0.0,
                max: 0.0,
            };
        }
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let rms = (v.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
        v.sort_by(|a, b| a.total_cmp(b));
        let p95 = v[((v.len() - 1) as f64 * 0.95).round() as usize];
        Stats {
            mean,
            rms,
            p95,
            max: v[v.len() - 1],
        }
    }
}

/// Node displacement statistics, millimetres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DisplacementStats {
    /// |displacement| over all nodes.
    pub magnitude_mm: Stats,
    /// Mean displacement per world axis (R, A, S).
    pub mean_mm: [f64; 3],
    /// Largest |displacement| in the dense field (voxel grid), mm.
    pub field_max_mm: f64,
    /// Nodes outside the crop before / after the warp (the field is 0 outside).
    pub nodes_outside_before: usize,
    pub nodes_outside_after: usize,
}

/// Re-centring suggestion for the crop stage's second pass (see [`HeartParams`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Recentre {
    /// Axis-aligned bounding box of the predicted mesh, world RAS mm.
    pub bbox_min: [f64; 3],
    pub bbox_max: [f64; 3],
    /// Its centre: pass as `CropParams::centre` for the second pass.
    pub centre: [f64; 3],
    /// `centre − crop centre`, mm, and its length.
    pub shift_mm: [f64; 3],
    pub shift_norm_mm: f64,
}

/// Seconds per step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    pub read_s: f64,
    pub load_model_s: f64,
    pub net_s: f64,
    pub field_s: f64,
    pub warp_s: f64,
    /// Image-driven refinement ([`crate::refine`]) and the leaflets' thickness
    /// ([`crate::thickness`]).
    #[serde(default)]
    pub refine_s: f64,
    pub write_s: f64,
    pub total_s: f64,
}

/// Model provenance in `heart.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelRecord {
    pub digest: String,
    pub config: NetConfig,
    /// `burnpack`, `torch` or `seeded` (untrained).
    pub weights: String,
    pub backend: BackendKind,
}

/// Contents of `out_dir/heart.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeartSummary {
    pub record_format: u32,
    pub stage_version: u32,
    /// The crop of the pass whose mesh was written (the last).
    pub crop: CropGeometry,
    /// The `crop` stage's crop (the first pass); equal to `crop` without re-centring.
    #[serde(default)]
    pub first_crop: Option<CropGeometry>,
    /// Every pass, in order.
    #[serde(default)]
    pub passes: Vec<PassRecord>,
    /// BLAKE3 of the CT bytes read for re-centring (the orchestrator checks it against the plan).
    #[serde(default)]
    pub ct_blake3: Option<String>,
    pub template: TemplateRecord,
    pub model: ModelRecord,
    pub params: HeartParams,
    /// What the image-driven refinement did; absent when it is off or had no CT.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refine: Option<RefineRecord>,
    /// What setting the leaflets back to the template's thickness did, per leaflet; absent
    /// when off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thickness: Option<Vec<ComponentThickness>>,
    pub n_nodes: usize,
    pub n_elements: usize,
    pub displacement: DisplacementStats,
    pub recentre: Recentre,
    pub timings: Timings,
    pub outputs: Vec<PathBuf>,
    pub warnings: Vec<String>,
}

/// Template provenance in `heart.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TemplateRecord {
    pub name: String,
    pub digest: String,
}

/// File names written by [`heart_stage`].
pub const HEART_VTU: &str = "heart.vtu";
pub const HEART_JSON: &str = "heart.json";

/// The crop grid (edge in voxels, spacing in mm, and who asks for it) the heart stage accepts
/// for `model` with the template bundle `bundle`, after checking that the two fit together:
/// the net is 1-in, 3-out, and the model's grid spans the bundle's field of view. The model
/// decides its input grid (`input.json`, e.g. 64³ at 2.5 mm for a half-resolution model); the
/// template only needs the same field of view, since its frame is the crop centre. Reads
/// only the model's `input.json` (no weights); `pipeline validate` runs it before any stage.
pub fn expected_grid(
    model: &ModelFiles,
    bundle: &tavr_template::bundle::Manifest,
) -> Result<(usize, f64, &'static str), InferError> {
    expected_grid_with(model, model.input_spec()?.as_ref(), bundle)
}

/// [`expected_grid`] with the model's `input.json` already read (`spec`).
fn expected_grid_with(
    model: &ModelFiles,
    spec: Option<&crate::model::InputSpec>,
    bundle: &tavr_template::bundle::Manifest,
) -> Result<(usize, f64, &'static str), InferError> {
    if model.config.n_in != 1 || model.config.n_out != 3 {
        return Err(InferError::Mismatch {
            reason: format!(
                "heart stage needs a 1-in, 3-out net; config has {} in, {} out",
                model.config.n_in, model.config.n_out
            ),
        });
    }
    let bc = &bundle.crop;
    let (want_n, want_s, who) = match spec {
        Some(i) => (i.size, i.spacing_mm, "the model"),
        None => (bc.size, bc.spacing_mm, "the template bundle"),
    };
    if (want_n as f64 * want_s - bc.size as f64 * bc.spacing_mm).abs() > 1e-6 {
        return Err(InferError::Mismatch {
            reason: format!(
                "the model expects a {want_n}³ crop at {want_s} mm ({} mm across) but template bundle `{}` spans {} mm",
                want_n as f64 * want_s,
                bundle.name,
                bc.size as f64 * bc.spacing_mm
            ),
        });
    }
    Ok((want_n, want_s, who))
}

/// Checks a crop grid (`size`³ at `spacing_mm`) against [`expected_grid`]'s answer.
pub fn check_crop_grid(
    size: usize,
    spacing_mm: f64,
    (want_n, want_s, who): (usize, f64, &'static str),
) -> Result<(), InferError> {
    if size != want_n || (spacing_mm - want_s).abs() > 1e-9 {
        return Err(InferError::Mismatch {
            reason: format!(
                "crop is {size}³ at {spacing_mm} mm but {who} expects {want_n}³ at {want_s} mm \
                 (hint: set `stages: crop: {{size: {want_n}, spacing_mm: {want_s}}}` in the cohort file)"
            ),
        });
    }
    Ok(())
}

/// Runs the heart net on a crop and warps the bundle's template (module docs).
pub fn heart_stage(
    crop_dir: &Path,
    ct: Option<CtSource<'_>>,
    bundle: &Bundle,
    model: &ModelFiles,
    params: &HeartParams,
    out_dir: &Path,
) -> Result<HeartSummary, InferError> {
    let t_all = Instant::now();
    params
        .refine
        .validate()
        .map_err(|reason| InferError::Mismatch { reason })?;
    let crop = Crop::read(crop_dir).map_err(InferError::Crop)?;
    let read_s = t_all.elapsed().as_secs_f64();
    let g = crop.geometry;
    let mut warnings = check_inputs(&crop, bundle, model)?;

    let t = Instant::now();
    let digest = model.digest()?;
    let net = HeartModel::load(model, params.backend)?;
    let load_model_s = t.elapsed().as_secs_f64();

    // First pass on the crop stage's crop, then re-centring passes on fresh crops of the CT.
    let first = g;
    let mut vol: Option<tavr_volume::Volume> = None;
    let mut ct_blake3 = None;
    let Passes {
        w,
        geom,
        passes,
        net_s,
        field_s,
        warp_s,
    } = run_passes(&net, &crop, ct, bundle, params, &mut vol, &mut ct_blake3)?;
    warnings.extend(recentre_warning(&passes));
    let Warp {
        mut mesh,
        mags,
        mean,
        out_before,
        out_after,
        bmin,
        bmax,
        centre,
        shift,
        field_max_mm,
        elem_disp,
        ..
    } = w;
    if out_after > 0 {
        warnings.push(format!(
            "{out_after} nodes lie outside the crop after the warp (hint: re-centre)"
        ));
    }
    let g = geom;

    let t = Instant::now();
    let refine = refine_to_scan(
        &mut mesh,
        ct,
        &mut vol,
        &mut ct_blake3,
        params,
        &mut warnings,
    )?;
    let thickness = params
        .keep_leaflet_thickness
        .then(|| {
            crate::thickness::keep_template_thickness(
                &mut mesh,
                &bundle.mesh,
                params.refine.min_scaled_jacobian,
            )
        })
        .flatten();
    warnings.extend(thickness.iter().flatten().filter_map(thickness_warning));
    let refine_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    write_heart_vtu(out_dir, &mesh, &elem_disp)?;
    let mut summary = HeartSummary {
        record_format: HEART_RECORD_FORMAT,
        stage_version: HEART_STAGE_VERSION,
        crop: g,
        first_crop: Some(first),
        passes,
        ct_blake3,
        template: TemplateRecord {
            name: bundle.manifest.name.clone(),
            digest: bundle.digest.clone(),
        },
        model: ModelRecord {
            digest,
            config: model.config.clone(),
            weights: match model.weights {
                crate::model::Weights::Burnpack { .. } => "burnpack",
                crate::model::Weights::Torch { .. } => "torch",
                crate::model::Weights::Seeded { .. } => "seeded",
            }
            .into(),
            backend: params.backend,
        },
        params: params.clone(),
        refine,
        thickness,
        n_nodes: mesh.nodes.len(),
        n_elements: mesh.elements.len(),
        displacement: DisplacementStats {
            magnitude_mm: Stats::of(mags),
            mean_mm: mean,
            field_max_mm,
            nodes_outside_before: out_before,
            nodes_outside_after: out_after,
        },
        recentre: Recentre {
            bbox_min: bmin,
            bbox_max: bmax,
            centre,
            shift_mm: shift,
            shift_norm_mm: norm(&shift),
        },
        timings: Timings {
            read_s,
            load_model_s,
            net_s,
            field_s,
            warp_s,
            refine_s,
            write_s: 0.0,
            total_s: 0.0,
        },
        outputs: vec![PathBuf::from(HEART_VTU), PathBuf::from(HEART_JSON)],
        warnings,
    };
    summary.timings.write_s = t.elapsed().as_secs_f64();
    summary.timings.total_s = t_all.elapsed().as_secs_f64();
    write_heart_json(out_dir, &summary)?;
    Ok(summary)
}

/// Checks the crop against the model: its grid and whether it was intensity-normalised as the
/// model's training crops were; returns the warnings for a crop window other than the bundle's
/// and for seeded (untrained) weights.
fn check_inputs(
    crop: &Crop,
    bundle: &Bundle,
    model: &ModelFiles,
) -> Result<Vec<String>, InferError> {
    let g = crop.geometry;
    let mut warnings = Vec::new();
    // `input.json` read once for the grid and the normalisation check.
    let spec = model.input_spec()?;
    let (want_n, want_s, who) = expected_grid_with(model, spec.as_ref(), &bundle.manifest)?;
    check_crop_grid(g.size, g.spacing_mm, (want_n, want_s, who))?;
    let trained_normalised = spec.as_ref().is_some_and(|s| s.normalise.enabled);
    if trained_normalised != crop.normalisation.is_some() {
        return Err(InferError::Mismatch {
            reason: format!(
                "the model was trained on crops {} intensity normalisation but the crop was \
                 made {} it (crop stage `normalise.enabled`; the model's input.json sets it \
                 unless the cohort overrides it)",
                if trained_normalised {
                    "with"
                } else {
                    "without"
                },
                if crop.normalisation.is_some() {
                    "with"
                } else {
                    "without"
                },
            ),
        });
    }
    let [lo, hi] = bundle.manifest.hu_window;
    if (crop.window.min_hu as f64 - lo).abs() > 1e-3
        || (crop.window.max_hu as f64 - hi).abs() > 1e-3
    {
        warnings.push(format!(
            "crop window [{}, {}] HU differs from the bundle's [{lo}, {hi}] HU",
            crop.window.min_hu, crop.window.max_hu
        ));
    }
    if let crate::model::Weights::Seeded { seed } = model.weights {
        warnings.push(format!(
            "model weights are seeded random (seed {seed}), not trained"
        ));
    }
    Ok(warnings)
}

/// The warp of the last pass, its crop grid, every pass's record, and the net, field and warp
/// seconds summed over the passes.
struct Passes {
    w: Warp,
    geom: CropGeometry,
    passes: Vec<PassRecord>,
    net_s: f64,
    field_s: f64,
    warp_s: f64,
}

/// The first pass on the crop stage's crop, then up to `recentre_passes` re-centring passes on
/// fresh crops of the CT (read into `vol` on first use) while the warp still moves the mesh by
/// `recentre_tol_mm` or more.
fn run_passes(
    net: &HeartModel,
    crop: &Crop,
    ct: Option<CtSource<'_>>,
    bundle: &Bundle,
    params: &HeartParams,
    vol: &mut Option<tavr_volume::Volume>,
    ct_blake3: &mut Option<String>,
) -> Result<Passes, InferError> {
    let mut geom = crop.geometry;
    let mut w = warp(net, &crop.to_c_order(), &geom, bundle, params)?;
    let mut passes = vec![PassRecord {
        crop_centre: geom.centre,
        shift_mm: norm(&w.shift),
    }];
    let mut net_s = w.net_s;
    let mut field_s = w.field_s;
    let mut warp_s = w.warp_s;
    for _ in 0..params.recentre_passes {
        let Some(src) = ct else { break };
        if norm(&w.shift) < params.recentre_tol_mm {
            break;
        }
        if vol.is_none() {
            let v = read_ct(src)?;
            *ct_blake3 = v.info.digest.as_ref().map(|d| d.blake3.clone());
            *vol = Some(v);
        }
        let Some(v) = vol.as_ref() else { break };
        let c = tavr_volume::crop::recrop(v, crop, w.centre).map_err(|e| InferError::Recrop {
            path: src.path.to_path_buf(),
            reason: e.to_string(),
        })?;
        geom = c.geometry;
        w = warp(net, &c.to_c_order(), &geom, bundle, params)?;
        net_s += w.net_s;
        field_s += w.field_s;
        warp_s += w.warp_s;
        passes.push(PassRecord {
            crop_centre: geom.centre,
            shift_mm: norm(&w.shift),
        });
    }
    Ok(Passes {
        w,
        geom,
        passes,
        net_s,
        field_s,
        warp_s,
    })
}

/// A warning when the last re-centring pass still suggests a larger move than the first.
fn recentre_warning(passes: &[PassRecord]) -> Option<String> {
    if passes.len() > 1
        && passes
            .last()
            .is_some_and(|p| p.shift_mm > passes[0].shift_mm)
    {
        Some(format!(
            "re-centring did not converge: the last pass still suggests a {:.1} mm move (first: {:.1} mm)",
            passes[passes.len() - 1].shift_mm,
            passes[0].shift_mm
        ))
    } else {
        None
    }
}

/// Refines the mesh to the scan when `heart.refine` is on (the CT read into `vol` on first
/// use); a missing CT or a refinement that gives up is a warning.
fn refine_to_scan(
    mesh: &mut tavr_mesh::Mesh,
    ct: Option<CtSource<'_>>,
    vol: &mut Option<tavr_volume::Volume>,
    ct_blake3: &mut Option<String>,
    params: &HeartParams,
    warnings: &mut Vec<String>,
) -> Result<Option<RefineRecord>, InferError> {
    let mut refine = None;
    if params.refine.enabled {
        match ct {
            None => warnings.push("no CT given, so the mesh is not refined to the scan".into()),
            Some(src) => {
                if vol.is_none() {
                    let v = read_ct(src)?;
                    *ct_blake3 = v.info.digest.as_ref().map(|d| d.blake3.clone());
                    *vol = Some(v);
                }
                if let Some(v) = vol.as_ref() {
                    match crate::refine::refine(mesh, v, &params.refine) {
                        Ok(r) => {
                            warnings.extend(masked_warning(&r, params.refine.smooth_mm));
                            refine = Some(r);
                        }
                        Err(why) => warnings.push(format!("mesh not refined to the scan: {why:?}")),
                    }
                }
            }
        }
    }
    Ok(refine)
}

/// A warning when a refinement step had to be damped about elements it would have pushed under
/// the quality floor: there the mesh stays where the net put it, which the scan contradicts.
fn masked_warning(r: &RefineRecord, smooth_mm: f64) -> Option<String> {
    let most = |v: &[usize]| v.iter().copied().max().unwrap_or(0);
    let (wall, lv) = (most(&r.masked_elements), most(&r.lv_masked_elements));
    (wall + lv > 0).then(|| {
        format!(
            "the refinement could not move {wall} aortic-wall and {lv} LV elements (and less \
             than the scan asks within ~{:.0} mm of them) without pushing them under the quality \
             floor: there the mesh stays nearer where the net put it (heart.json \
             refine.masked_elements)",
            2.0 * smooth_mm
        )
    })
}

/// Writes `heart.vtu` (with each element's displacement) into `out_dir`, creating it.
fn write_heart_vtu(
    out_dir: &Path,
    mesh: &tavr_mesh::Mesh,
    elem_disp: &[f64],
) -> Result<(), InferError> {
    std::fs::create_dir_all(out_dir).map_err(|source| InferError::Io {
        path: out_dir.to_path_buf(),
        source,
    })?;
    let vtu = out_dir.join(HEART_VTU);
    tavr_mesh::vtu::write_vtu(mesh, &vtu, &[("displacement_mm", elem_disp)]).map_err(|e| {
        InferError::Mesh {
            path: vtu.clone(),
            reason: e.to_string(),
        }
    })?;
    Ok(())
}

/// Writes `heart.json` (atomically, with a final newline) into `out_dir`.
fn write_heart_json(out_dir: &Path, summary: &HeartSummary) -> Result<(), InferError> {
    let json_path = out_dir.join(HEART_JSON);
    let mut text = serde_json::to_vec_pretty(summary).map_err(|e| InferError::Mesh {
        path: json_path.clone(),
        reason: e.to_string(),
    })?;
    text.push(b'\n');
    tavr_mesh::fsutil::atomic_write(&json_path, &text).map_err(|source| InferError::Io {
        path: json_path.clone(),
        source,
    })?;
    Ok(())
}

/// Mean thickness change (0–1) of a leaflet before [`crate::thickness`] from which
/// `heart.json` says so: the `qc` stage's warning bound (`QcParams::warn_thickness_change`).
const THICKNESS_WARN_CHANGE: f64 = 0.15;

/// A warning for a leaflet the warp thickened or thinned markedly, or that could not be set
/// back everywhere.
fn thickness_warning(c: &ComponentThickness) -> Option<String> {
    let mut w = Vec::new();
    if c.change_before >= THICKNESS_WARN_CHANGE {
        w.push(format!(
            "{}: the warp changed its mean thickness by {:.0} % ({:.2} mm); set back to the \
             template's {:.2} mm",
            c.component,
            100.0 * c.change_before,
            c.mean_mm_before,
            c.template_mean_mm
        ));
    }
    if c.nodes_kept > 0 {
        w.push(format!(
            "{}: {} of {} top nodes kept where the warp put them (the template thickness \
             would push an element under the quality floor)",
            c.component,
            c.nodes_kept,
            c.nodes_kept + c.nodes_restored
        ));
    }
    (!w.is_empty()).then(|| w.join("; "))
}

/// Reads the CT a heart stage re-crops or refines against.
fn read_ct(src: CtSource<'_>) -> Result<tavr_volume::Volume, InferError> {
    let opts = tavr_volume::ReadOptions {
        digest: true,
        series: src.series.map(str::to_owned),
        phase: src.phase,
        ..tavr_volume::ReadOptions::frame(src.frame)
    };
    tavr_volume::read_volume(src.path, &opts).map_err(|e| InferError::Recrop {
        path: src.path.to_path_buf(),
        reason: e.to_string(),
    })
}

impl HeartSummary {
    /// Reads `dir/heart.json` back.
    pub fn read(dir: &Path) -> Result<HeartSummary, InferError> {
        let p = dir.join(HEART_JSON);
        let text = std::fs::read_to_string(&p).map_err(|source| InferError::Io {
            path: p.clone(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|e| InferError::Mesh {
            path: p,
            reason: e.to_string(),
        })
    }
}

/// One pass: the net on a crop and the template warped by its field (world RAS mm).
struct Warp {
    mesh: tavr_mesh::Mesh,
    mags: Vec<f64>,
    mean: [f64; 3],
    out_before: usize,
    out_after: usize,
    bmin: [f64; 3],
    bmax: [f64; 3],
    /// Bounding-box centre of the warped mesh and its offset from the crop centre.
    centre: [f64; 3],
    shift: [f64; 3],
    field_max_mm: f64,
    elem_disp: Vec<f64>,
    net_s: f64,
    field_s: f64,
    warp_s: f64,
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn warp(
    net: &HeartModel,
    input: &[f32],
    g: &CropGeometry,
    bundle: &Bundle,
    params: &HeartParams,
) -> Result<Warp, InferError> {
    let g = *g;
    let n = g.size;
    let pred = net.predict(input, n, params.scaling_steps)?;

    let t = Instant::now();
    let s = g.spacing_mm;
    let half = n as f64 / 2.0;
    let verts: Vec<[f64; 3]> = bundle
        .mesh
        .nodes
        .iter()
        .map(|x| [x[0] / s + half, x[1] / s + half, x[2] / s + half])
        .collect();
    let disp = field::displacement_at(&pred.field, n, &verts);
    let corner = g.corner();
    let outside = |v: &[f64; 3]| v.iter().any(|&c| c < 0.0 || c > (n - 1) as f64);
    let mut mesh = bundle.mesh.clone();
    let mut mags = Vec::with_capacity(verts.len());
    let mut mean = [0f64; 3];
    let (mut out_before, mut out_after) = (0, 0);
    for ((node, v), d) in mesh.nodes.iter_mut().zip(&verts).zip(&disp) {
        let moved = [v[0] + d[0], v[1] + d[1], v[2] + d[2]];
        out_before += usize::from(outside(v));
        out_after += usize::from(outside(&moved));
        for a in 0..3 {
            node[a] = corner[a] + s * moved[a];
            mean[a] += d[a] * s;
        }
        mags.push(s * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt());
    }
    let nn = verts.len().max(1) as f64;
    mean.iter_mut().for_each(|m| *m /= nn);
    // Per-element mean |displacement| for the .vtu.
    let elem_disp: Vec<f64> = mesh
        .elements
        .iter()
        .map(|e| {
            let ids = e.nodes();
            ids.iter().map(|&i| mags[i as usize]).sum::<f64>() / ids.len().max(1) as f64
        })
        .collect();
    let n3 = n * n * n;
    let half_n = (n as f64 - 1.0) / 2.0;
    let field_max_mm = (0..n3)
        .map(|i| {
            let (a, b, c) = (
                pred.field[i] as f64,
                pred.field[n3 + i] as f64,
                pred.field[2 * n3 + i] as f64,
            );
            (a * a + b * b + c * c).sqrt() * half_n * s
        })
        .fold(0.0, f64::max);
    // The template is never empty (bundle validation).
    let (bmin, bmax) = tavr_mesh::bbox(&mesh.nodes).unwrap_or(([0.0; 3], [0.0; 3]));
    let centre = [0, 1, 2].map(|a| 0.5 * (bmin[a] + bmax[a]));
    let shift = [0, 1, 2].map(|a| centre[a] - g.centre[a]);
    let warp_s = t.elapsed().as_secs_f64();
    Ok(Warp {
        mesh,
        mags,
        mean,
        out_before,
        out_after,
        bmin,
        bmax,
        centre,
        shift,
        field_max_mm,
        elem_disp,
        net_s: pred.net_s,
        field_s: pred.field_s,
        warp_s,
    })
}
