//! Evaluation: the paper's Table-I metrics (CD, HD, landmark correspondence, thickness
//! difference, |Jac| ≤ 0, 1 − |Jac|, skew) for predicted meshes against truth, and the two
//! baselines (the undeformed template rigidly centred in the crop; an affine-only fit).
//!
//! Also the shared pieces of training that need the template: [`Prepared`] (template in crop
//! millimetres, fixed surface samples, tets) and [`head`] (logits → vertex positions).

use burn::tensor::{Device, Tensor, TensorData};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tavr_infer::BsplineGrid;
use tavr_infer::field_tensor;
use tavr_infer::net::HeartNet;
use tavr_mesh::{ComponentKind, Mesh};
use tavr_volume::CropParams;

use crate::TrainError;
use crate::data::{Sample, component_counts, component_counts_on, truth_points};
use crate::geometry::{
    Samples, TetSet, Tris, TruthSurface, boundary_surface, chamfer_surface, rng_for, sample_points,
    sample_surface,
};
use crate::loss::LossConsts;
use crate::params::TrainParams;

/// Logits `[1, 3, N, N, N]` → vertex positions `[Nv, 3]` in crop mm, differentiably: control
/// points, B-spline velocity, scaling and squaring, trilinear sampling at the template
/// vertices `verts` (crop voxels).
pub fn head(
    logits: Tensor<5>,
    grid: &BsplineGrid,
    steps: u32,
    verts: Tensor<2>,
    spacing: f64,
) -> Tensor<2> {
    let cp = field_tensor::control_points(logits, grid);
    let u = field_tensor::scaling_and_squaring(field_tensor::velocity(cp, grid), steps);
    let d = field_tensor::displacement_at(u, verts.clone());
    (verts + d).mul_scalar(spacing)
}

/// The template prepared for one input size.
pub struct Prepared {
    /// Template, nodes in crop mm.
    pub template: Mesh,
    pub n: usize,
    pub spacing: f64,
    pub surfaces: Vec<Vec<[u32; 3]>>,
    /// Fixed samples of the predicted surfaces (area-uniform on the template).
    pub samples: Vec<Vec<(u32, [f32; 3])>>,
    /// Every component's whole boundary and fixed samples on it, for label-map truth
    /// ([`TruthSurface::Boundary`]); a bulk component's are its `surfaces`/`samples`.
    pub boundary: Vec<Vec<[u32; 3]>>,
    pub boundary_samples: Vec<Vec<(u32, [f32; 3])>>,
    pub tets: TetSet,
    /// The 9 landmark nodes: commissures, hinges, tips (1–3 each), as `landmark_names`.
    pub landmarks: Vec<u32>,
    pub landmark_names: Vec<String>,
    params: TrainParams,
}

impl Prepared {
    pub fn new(
        bundle: &tavr_template::bundle::Bundle,
        params: &TrainParams,
    ) -> Result<Prepared, TrainError> {
        let n = params.input_size;
        if n < 16 || !n.is_multiple_of(16) {
            return Err(TrainError::Model(format!(
                "input size {n} must be a positive multiple of 16"
            )));
        }
        let s = params.spacing_mm();
        let h = n as f64 * s / 2.0;
        let mut template = bundle.mesh.clone();
        template.map_nodes(|x| [x[0] + h, x[1] + h, x[2] + h]);
        let counts = component_counts(&template, &params.sampling);
        let mut rng = rng_for(params.seed, 0x746d_706c); // "tmpl"
        let surfaces: Vec<Vec<[u32; 3]>> = (0..template.components.len())
            .map(|c| chamfer_surface(&template, c as u16))
            .collect();
        let samples = surfaces
            .iter()
            .zip(&counts)
            .map(|(t, &k)| sample_surface(&template.nodes, t, k, &mut rng))
            .collect::<Vec<_>>();
        // A stream of its own, drawn after the Chamfer samples, so those stay what they were.
        let bcounts = component_counts_on(&template, &params.sampling, TruthSurface::Boundary);
        let mut brng = rng_for(params.seed, 0x626e_6479); // "bndy"
        let (boundary, boundary_samples): (Vec<_>, Vec<_>) = (0..template.components.len())
            .map(|c| {
                if template.components[c].kind == ComponentKind::Bulk {
                    (surfaces[c].clone(), samples[c].clone())
                } else {
                    let t = boundary_surface(&template, c as u16);
                    let smp = sample_surface(&template.nodes, &t, bcounts[c], &mut brng);
                    (t, smp)
                }
            })
            .unzip();
        let tets = TetSet::new(&template);
        let l = &bundle.landmark_indices;
        // Names and nodes from one list, so they cannot fall out of step.
        let (landmark_names, landmarks) = [
            ("commissure", &l.commissures),
            ("hinge", &l.hinges),
            ("tip", &l.tips),
        ]
        .into_iter()
        .flat_map(|(kind, ids)| {
            ids.iter()
                .enumerate()
                .map(move |(i, &n)| (format!("{kind}{}", i + 1), n))
        })
        .unzip();
        Ok(Prepared {
            template,
            n,
            spacing: s,
            surfaces,
            samples,
            boundary,
            boundary_samples,
            tets,
            landmarks,
            landmark_names,
            params: params.clone(),
        })
    }

    /// The crop the net is trained on (and must be run on): the crop stage's defaults with the
    /// training size, spacing and intensity normalisation.
    pub fn crop_params(&self) -> CropParams {
        CropParams {
            size: self.n,
            spacing_mm: self.spacing,
            normalise: self.params.normalise,
            ..CropParams::default()
        }
    }

    /// The loss constants; `boundary` adds the samples of the thin parts' whole boundaries
    /// (needed when some sample has label-map truth, [`LossConsts::loss_on`]).
    pub fn loss_consts(&self, dev: &Device, boundary: bool) -> LossConsts {
        let b = boundary.then_some((self.boundary.as_slice(), self.boundary_samples.as_slice()));
        LossConsts::with_boundary(
            &self.surfaces,
            &self.samples,
            b,
            &self.tets,
            &self.params.loss,
            dev,
        )
    }

    /// The predicted surfaces and samples that truth of kind `s` is compared with.
    pub fn surfaces_on(&self, s: TruthSurface) -> (&[Tris], &[Samples]) {
        match s {
            TruthSurface::Chamfer => (&self.surfaces, &self.samples),
            TruthSurface::Boundary => (&self.boundary, &self.boundary_samples),
        }
    }

    /// Template vertices in crop voxels.
    pub fn verts_vox(&self) -> Vec<[f64; 3]> {
        self.template
            .nodes
            .iter()
            .map(|x| x.map(|c| c / self.spacing))
            .collect()
    }

    pub fn verts_tensor(&self, dev: &Device) -> Tensor<2> {
        let v: Vec<f32> = self
            .verts_vox()
            .iter()
            .flat_map(|x| x.map(|c| c as f32))
            .collect();
        let nv = v.len() / 3;
        Tensor::from_data(TensorData::new(v, [nv, 3]), dev)
    }

    /// Predicted nodes (crop mm) of the net on `input` (inference path: host convolutions,
    /// plain-Rust head).
    pub fn predict_nodes(
        &self,
        net: &HeartNet,
        input: &[f32],
        steps: u32,
    ) -> Result<Vec<[f64; 3]>, TrainError> {
        let n = self.n;
        let dev = Device::flex();
        let x = Tensor::<5>::from_data(TensorData::new(input.to_vec(), [1, 1, n, n, n]), &dev);
        let logits: Vec<f32> = net
            .forward_with(x, false, true)
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| TrainError::Model(format!("{e:?}")))?;
        let grid = BsplineGrid::reference(n);
        let (_, field) = tavr_infer::field::logits_to_field(&logits, &grid, steps);
        let v = self.verts_vox();
        let d = tavr_infer::field::displacement_at(&field, n, &v);
        Ok(v.iter()
            .zip(&d)
            .map(|(p, d)| [0, 1, 2].map(|a| (p[a] + d[a]) * self.spacing))
            .collect())
    }

    /// Mean symmetric Chamfer distance (mm) of the net's prediction on a validation sample.
    pub fn predict_cd(&self, net: &HeartNet, s: &Sample, steps: u32) -> Result<f64, TrainError> {
        let nodes = self.predict_nodes(net, &s.input, steps)?;
        Ok(self
            .surface_metrics_on(&nodes, &s.truth, s.surface)
            .iter()
            .map(|m| m.cd_mm)
            .sum::<f64>()
            / self.surfaces.len() as f64)
    }

    /// CD and HD per component for predicted nodes against truth point clouds (both crop mm
    /// or both world mm).
    pub fn surface_metrics(
        &self,
        nodes: &[[f64; 3]],
        truth: &[Vec<[f32; 3]>],
    ) -> Vec<SurfaceMetric> {
        self.surface_metrics_on(nodes, truth, TruthSurface::Chamfer)
    }

    /// [`Prepared::surface_metrics`] against truth on surfaces of kind `surface`.
    pub fn surface_metrics_on(
        &self,
        nodes: &[[f64; 3]],
        truth: &[Vec<[f32; 3]>],
        surface: TruthSurface,
    ) -> Vec<SurfaceMetric> {
        let (surfaces, samples) = self.surfaces_on(surface);
        surfaces
            .iter()
            .zip(samples)
            .zip(truth)
            .map(|((tris, smp), t)| {
                let p = sample_points(nodes, tris, smp);
                surface_metric(&p, t)
            })
            .collect()
    }
}

/// Surface accuracy of one component.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SurfaceMetric {
    /// `(mean_a min_b ‖a − b‖ + mean_b min_a ‖b − a‖) / 2` (the reference's evaluation variant).
    pub cd_mm: f64,
    /// Symmetric Hausdorff distance.
    pub hd_mm: f64,
}

/// Chamfer and Hausdorff distances between two point clouds.
pub fn surface_metric(a: &[[f32; 3]], b: &[[f32; 3]]) -> SurfaceMetric {
    if a.is_empty() || b.is_empty() {
        return SurfaceMetric {
            cd_mm: f64::NAN,
            hd_mm: f64::NAN,
        };
    }
    let directed = |x: &[[f32; 3]], y: &[[f32; 3]]| -> (f64, f64) {
        let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(y);
        let d: Vec<f64> = x
            .par_iter()
            .map(|q| (tree.nearest_one::<SquaredEuclidean>(q).distance as f64).sqrt())
            .collect();
        (
            d.iter().sum::<f64>() / d.len() as f64,
            d.iter().copied().fold(0.0, f64::max),
        )
    };
    let (m1, h1) = directed(a, b);
    let (m2, h2) = directed(b, a);
    SurfaceMetric {
        cd_mm: 0.5 * (m1 + m2),
        hd_mm: h1.max(h2),
    }
}

/// Table-I metrics of one mesh.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StudyMetrics {
    pub study: String,
    pub method: String,
    /// Per component, in template order.
    pub components: Vec<ComponentMetrics>,
    /// Means over components (CD, HD) and over the 9 landmarks (Corr).
    pub cd_mm: f64,
    pub hd_mm: f64,
    pub corr_mm: f64,
    /// Distance of each landmark to its truth, in [`Prepared::landmark_names`] order (their
    /// mean is `corr_mm`).
    pub landmark_mm: Vec<f64>,
    /// Aortic wall + leaflet hexes (Table I is for those elements).
    pub thick_diff_mm: f64,
    pub jac_nonpositive: usize,
    pub one_minus_jac: f64,
    pub skew: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ComponentMetrics {
    pub name: String,
    pub cd_mm: f64,
    pub hd_mm: f64,
    pub thick_diff_mm: Option<f64>,
    pub jac_nonpositive: usize,
    pub one_minus_jac: f64,
    pub skew: f64,
}

/// All metrics of `pred` (template connectivity, any mm frame) against `truth_nodes` and
/// `truth_pts` in the same frame. `template` gives the rest thickness.
pub fn study_metrics(
    prep: &Prepared,
    study: &str,
    method: &str,
    pred: &[[f64; 3]],
    truth_nodes: &[[f64; 3]],
    truth_pts: &[Vec<[f32; 3]>],
) -> StudyMetrics {
    let sm = prep.surface_metrics(pred, truth_pts);
    let mut mesh = prep.template.clone();
    mesh.nodes = pred.to_vec();
    let q = tavr_mesh::quality::element_quality(&mesh);
    let q0 = tavr_mesh::quality::element_quality(&prep.template);
    let mut comps = Vec::new();
    let (mut th_sum, mut th_n, mut bad, mut omj, mut sk, mut ne, mut nsk) =
        (0.0, 0usize, 0usize, 0.0, 0.0, 0usize, 0usize);
    for (c, comp) in mesh.components.iter().enumerate() {
        let els: Vec<u32> = mesh.component_elements(c as u16).collect();
        let mut cb = 0;
        let (mut comj, mut csk, mut cnsk) = (0.0, 0.0, 0usize);
        let (mut cth, mut cthn) = (0.0, 0usize);
        for &e in &els {
            let qe = &q[e as usize];
            if qe.is_bad() {
                cb += 1;
            }
            comj += 1.0 - qe.scaled_jacobian;
            if let Some(s) = qe.skew {
                csk += s;
                cnsk += 1;
            }
            if let (Some(t), Some(t0)) = (qe.thickness, q0[e as usize].thickness) {
                cth += (t - t0).abs();
                cthn += 1;
            }
        }
        let thin = comp.kind == ComponentKind::Thin;
        if thin {
            th_sum += cth;
            th_n += cthn;
            bad += cb;
            omj += comj;
            sk += csk;
            ne += els.len();
            nsk += cnsk;
        }
        comps.push(ComponentMetrics {
            name: comp.name.clone(),
            cd_mm: sm[c].cd_mm,
            hd_mm: sm[c].hd_mm,
            thick_diff_mm: (cthn > 0).then(|| cth / cthn as f64),
            jac_nonpositive: cb,
            one_minus_jac: comj / els.len().max(1) as f64,
            skew: csk / cnsk.max(1) as f64,
        });
    }
    let landmark_mm: Vec<f64> = prep
        .landmarks
        .iter()
        .map(|&i| {
            let (a, b) = (pred[i as usize], truth_nodes[i as usize]);
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        })
        .collect();
    let corr = landmark_mm.iter().sum::<f64>() / landmark_mm.len().max(1) as f64;
    let nc = sm.len().max(1) as f64;
    StudyMetrics {
        study: study.to_string(),
        method: method.to_string(),
        cd_mm: sm.iter().map(|m| m.cd_mm).sum::<f64>() / nc,
        hd_mm: sm.iter().map(|m| m.hd_mm).sum::<f64>() / nc,
        corr_mm: corr,
        landmark_mm,
        thick_diff_mm: th_sum / th_n.max(1) as f64,
        jac_nonpositive: bad,
        one_minus_jac: omj / ne.max(1) as f64,
        skew: sk / nsk.max(1) as f64,
        components: comps,
    }
}

/// Affine-only baseline: the template moved by the affine map that best fits its Chamfer
/// surfaces to the truth point clouds (ICP with per-component correspondences, least squares
/// on the 12 affine parameters). An oracle — it sees the truth — and so an upper bound on what
/// any affine registration of the template could reach.
pub fn affine_fit(
    prep: &Prepared,
    start: &[[f64; 3]],
    truth_pts: &[Vec<[f32; 3]>],
    iters: usize,
) -> Vec<[f64; 3]> {
    let trees: Vec<Option<ImmutableKdTree<f32, 3>>> = truth_pts
        .iter()
        .map(|t| (!t.is_empty()).then(|| ImmutableKdTree::new_from_slice(t)))
        .collect();
    let mut a = nalgebra::Matrix4::<f64>::identity();
    let apply = |a: &nalgebra::Matrix4<f64>, x: [f64; 3]| {
        let v = a * nalgebra::Vector4::new(x[0], x[1], x[2], 1.0);
        [v[0], v[1], v[2]]
    };
    for _ in 0..iters {
        let nodes: Vec<[f64; 3]> = start.iter().map(|&x| apply(&a, x)).collect();
        // Normal equations for x' = M x + t over all pairs (both directions).
        let mut ata = nalgebra::Matrix4::<f64>::zeros();
        let mut atb = nalgebra::Matrix4x3::<f64>::zeros();
        let mut add = |src: [f64; 3], dst: [f32; 3]| {
            let p = nalgebra::Vector4::new(src[0], src[1], src[2], 1.0);
            ata += p * p.transpose();
            for k in 0..3 {
                for r in 0..4 {
                    atb[(r, k)] += p[r] * dst[k] as f64;
                }
            }
        };
        for (c, (tris, smp)) in prep.surfaces.iter().zip(&prep.samples).enumerate() {
            let Some(tree) = &trees[c] else { continue };
            // Sample positions before and after the current map (the fit is on the originals).
            let orig = sample_points(start, tris, smp);
            let cur = sample_points(&nodes, tris, smp);
            for (o, q) in orig.iter().zip(&cur) {
                let nn = tree.nearest_one::<SquaredEuclidean>(q).item as usize;
                add(o.map(|x| x as f64), truth_pts[c][nn]);
            }
            let cur_tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(&cur);
            for t in &truth_pts[c] {
                let nn = cur_tree.nearest_one::<SquaredEuclidean>(t).item as usize;
                add(orig[nn].map(|x| x as f64), *t);
            }
        }
        let Some(inv) = ata.try_inverse() else { break };
        let sol = inv * atb; // 4×3: rows x, y, z, 1
        let mut next = nalgebra::Matrix4::<f64>::identity();
        for k in 0..3 {
            for r in 0..4 {
                next[(k, r)] = sol[(r, k)];
            }
        }
        a = next;
    }
    start.iter().map(|&x| apply(&a, x)).collect()
}

/// Mean and standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if f.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = f.iter().sum::<f64>() / f.len() as f64;
    let var = f.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / f.len() as f64;
    (m, var.sqrt())
}

/// One study's input to [`evaluate_study`]: predicted mesh nodes and the crop centre the
/// prediction was made in (world RAS mm), and the truth mesh.
pub struct EvalInput<'a> {
    pub study: &'a str,
    pub pred: &'a [[f64; 3]],
    pub crop_centre: [f64; 3],
    pub truth: &'a Mesh,
}

/// Metrics of the prediction and of both baselines (`deepcarve`, `template_rigid`,
/// `affine_fit`), all in world mm.
pub fn evaluate_study(
    prep: &Prepared,
    bundle_mesh: &Mesh,
    e: &EvalInput<'_>,
    seed: u64,
) -> Vec<StudyMetrics> {
    let counts: Vec<usize> = prep.samples.iter().map(|s| s.len()).collect();
    let truth_pts = truth_points(e.truth, &counts, seed);
    let rigid: Vec<[f64; 3]> = bundle_mesh
        .nodes
        .iter()
        .map(|x| [0, 1, 2].map(|a| x[a] + e.crop_centre[a]))
        .collect();
    let affine = affine_fit(prep, &rigid, &truth_pts, 30);
    [
        ("deepcarve", e.pred.to_vec()),
        ("template_rigid", rigid),
        ("affine_fit", affine),
    ]
    .into_iter()
    .map(|(m, nodes)| study_metrics(prep, e.study, m, &nodes, &e.truth.nodes, &truth_pts))
    .collect()
}

/// Mean ± std of every metric per method.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MethodSummary {
    pub method: String,
    pub studies: usize,
    pub cd_mm: (f64, f64),
    pub hd_mm: (f64, f64),
    pub corr_mm: (f64, f64),
    /// Mean ± std of each landmark's distance, by name.
    pub landmarks: Vec<(String, (f64, f64))>,
    pub thick_diff_mm: (f64, f64),
    /// Total over the cohort.
    pub jac_nonpositive: usize,
    pub one_minus_jac: (f64, f64),
    pub skew: (f64, f64),
}

/// `names`: the landmark names of [`Prepared::landmark_names`], in the order of
/// [`StudyMetrics::landmark_mm`].
pub fn summarise(rows: &[StudyMetrics], names: &[String]) -> Vec<MethodSummary> {
    let mut methods: Vec<String> = Vec::new();
    for r in rows {
        if !methods.contains(&r.method) {
            methods.push(r.method.clone());
        }
    }
    methods
        .into_iter()
        .map(|m| {
            let rs: Vec<&StudyMetrics> = rows.iter().filter(|r| r.method == m).collect();
            let col = |f: &dyn Fn(&StudyMetrics) -> f64| {
                mean_std(&rs.iter().map(|r| f(r)).collect::<Vec<_>>())
            };
            MethodSummary {
                method: m.clone(),
                studies: rs.len(),
                cd_mm: col(&|r| r.cd_mm),
                hd_mm: col(&|r| r.hd_mm),
                corr_mm: col(&|r| r.corr_mm),
                landmarks: names
                    .iter()
                    .enumerate()
                    .map(|(k, n)| {
                        (
                            n.clone(),
                            col(&|r| r.landmark_mm.get(k).copied().unwrap_or(f64::NAN)),
                        )
                    })
                    .collect(),
                thick_diff_mm: col(&|r| r.thick_diff_mm),
                jac_nonpositive: rs.iter().map(|r| r.jac_nonpositive).sum(),
                one_minus_jac: col(&|r| r.one_minus_jac),
                skew: col(&|r| r.skew),
            }
        })
        .collect()
}

/// CSV of all rows: one line per study × method × component plus a `mean` component line.
pub fn rows_csv(rows: &[StudyMetrics]) -> String {
    let mut s = String::from(
        "study,method,component,cd_mm,hd_mm,corr_mm,thick_diff_mm,jac_nonpositive,one_minus_jac,skew\n",
    );
    for r in rows {
        s.push_str(&format!(
            "{},{},all,{:.4},{:.4},{:.4},{:.4},{},{:.4},{:.4}\n",
            r.study,
            r.method,
            r.cd_mm,
            r.hd_mm,
            r.corr_mm,
            r.thick_diff_mm,
            r.jac_nonpositive,
            r.one_minus_jac,
            r.skew
        ));
        for c in &r.components {
            s.push_str(&format!(
                "{},{},{},{:.4},{:.4},,{},{},{:.4},{:.4}\n",
                r.study,
                r.method,
                c.name,
                c.cd_mm,
                c.hd_mm,
                c.thick_diff_mm.map_or(String::new(), |t| format!("{t:.4}")),
                c.jac_nonpositive,
                c.one_minus_jac,
                c.skew
            ));
        }
    }
    s
}

/// CSV of every landmark's distance to its truth: one line per study × method × landmark.
pub fn landmarks_csv(rows: &[StudyMetrics], names: &[String]) -> String {
    let mut s = String::from("study,method,landmark,error_mm\n");
    for r in rows {
        for (n, e) in names.iter().zip(&r.landmark_mm) {
            s.push_str(&format!("{},{},{n},{e:.4}\n", r.study, r.method));
        }
    }
    s
}
