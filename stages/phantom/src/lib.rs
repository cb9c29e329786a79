//! Synthetic cardiac CTA cohorts with ground truth: the project's demo, test and training data
//! (no labelled cardiac CT can be downloaded here).
//!
//! A study is made in three steps:
//! 1. **Anatomy** ([`sample_patient`]): the procedural template rebuilt with random dimensions
//!    (annulus Ø 19–29 mm, sinus and STJ ratios, leaflet opening, wall thicknesses, LV bend) and
//!    a random pose (aortic tilt and roll), then moved by a random smooth diffeomorphism
//!    ([`field::RbfField`], Lipschitz constant < 0.5, hence invertible). The grid is the template's,
//!    so the truth mesh has the template's connectivity. Draws with an inverted element are
//!    rejected and redrawn.
//! 2. **Image** ([`render`]): analytic, partial-volume rendering of blood pool, myocardium and
//!    aortic wall from the same formulas the mesh was built from (mapped back through the
//!    inverse field), leaflets rasterised with supersampling, calcium nodules on the aortic face
//!    of the leaflets and at the hinges (calcium = nodule outside the truth mesh), distractors
//!    around the heart ([`scene`]: body, fat, chest wall, lungs, spine, ribs, sternum, right
//!    heart, left atrium, pulmonary artery, descending aorta), Gaussian PSF blur and noise.
//! 3. **Acquisition**: random spacing, field of view, heart position and orientation (RAS, LPS or
//!    oblique affines), written as int16 NIfTI with sform and qform, or as a DICOM CT series
//!    of the same voxels ([`CtFormat::Dicom`], [`dicom`]).
//!
//! **Beating** ([`beat`], `--format dicom --phases N`): phase 0 is the study above; every
//! other phase rebuilds the mesh with the aortic root dilated or contracted and the leaflets
//! opened or closed as over the R-R interval, and renders it again with the same scene and
//! noise, so each phase has its own truth with the template's connectivity.
//!
//! **Appearance** ([`Appearance`], `pipeline phantom --appearance`): `default` is the above,
//! unchanged for a seed (the shipped model's data; pinned by a digest test); `realistic`
//! (arterial-phase cardiac CTA from published values: contrast levels, right heart with inflow
//! streaks, surrounding chambers and vessels, coronaries, papillary muscles, epicardial fat,
//! blooming, CT noise-power spectrum) and `randomised` (SynthSeg-style random intensities,
//! blur, noise, bias field and resolution) keep the same anatomy and are described in
//! [`appearance`]; their parameters are recorded in `truth/anatomy.json` (`appearance`).
//!
//! Everything is deterministic for a seed: each study has its own ChaCha stream, and parallel
//! loops draw no random numbers except through per-slice streams.
//!
//! # Frames
//! Truth meshes and landmarks are in world RAS millimetres, as every stage output is.

pub mod appearance;
pub mod beat;
pub mod dicom;
pub mod field;
pub mod labels;
pub mod preview;
pub mod render;
pub mod scene;

use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tavr_mesh::Mesh;
use tavr_template::{Anatomy, Grid, Pose, Resolution, procedural};
use tavr_volume::affine::Affine;

pub use crate::appearance::Appearance;
use crate::field::RbfField;

/// Seed offset of the appearance stream (`b"LOOK"`).
const APPEARANCE_STREAM: u64 = 0x4c4f_4f4b;

/// Errors of the phantom generator.
#[derive(Debug, thiserror::Error)]
pub enum PhantomError {
    #[error("failed to write `{path}`")]
    Write {
        path: PathBuf,
        #[source]
        err: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("study {index}: no valid anatomy after {tries} draws (inverted elements)")]
    NoValidAnatomy { index: usize, tries: usize },
    #[error("invalid options: {0}")]
    Options(String),
}

/// Volume size class.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Size {
    /// ≤ 200³ voxels, for CI and the demo.
    Small,
    /// Clinical sizes (512 × 512 × ~250).
    Full,
}

impl std::str::FromStr for Size {
    type Err = String;
    fn from_str(s: &str) -> Result<Size, String> {
        match s {
            "small" => Ok(Size::Small),
            "full" => Ok(Size::Full),
            other => Err(format!(
                "unknown size `{other}` (expected `small` or `full`)"
            )),
        }
    }
}

/// How a study's CT is written (`pipeline phantom --format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CtFormat {
    /// `<study>/ct.nii.gz`: int16 NIfTI-1 with sform and qform.
    #[default]
    Nifti,
    /// `<study>/dicom/`: a DICOM CT series, one file per slice ([`dicom`]).
    Dicom,
}

impl CtFormat {
    /// The study's `ct:` path relative to its study directory.
    pub fn ct_path(self) -> &'static str {
        match self {
            CtFormat::Nifti => "ct.nii.gz",
            CtFormat::Dicom => dicom::DICOM_DIR,
        }
    }
}

impl std::str::FromStr for CtFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<CtFormat, String> {
        match s {
            "nifti" => Ok(CtFormat::Nifti),
            "dicom" => Ok(CtFormat::Dicom),
            other => Err(format!(
                "unknown format `{other}` (expected `nifti` or `dicom`)"
            )),
        }
    }
}

/// Generator options.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PhantomParams {
    pub seed: u64,
    pub size: Size,
    /// Template resolution of the truth mesh.
    pub resolution: Resolution,
}

/// How the scanner axes were written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Orientation {
    Ras,
    Lps,
    ObliqueLps,
}

/// Random per-study parameters, recorded in `truth/anatomy.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudyParams {
    pub anatomy: Anatomy,
    pub pose: Pose,
    /// World position of the template-frame origin (heart bounding-box centre).
    pub heart_centre: [f64; 3],
    pub field: RbfField,
    pub hu: render::Intensities,
    pub scene: scene::Scene,
    pub nodules: Vec<render::Nodule>,
    pub dims: [usize; 3],
    pub spacing: [f64; 3],
    pub orientation: Orientation,
    pub affine: Affine,
    pub psf_sigma_mm: f64,
    pub noise_sigma_hu: f64,
    /// The appearance of a `realistic` or `randomised` study; absent in the default mode
    /// (whose files stay byte-identical).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub appearance: Option<appearance::AppearanceParams>,
}

/// A generated patient mesh with its landmarks.
#[derive(Debug, Clone)]
pub struct Patient {
    /// World RAS mm, template connectivity.
    pub mesh: Mesh,
    pub landmarks: tavr_template::Landmarks,
    /// Local build frame → template frame.
    pub placement: procedural::Placement,
}

/// One generated study.
#[derive(Debug, Clone)]
pub struct Study {
    pub id: String,
    pub params: StudyParams,
    pub patient: Patient,
    /// CT in HU, int16, i fastest.
    pub ct: Vec<i16>,
    /// Calcification mask (1 = calcium), same grid.
    pub ca_mask: Vec<i16>,
    /// The seed of the image's noise (and of a non-default appearance's acquisition), kept so
    /// the phases of a beating phantom ([`beat`]) are rendered with the same noise.
    pub render_seed: u64,
}

fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

fn rotate_about(v: [f64; 3], axis: [f64; 3], angle: f64) -> [f64; 3] {
    // Rodrigues' formula.
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    let k = [axis[0] / n, axis[1] / n, axis[2] / n];
    let (s, c) = angle.sin_cos();
    let kv = [
        k[1] * v[2] - k[2] * v[1],
        k[2] * v[0] - k[0] * v[2],
        k[0] * v[1] - k[1] * v[0],
    ];
    let kd = k[0] * v[0] + k[1] * v[1] + k[2] * v[2];
    [0, 1, 2].map(|i| v[i] * c + kv[i] * s + k[i] * kd * (1.0 - c))
}

/// Samples random anatomy (annulus Ø 19–29 mm and the rest scaled with it, with independent
/// variation of ratios, leaflet opening and wall thicknesses) and pose.
pub fn sample_anatomy(rng: &mut ChaCha8Rng) -> (Anatomy, Pose) {
    let d = Anatomy::default();
    let r_annulus = uniform(rng, 9.5, 14.5);
    let s = r_annulus / d.r_annulus;
    let r_stj = r_annulus * uniform(rng, 1.05, 1.30);
    let z_stj = d.z_stj * s * uniform(rng, 0.9, 1.1);
    let anatomy = Anatomy {
        r_annulus,
        sinus_bulge: r_annulus * uniform(rng, 0.28, 0.46),
        r_stj,
        r_ascending: r_stj * uniform(rng, 0.98, 1.15),
        z_stj,
        z_commissure: z_stj - 2.0 * s,
        post_height: d.post_height * s,
        ascending_length: d.ascending_length * uniform(rng, 0.9, 1.1),
        lvot_length: d.lvot_length * s,
        aortic_wall: uniform(rng, 1.5, 2.1),
        leaflet: uniform(rng, 0.6, 1.0),
        // From nearly closed to open.
        closure: uniform(rng, 0.1, 0.85),
        free_edge_dip: uniform(rng, 2.0, 5.0) * s,
        belly_sag: uniform(rng, 1.5, 4.0) * s,
        lv_wall: uniform(rng, 8.0, 14.0),
        lv_cavity_radius: uniform(rng, 20.0, 28.0),
        lv_depth: d.lv_depth * uniform(rng, 0.9, 1.1),
        lv_bend_deg: uniform(rng, 10.0, 40.0),
    };
    let p = Pose::default();
    // Tilt the aortic axis by up to 15° about a random horizontal-ish axis, then roll the
    // LV direction (and with it the commissures) about the new axis by up to ±25°.
    let tilt_axis = [
        uniform(rng, -1.0, 1.0),
        uniform(rng, -1.0, 1.0),
        uniform(rng, -0.3, 0.3),
    ];
    let tilt = uniform(rng, 0.0, 15f64.to_radians());
    let axis = rotate_about(p.aortic_axis, tilt_axis, tilt);
    let lv = rotate_about(p.lv_direction, tilt_axis, tilt);
    let lv = rotate_about(lv, axis, uniform(rng, -25f64, 25f64).to_radians());
    (
        anatomy,
        Pose {
            aortic_axis: axis,
            lv_direction: lv,
        },
    )
}

/// Builds the patient mesh for sampled anatomy, pose and field, placed at `centre`.
pub fn build_patient(
    anatomy: &Anatomy,
    pose: &Pose,
    field: &RbfField,
    centre: [f64; 3],
    res: Resolution,
) -> Patient {
    let t = procedural::build_with(anatomy, Grid::for_resolution(res), pose, res);
    let mut mesh = t.mesh;
    mesh.map_nodes(|p| {
        let q = field.apply(p);
        [q[0] + centre[0], q[1] + centre[1], q[2] + centre[2]]
    });
    Patient {
        mesh,
        landmarks: t.landmarks,
        placement: t.placement,
    }
}

/// Samples a patient whose mesh has no inverted element.
pub fn sample_patient(
    rng: &mut ChaCha8Rng,
    index: usize,
    res: Resolution,
    centre: [f64; 3],
) -> Result<(Anatomy, Pose, RbfField, Patient), PhantomError> {
    const TRIES: usize = 20;
    for _ in 0..TRIES {
        let (anatomy, pose) = sample_anatomy(rng);
        let field = RbfField::sample(rng);
        let patient = build_patient(&anatomy, &pose, &field, centre, res);
        let q = tavr_mesh::quality::summary(&patient.mesh);
        if q.n_nonpositive() == 0 && q.min_volume() > 0.0 {
            return Ok((anatomy, pose, field, patient));
        }
    }
    Err(PhantomError::NoValidAnatomy {
        index,
        tries: TRIES,
    })
}

/// Study id of the `index`-th study.
pub fn study_id(index: usize) -> String {
    format!("phantom-{index:03}")
}

/// Generates study `index` of a cohort (default appearance).
pub fn generate_study(index: usize, params: &PhantomParams) -> Result<Study, PhantomError> {
    generate_study_with(index, params, Appearance::Default)
}

/// Generates study `index` of a cohort in the given appearance. The anatomy (truth mesh,
/// landmarks, calcium nodules, pose, acquisition grid) is the default mode's for the same seed
/// and index; a non-default appearance is drawn from a second stream of the seed.
pub fn generate_study_with(
    index: usize,
    params: &PhantomParams,
    look: Appearance,
) -> Result<Study, PhantomError> {
    // One independent stream per study, so studies can be made in any order or in parallel.
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    rng.set_stream(index as u64 + 1);

    let (dims, spacing) = match params.size {
        Size::Small => {
            let inplane = uniform(&mut rng, 0.68, 0.75);
            let slice = uniform(&mut rng, 0.8, 1.0);
            let n = 200;
            let nz = (uniform(&mut rng, 150.0, 200.0) as usize).min(200);
            ([n, n, nz], [inplane, inplane, slice])
        }
        Size::Full => {
            let inplane = uniform(&mut rng, 0.3, 0.5);
            let slice = uniform(&mut rng, 0.45, 1.0);
            let nz = ((uniform(&mut rng, 120.0, 180.0) / slice) as usize).clamp(150, 400);
            ([512, 512, nz], [inplane, inplane, slice])
        }
    };
    let scene = scene::Scene::sample(&mut rng);
    // The heart sits left-anterior in the chest; the scan is centred near it but not on it.
    let heart_centre = [
        scene.body_centre[0] - 25.0 + uniform(&mut rng, -8.0, 8.0),
        scene.body_centre[1] + 20.0 + uniform(&mut rng, -8.0, 8.0),
        scene.body_centre[2] + uniform(&mut rng, -10.0, 10.0),
    ];
    let (anatomy, pose, field, patient) =
        sample_patient(&mut rng, index, params.resolution, heart_centre)?;
    let fov_centre = [0, 1, 2].map(|a| heart_centre[a] + uniform(&mut rng, -12.0, 12.0));
    let orientation = match rng.random_range(0..3) {
        0 => Orientation::Ras,
        1 => Orientation::Lps,
        _ => Orientation::ObliqueLps,
    };
    let affine = acquisition_affine(&mut rng, orientation, dims, spacing, fov_centre);
    let hu = render::Intensities::sample(&mut rng);
    let nodules = render::sample_nodules(&mut rng, &patient);
    // Scanner PSF: FWHM ≈ 0.6–1.0 mm for current CT (σ = FWHM / 2.355).
    let psf_sigma_mm = uniform(&mut rng, 0.25, 0.45);
    let noise_sigma_hu = uniform(&mut rng, 15.0, 40.0);
    let noise_seed: u64 = rng.random();
    let sp = StudyParams {
        anatomy,
        pose,
        heart_centre,
        field,
        hu,
        scene,
        nodules,
        dims,
        spacing,
        orientation,
        affine,
        psf_sigma_mm,
        noise_sigma_hu,
        appearance: None,
    };
    let (ct, ca_mask) = if look == Appearance::Default {
        render::render(&sp, &patient, noise_seed)
    } else {
        let mut sp = sp;
        // The appearance's own stream: the default draws above are left as they are.
        let mut arng = ChaCha8Rng::seed_from_u64(params.seed ^ APPEARANCE_STREAM);
        arng.set_stream(index as u64 + 1);
        let ap = appearance::sample(look, &mut arng, &mut sp, &patient);
        let render_seed = arng.random();
        let out = appearance::render(&sp, &ap, &patient, render_seed);
        sp.appearance = Some(ap);
        return Ok(Study {
            id: study_id(index),
            params: sp,
            patient,
            ct: out.0,
            ca_mask: out.1,
            render_seed,
        });
    };
    Ok(Study {
        id: study_id(index),
        params: sp,
        patient,
        ct,
        ca_mask,
        render_seed: noise_seed,
    })
}

/// Voxel → world affine of the acquisition: RAS or LPS axes (optionally rotated by up to 10°
/// about a random axis), with the volume centre at `fov_centre`.
fn acquisition_affine(
    rng: &mut ChaCha8Rng,
    o: Orientation,
    dims: [usize; 3],
    spacing: [f64; 3],
    fov_centre: [f64; 3],
) -> Affine {
    let flip = match o {
        Orientation::Ras => [1.0, 1.0, 1.0],
        Orientation::Lps | Orientation::ObliqueLps => [-1.0, -1.0, 1.0],
    };
    let mut cols = [0, 1, 2].map(|a| {
        let mut c = [0.0; 3];
        c[a] = flip[a] * spacing[a];
        c
    });
    if o == Orientation::ObliqueLps {
        let axis = [
            uniform(rng, -1.0, 1.0),
            uniform(rng, -1.0, 1.0),
            uniform(rng, -1.0, 1.0),
        ];
        let angle = uniform(rng, 3.0, 10.0).to_radians();
        cols = cols.map(|c| rotate_about(c, axis, angle));
    }
    let lin = [0, 1, 2].map(|r| [cols[0][r], cols[1][r], cols[2][r]]);
    let half = dims.map(|d| (d as f64 - 1.0) / 2.0);
    let t = [0, 1, 2].map(|r| fov_centre[r] - (0..3).map(|c| lin[r][c] * half[c]).sum::<f64>());
    Affine::from_linear(lin, t)
}

/// Landmarks file content.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LandmarksFile {
    /// World RAS mm.
    pub commissures: [[f64; 3]; 3],
    pub hinges: [[f64; 3]; 3],
    pub tips: [[f64; 3]; 3],
    /// The same points as node ids of the truth mesh (= template node ids).
    pub commissure_ids: [u64; 3],
    pub hinge_ids: [u64; 3],
    pub tip_ids: [u64; 3],
    /// Annulus diameter of the generating anatomy (mm, before the smooth field).
    pub annulus_diameter_mm: f64,
}

fn werr(path: &Path) -> impl FnOnce(Box<dyn std::error::Error + Send + Sync>) -> PhantomError + '_ {
    move |err| PhantomError::Write {
        path: path.to_path_buf(),
        err,
    }
}

/// The landmarks of a study's truth mesh (`truth/landmarks.json`).
pub fn landmarks_file(s: &Study) -> LandmarksFile {
    let m = &s.patient.mesh;
    let lm = &s.patient.landmarks;
    let pos = |ids: [u32; 3]| ids.map(|i| m.nodes[i as usize]);
    let nid = |ids: [u32; 3]| ids.map(|i| m.node_ids[i as usize]);
    LandmarksFile {
        commissures: pos(lm.commissures),
        hinges: pos(lm.hinges),
        tips: pos(lm.tips),
        commissure_ids: nid(lm.commissures),
        hinge_ids: nid(lm.hinges),
        tip_ids: nid(lm.tips),
        annulus_diameter_mm: 2.0 * s.params.anatomy.r_annulus,
    }
}

/// Writes one study: `dir/ct.nii.gz`, `dir/preview.png` and `dir/truth/{mesh.vtu, landmarks.json,
/// ca_mask.nii.gz, anatomy.json}`.
pub fn write_study(dir: &Path, s: &Study) -> Result<(), PhantomError> {
    write_study_as(dir, s, None)
}

/// [`write_study`], with the CT written as DICOM series into `dir/dicom/` instead of
/// `dir/ct.nii.gz` when `dicom` gives the series' tags ([`dicom::series_tags`]); the truth
/// files and the preview are the same either way.
pub fn write_study_as(
    dir: &Path,
    s: &Study,
    dicom: Option<&[tavr_volume::dicom::write::SeriesTags]>,
) -> Result<(), PhantomError> {
    let truth = dir.join("truth");
    std::fs::create_dir_all(&truth).map_err(|e| werr(&truth)(Box::new(e)))?;
    let p = &s.params;
    match dicom {
        None => {
            let ct = dir.join("ct.nii.gz");
            tavr_volume::write_nifti_i16(&ct, p.dims, &s.ct, &p.affine)
                .map_err(|e| werr(&ct)(Box::new(e)))?;
        }
        Some(tags) => dicom::write_ct_dicom(dir, s, tags)?,
    }
    let mask = truth.join("ca_mask.nii.gz");
    tavr_volume::write_nifti_i16(&mask, p.dims, &s.ca_mask, &p.affine)
        .map_err(|e| werr(&mask)(Box::new(e)))?;
    let vtu = truth.join("mesh.vtu");
    tavr_mesh::vtu::write_vtu(&s.patient.mesh, &vtu, &[]).map_err(|e| werr(&vtu)(Box::new(e)))?;
    let lpath = truth.join("landmarks.json");
    tavr_volume::write::write_json_atomic(&lpath, &landmarks_file(s))
        .map_err(|e| werr(&lpath)(Box::new(e)))?;
    let ppath = dir.join("preview.png");
    preview::write_preview(&ppath, s).map_err(werr(&ppath))?;
    let apath = truth.join("anatomy.json");
    tavr_volume::write::write_json_atomic(&apath, p).map_err(|e| werr(&apath)(Box::new(e)))?;
    Ok(())
}

/// Generates a cohort of `count` studies into `out` and writes `out/cohort.yaml` listing them.
/// `progress` is called after each study with its id.
pub fn generate_cohort(
    out: &Path,
    count: usize,
    params: &PhantomParams,
    template: Option<&Path>,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<Vec<String>, PhantomError> {
    generate_cohort_with(out, count, params, Appearance::Default, template, progress)
}

/// [`generate_cohort`] in the given appearance.
pub fn generate_cohort_with(
    out: &Path,
    count: usize,
    params: &PhantomParams,
    look: Appearance,
    template: Option<&Path>,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<Vec<String>, PhantomError> {
    let opts = CohortOptions {
        look,
        template,
        ..CohortOptions::default()
    };
    generate_cohort_opts(out, count, params, &opts, progress)
}

/// What [`generate_cohort_opts`] writes, beyond the studies themselves.
#[derive(Debug, Clone, Copy, Default)]
pub struct CohortOptions<'a> {
    /// Appearance of the images.
    pub look: Appearance,
    /// Template bundle to name in `cohort.yaml`.
    pub template: Option<&'a Path>,
    /// Also each study's `truth/labels.nii.gz` ([`labels::write_labels`]) and
    /// `out/cohort-labels.yaml`, whose truths are those label maps.
    pub labels: bool,
    /// How each study's CT is written; the cohort files' `ct:` name it.
    pub format: CtFormat,
    /// DICOM only: series per study, one per cardiac phase ([`dicom::series_tags`]), and the
    /// cohort files' `phase:` ([`dicom::cohort_phase`]); 0 or 1: one series without a phase.
    pub phases: usize,
}

/// [`generate_cohort_with`] with the options of `pipeline phantom` ([`CohortOptions`]).
pub fn generate_cohort_opts(
    out: &Path,
    count: usize,
    params: &PhantomParams,
    opts: &CohortOptions<'_>,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<Vec<String>, PhantomError> {
    if opts.phases > 1 && opts.format != CtFormat::Dicom {
        return Err(PhantomError::Options(format!(
            "{} phases need the DICOM format (a NIfTI file holds one volume)",
            opts.phases
        )));
    }
    if opts.phases > 1 && opts.labels {
        return Err(PhantomError::Options(format!(
            "label maps are written for one phase, not for {} (leave out --labels or --phases)",
            opts.phases
        )));
    }
    std::fs::create_dir_all(out).map_err(|e| werr(out)(Box::new(e)))?;
    let mut ids = Vec::with_capacity(count);
    for index in 0..count {
        // Studies one after another: each render already uses every core.
        let s = generate_study_with(index, params, opts.look)?;
        let tags = (opts.format == CtFormat::Dicom)
            .then(|| dicom::series_tags(params, opts.look, index, &s, opts.phases));
        match tags.as_deref() {
            // A beating study: phase 0 as a single study is written, then the other phases.
            Some(tags) if tags.len() > 1 => {
                let dir = out.join(&s.id);
                write_study_as(&dir, &s, Some(&tags[..1]))?;
                beat::write_phases(&dir, &s, params, tags)?;
            }
            tags => write_study_as(&out.join(&s.id), &s, tags)?,
        }
        if opts.labels {
            labels::write_labels(&out.join(&s.id), &s)?;
        }
        progress(&s.id);
        ids.push(s.id);
    }
    let write = |name: &str, yaml: String| {
        let path = out.join(name);
        tavr_volume::write::write_atomic(&path, &mut |w| w.write_all(yaml.as_bytes()))
            .map_err(|e| werr(&path)(Box::new(e)))
    };
    write("cohort.yaml", cohort_yaml(&ids, opts))?;
    if opts.labels {
        write("cohort-labels.yaml", labels::labels_cohort_yaml(&ids, opts))?;
    }
    Ok(ids)
}

/// The cohort file listing the generated studies (paths relative to the cohort file; `ct:` is
/// each study's `ct.nii.gz` or `dicom/` folder, as `opts.format` says, with a `phase:` when
/// the folder holds several phases), with the template bundle to use if `opts` names one.
pub fn cohort_yaml(ids: &[String], opts: &CohortOptions<'_>) -> String {
    let template = opts.template;
    let mut s = String::from(
        "# Synthetic cohort written by `pipeline phantom`; ground truth is in <study>/truth/.\n\
         # Schema: pipeline/COHORT.md.\n\
         cohort: phantom\n\
         work_dir: work\n",
    );
    if let Some(t) = template {
        // JSON string syntax is valid YAML and quotes any path safely.
        s.push_str(&format!(
            "template: {}\n",
            serde_json::Value::String(t.display().to_string())
        ));
    }
    s.push_str("studies:\n");
    for id in ids {
        s.push_str(&format!(
            "  - id: {id}\n    ct: {id}/{}\n",
            opts.format.ct_path()
        ));
        if opts.format == CtFormat::Dicom
            && let Some(p) = dicom::cohort_phase(opts.phases)
        {
            s.push_str(&format!("    phase: {p}\n"));
        }
        match dicom::cohort_phase(opts.phases).filter(|_| opts.format == CtFormat::Dicom) {
            // A beating phantom: the truth of the phase the study reads.
            Some(p) => s.push_str(&format!(
                "    truth: {id}/{}/mesh.vtu\n",
                beat::phase_truth_dir(p)
            )),
            None => s.push_str(&format!("    truth: {id}/truth/mesh.vtu\n")),
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(seed: u64) -> PhantomParams {
        PhantomParams {
            seed,
            size: Size::Small,
            resolution: Resolution::Coarse,
        }
    }

    /// Mean CT value at the given world points (nearest voxel).
    fn mean_at(s: &Study, pts: &[[f64; 3]]) -> f64 {
        let inv = s.params.affine.inverse().expect("invertible");
        let d = s.params.dims;
        let mut sum = 0.0;
        let mut n = 0;
        for p in pts {
            let v = inv.apply(*p).map(|c| c.round());
            if (0..3).all(|a| v[a] >= 0.0 && v[a] < d[a] as f64) {
                let idx = v[0] as usize + d[0] * (v[1] as usize + d[1] * v[2] as usize);
                sum += s.ct[idx] as f64;
                n += 1;
            }
        }
        sum / n.max(1) as f64
    }

    #[test]
    fn truth_mesh_lands_on_rendered_anatomy() {
        for seed in [1, 2] {
            let s = generate_study(0, &params(seed)).expect("study");
            let m = &s.patient.mesh;
            let centroids = |name: &str| -> Vec<[f64; 3]> {
                let c = m.component_index(name).expect("component");
                m.component_elements(c)
                    .map(|e| {
                        let el = &m.elements[e as usize];
                        let n = el.nodes().len() as f64;
                        el.nodes().iter().fold([0.0; 3], |a, &i| {
                            let p = m.nodes[i as usize];
                            [a[0] + p[0] / n, a[1] + p[1] / n, a[2] + p[2] / n]
                        })
                    })
                    .collect()
            };
            let leaflets: Vec<[f64; 3]> = ["LEAFLET1", "LEAFLET2", "LEAFLET3"]
                .iter()
                .flat_map(|n| centroids(n))
                .collect();
            let myo = centroids("LV");
            // Lumen: points on the aortic axis between the annulus and the top of the mesh.
            let lm = &s.patient.landmarks;
            let h: Vec<[f64; 3]> = lm.hinges.iter().map(|&i| m.nodes[i as usize]).collect();
            let c = [0, 1, 2].map(|a| (h[0][a] + h[1][a] + h[2][a]) / 3.0);
            let axis = s.params.pose.aortic_axis;
            let an = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
            let lumen: Vec<[f64; 3]> = (0..20)
                .map(|t| [0, 1, 2].map(|a| c[a] + (25.0 + t as f64) * axis[a] / an))
                .collect();
            let (hl, hm, hb) = (
                mean_at(&s, &leaflets),
                mean_at(&s, &myo),
                mean_at(&s, &lumen),
            );
            let hu = &s.params.hu;
            eprintln!(
                "seed {seed}: leaflets {hl:.0} (tissue {:.0}), myocardium {hm:.0} ({:.0}), lumen {hb:.0} ({:.0})",
                hu.leaflet, hu.myocardium, hu.blood
            );
            assert!(
                (hb - hu.blood).abs() < 40.0,
                "lumen {hb} vs contrast {}",
                hu.blood
            );
            assert!(
                (hm - hu.myocardium).abs() < 40.0,
                "myocardium {hm} vs {}",
                hu.myocardium
            );
            // Leaflets (0.6–1 mm) are thinner than a voxel plus PSF, so their centroid voxels hold
            // about 60 % leaflet by partial volume before blur (rasterised volume = mesh volume
            // to 0.1 %): they must stand clearly below the contrast around them.
            assert!(
                hl < hu.blood - 0.3 * (hu.blood - hu.leaflet),
                "leaflets {hl}"
            );
        }
    }

    /// Point in tet by barycentric coordinates (Cramer's rule).
    fn in_tet(t: &[[f64; 3]; 4], p: [f64; 3]) -> bool {
        let d = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
        let det = |a: [f64; 3], b: [f64; 3], c: [f64; 3]| {
            a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                + a[2] * (b[0] * c[1] - b[1] * c[0])
        };
        let (e1, e2, e3, q) = (d(t[1], t[0]), d(t[2], t[0]), d(t[3], t[0]), d(p, t[0]));
        let v = det(e1, e2, e3);
        if v.abs() < 1e-12 {
            return false;
        }
        let l = [det(q, e2, e3) / v, det(e1, q, e3) / v, det(e1, e2, q) / v];
        l.iter().all(|&x| x >= 0.0) && l.iter().sum::<f64>() <= 1.0
    }

    #[test]
    fn nodules_sit_on_the_aortic_face_and_the_mask_leaves_tissue_out() {
        let (mut leaflet_sites, mut hinge_sites) = (0, 0);
        for index in [1, 6, 13] {
            let s = generate_study(index, &params(7)).expect("study");
            let m = &s.patient.mesh;
            let (tets, _) = m.tet_split();
            let nd = &s.params.nodules;
            // The tets near a nodule (every mask voxel lies in one).
            let tets: Vec<[[f64; 3]; 4]> = tets
                .iter()
                .map(|t| t.map(|v| m.nodes[v as usize]))
                .filter(|t| {
                    nd.iter().any(|n| {
                        (0..3).all(|a| {
                            t.iter().any(|p| p[a] >= n.centre[a] - n.radii[a] - 1.0)
                                && t.iter().any(|p| p[a] <= n.centre[a] + n.radii[a] + 1.0)
                        })
                    })
                })
                .collect();
            let in_tissue = |p: [f64; 3]| tets.iter().any(|t| in_tet(t, p));
            assert!(!nd.is_empty(), "{}: seed 7 draws calcium here", s.id);
            let axis = s.params.pose.aortic_axis;
            for n in nd {
                // Points of the ellipsoid (5³ grid, those within it).
                let pts: Vec<[f64; 3]> = (0..125)
                    .map(|c| [c % 5, c / 5 % 5, c / 25].map(|d| (d as f64 - 2.0) / 2.0))
                    .filter(|o| o.iter().map(|v| v * v).sum::<f64>() <= 1.0)
                    .map(|o| std::array::from_fn(|a| n.centre[a] + o[a] * n.radii[a]))
                    .collect();
                let near: Vec<&[[f64; 3]; 4]> = tets
                    .iter()
                    .filter(|t| {
                        (0..3).all(|a| {
                            t.iter().any(|p| p[a] >= n.centre[a] - n.radii[a] - 0.1)
                                && t.iter().any(|p| p[a] <= n.centre[a] + n.radii[a] + 0.1)
                        })
                    })
                    .collect();
                let in_near = |p: [f64; 3]| near.iter().any(|t| in_tet(t, p));
                let buried = pts.iter().filter(|&&p| in_near(p)).count();
                // Its surface (2000 Fibonacci directions): part of it lies in the tissue.
                let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
                let touching = (0..2000)
                    .filter(|&i| {
                        let z = 1.0 - (i as f64 + 0.5) / 1000.0;
                        let (sn, cs) = (golden * i as f64).sin_cos();
                        let u = [(1.0 - z * z).sqrt() * cs, (1.0 - z * z).sqrt() * sn, z];
                        in_near(std::array::from_fn(|a| n.centre[a] + u[a] * n.radii[a]))
                    })
                    .count();
                eprintln!(
                    "{} {}: {buried}/{} inner points and {touching}/2000 surface points in tissue, normal·axis {:.2}",
                    s.id,
                    n.site,
                    pts.len(),
                    n.normal.iter().zip(&axis).map(|(a, b)| a * b).sum::<f64>()
                );
                // Touching, slightly embedded: some of it in the tissue, most of it outside.
                assert!(
                    touching > 0 && 2 * buried <= pts.len(),
                    "{} {n:?}: {buried}/{}, {touching}",
                    s.id,
                    pts.len()
                );
                assert!(!in_tissue(n.centre), "{} {n:?}: centre in tissue", s.id);
                // The aortic face looks up the aortic axis (the ventricular face looks down it).
                let up: f64 = n.normal.iter().zip(&axis).map(|(a, b)| a * b).sum();
                assert!(up > -0.2, "{} {n:?}: faces the ventricle", s.id);
                leaflet_sites += usize::from(n.site.starts_with("LEAFLET"));
                hinge_sites += usize::from(n.site.starts_with("HINGE"));
            }
            // The mask: nodule voxels outside the tissue, in the CT as calcium.
            let d = s.params.dims;
            let mut n_mask = 0;
            let mut n_in = 0;
            let mut hu = Vec::new();
            for (idx, _) in s.ca_mask.iter().enumerate().filter(|(_, v)| **v > 0) {
                let ijk = [idx % d[0], idx / d[0] % d[1], idx / (d[0] * d[1])].map(|x| x as f64);
                let x = s.params.affine.apply(ijk);
                n_mask += 1;
                n_in += usize::from(in_tissue(x));
                let rho = nd
                    .iter()
                    .map(|n| {
                        (0..3)
                            .map(|a| ((x[a] - n.centre[a]) / n.radii[a]).powi(2))
                            .sum::<f64>()
                            .sqrt()
                    })
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    rho < 1.0
                        + 0.7
                            / nd.iter()
                                .map(|n| n.radii[0].min(n.radii[1]).min(n.radii[2]))
                                .fold(f64::INFINITY, f64::min),
                    "{}: mask voxel outside every nodule",
                    s.id
                );
                hu.push(s.ct[idx]);
            }
            hu.sort_unstable();
            let median = f64::from(hu[hu.len() / 2]);
            eprintln!(
                "{}: {n_mask} mask voxels, {n_in} with the centre in tissue, median {median} HU (blood {:.0})",
                s.id, s.params.hu.blood
            );
            assert!(n_mask > 0);
            // Voxel centres vs half-covered voxels: a few boundary voxels only.
            assert!(
                n_in * 10 <= n_mask,
                "{}: {n_in} of {n_mask} mask voxels in tissue",
                s.id
            );
            assert!(
                median > s.params.hu.blood + 100.0,
                "{}: median {median}",
                s.id
            );
        }
        assert!(
            leaflet_sites > 0 && hinge_sites > 0,
            "{leaflet_sites} leaflet, {hinge_sites} hinge nodules"
        );
    }

    /// Lag-1 correlation of `v` along the voxel axis with `stride`.
    fn lag1(v: &[f32], dims: [usize; 3], axis: usize) -> f64 {
        let stride = [1, dims[0], dims[0] * dims[1]][axis];
        let (mut sxy, mut sxx, mut n) = (0.0, 0.0, 0usize);
        let mean = v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
        for idx in 0..v.len() - stride {
            let c = [
                idx % dims[0],
                idx / dims[0] % dims[1],
                idx / (dims[0] * dims[1]),
            ];
            if c[axis] + 1 >= dims[axis] {
                continue;
            }
            let (a, b) = (f64::from(v[idx]) - mean, f64::from(v[idx + stride]) - mean);
            sxy += a * b;
            sxx += a * a;
            n += 1;
        }
        assert!(n > 0);
        sxy / sxx
    }

    #[test]
    fn realistic_studies_match_their_published_ranges() {
        let p = params(3);
        let s = generate_study_with(0, &p, Appearance::Realistic).expect("study");
        let again = generate_study_with(0, &p, Appearance::Realistic).expect("again");
        assert!(s.ct == again.ct, "realistic mode is not deterministic");
        // Same anatomy as the default mode for the seed.
        let d = generate_study(0, &p).expect("default");
        assert_eq!(d.patient.mesh.nodes, s.patient.mesh.nodes);
        assert_eq!(d.ca_mask, s.ca_mask);
        assert!(d.ct != s.ct);
        let ap = s.params.appearance.as_ref().expect("recorded");
        let pal = &ap.palette;
        assert!((250.0..=600.0).contains(&pal.lv_blood));
        assert!((80.0..=160.0).contains(&pal.myocardium));
        assert!(pal.right_heart >= 40.0 && pal.right_heart <= pal.lv_blood);
        // LV cavity: points on the LV axis 10–30 mm below its base (local frame).
        let a = &s.params.anatomy;
        let z0 = a.z_lv_base();
        let cav: Vec<[f64; 3]> = (0..21)
            .map(|t| {
                appearance::local_to_world(&s.params, &s.patient, [0.0, 0.0, z0 - 10.0 - t as f64])
            })
            .collect();
        let lv = mean_at(&s, &cav);
        // The RA: points around its centre.
        let ra = &ap.surroundings.right_atrium;
        let ra_pts: Vec<[f64; 3]> = (0..27)
            .map(|c| {
                let o = [c % 3, c / 3 % 3, c / 9].map(|d| (d as f64 - 1.0) * 5.0);
                std::array::from_fn(|k| ra.centre[k] + o[k])
            })
            .collect();
        let rh = mean_at(&s, &ra_pts);
        // Noise: the acquisition of a flat image.
        let flat = vec![0f32; s.ct.len()];
        let noise: Vec<f32> = appearance::acquire(flat, &s.params, &ap.acquisition, 99)
            .iter()
            .map(|&v| f32::from(v))
            .collect();
        let sd =
            (noise.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>() / noise.len() as f64).sqrt();
        let dims = s.params.dims;
        let (ci, cj, ck) = (
            lag1(&noise, dims, 0),
            lag1(&noise, dims, 1),
            lag1(&noise, dims, 2),
        );
        eprintln!(
            "realistic seed 3: LV cavity {lv:.0} HU (contrast {:.0}), RA {rh:.0} HU (right heart {:.0} ± {:.0}, SVC {:.0}), myocardium {:.0}, noise σ {sd:.1} HU (target {:.1}), lag-1 correlation i {ci:.2} j {cj:.2} k {ck:.2}, NPS cut-off {:.2}/mm",
            pal.lv_blood,
            pal.right_heart,
            pal.right_streaks,
            pal.svc,
            pal.myocardium,
            ap.acquisition.noise_sigma_hu,
            ap.acquisition.nps_cutoff_per_mm
        );
        assert!(
            (lv - pal.lv_blood).abs() < 40.0,
            "LV {lv} vs {}",
            pal.lv_blood
        );
        assert!((-50.0..=1500.0).contains(&rh), "RA {rh}");
        assert!((10.0..=60.0).contains(&ap.acquisition.noise_sigma_hu));
        assert!(
            (sd / ap.acquisition.noise_sigma_hu - 1.0).abs() < 0.15,
            "noise σ {sd} vs {}",
            ap.acquisition.noise_sigma_hu
        );
        // Not white: neighbouring voxels correlate in the transaxial plane.
        assert!(ci > 0.2 && cj > 0.2, "lag-1 correlation {ci} {cj}");
    }
}
