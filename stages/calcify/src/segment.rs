//! `ca_segment`: HU threshold inside a band around the predicted aortic root and leaflets,
//! islands below a size removed (the first steps of Pak et al., IEEE TMI 2024, §IV-D). The
//! threshold adapts to the study: seeds above `max(590 HU, blood + 4σ)` measured in the
//! predicted lumen, each island re-thresholded at its own level (see [`CaSegmentParams`]).

use std::time::Instant;

use serde::{Deserialize, Serialize};
use tavr_mesh::Mesh;

use crate::geom::P;
use crate::grid::{Grid, NEIGHBOURS_26, components, dilate, voxelise_tets};

/// Version of the segmentation algorithm (part of the cache key with the params).
pub const CA_SEGMENT_VERSION: u32 = 4;

/// Parameters of `ca_segment` (serialised into the cache key).
///
/// # Threshold
/// Seeds are the band voxels in `[t_seed, hu_upper]` with `t_seed = max(hu_lower, blood +
/// blood_k_sigma · σ)`: `blood` and `σ` are the median and the MAD-based spread of the CT
/// sampled inside the predicted aortic lumen (DeepCarve §IV-D set the window per patient by
/// hand because contrast differs; this measures it instead). With `island_level = Some(f)`,
/// each seed island is then re-thresholded (26-connected, inside the band) at its own level
/// `max(blood + grow_k_sigma · σ, blood + f · (peak − blood))`, `peak` its brightest voxel: a
/// blurred edge crosses the true boundary at a fixed fraction of the step from blood to
/// calcium, whereas one fixed bound makes bright nodules too fat and faint ones too thin
/// (see [`ISLAND_LEVEL`]). Islands with fewer than `min_island_voxels` voxels are dropped
/// last.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CaSegmentParams {
    /// Lower HU bound of the seeds (DeepCarve: ≈ 590, chosen per patient; a per-study
    /// `ca_hu_threshold` replaces it and turns the adaptive parts off).
    pub hu_lower: f32,
    /// Upper HU bound; `None` = top of the range.
    pub hu_upper: Option<f32>,
    /// Seeds must also exceed the lumen blood by this many σ; `None` = fixed `hu_lower` only.
    pub blood_k_sigma: Option<f32>,
    /// Re-threshold each seed island at `blood + island_level · (peak − blood)`; `None` = keep
    /// the seed islands as they are.
    pub island_level: Option<f32>,
    /// … but never below blood + this many σ.
    pub grow_k_sigma: f32,
    /// Keep calcium within this distance (mm) of the band components.
    pub band_mm: f64,
    /// Components that define the band (the aortic root and leaflets).
    pub band_components: Vec<String>,
    /// Drop 26-connected islands with fewer voxels than this.
    pub min_island_voxels: usize,
    /// Drop an island when more than this share (0–1) of the bright region it belongs to
    /// (26-connected voxels at or above its own faintest HU, looked for up to
    /// [`VESSEL_REACH_MM`] beyond the band) lies outside the band; `None` keeps every island.
    /// See [`ContinuesOutside`].
    pub max_outside_share: Option<f32>,
    /// Leave out an island larger than this (mm³), listed in `too_large` with a warning: no
    /// single deposit of the valve and root is that large ([`MAX_ISLAND_MM3`]); `None` keeps
    /// every island.
    pub max_island_mm3: Option<f64>,
}

impl Default for CaSegmentParams {
    fn default() -> Self {
        CaSegmentParams {
            hu_lower: 590.0,
            hu_upper: None,
            blood_k_sigma: Some(BLOOD_K_SIGMA),
            island_level: Some(ISLAND_LEVEL),
            grow_k_sigma: GROW_K_SIGMA,
            band_mm: 4.0,
            band_components: ["AORTA", "LEAFLET1", "LEAFLET2", "LEAFLET3"]
                .map(String::from)
                .to_vec(),
            min_island_voxels: 5,
            max_outside_share: Some(MAX_OUTSIDE_SHARE),
            max_island_mm3: Some(MAX_ISLAND_MM3),
        }
    }
}

/// Default seed margin over blood (σ). White noise exceeds 4σ in 3·10⁻⁵ of the voxels, a few
/// isolated voxels per band, which the island filter removes.
pub const BLOOD_K_SIGMA: f32 = 4.0;
/// Default island level: 0.35 of the way from blood to the island's peak. A plane edge
/// blurred symmetrically crosses its true position at 0.5, but the peak of a nodule of 1–3 mm
/// is itself lowered by the blur and part of each nodule borders leaflet tissue (≈ 60 HU), not
/// blood, so the level that best reproduces the truth masks sits lower: mean Dice of the
/// segmentation against the phantom truth on seed 7, studies 1–19 with calcium, was 0.822 at
/// 0.5, 0.878 at 0.4, 0.893 at 0.35, 0.887 at 0.3 and 0.862 at 0.25 (0.843 with the seed
/// islands alone). Calibrated on phantoms, so a cohort of real scans may want its own value.
pub const ISLAND_LEVEL: f32 = 0.35;
/// Default [`CaSegmentParams::max_outside_share`]: an island is dropped when most of its bright
/// region lies outside the band. Calcification of the valve and root is a deposit *in* the
/// leaflets and the wall (Pak et al., IEEE TMI 2024, §IV-D segment it there), which the band
/// holds with 4 mm to spare; a bright region that goes on well beyond it is something else cut
/// by the band: undiluted contrast in the superior vena cava or right atrium beside the
/// ascending aorta (on the public cardiac CTA of the TotalSegmentator test data, a 63 cm³
/// region at ≥ 650 HU of which 1.2 cm³ fell inside the band and was taken for calcium), or the
/// calcium of a neighbour (mitral annulus, a coronary artery), which the template does not mesh.
pub const MAX_OUTSIDE_SHARE: f32 = 0.5;
/// Default [`CaSegmentParams::max_island_mm3`]: 3 cm³. The *whole* aortic valve's calcium in
/// severe stenosis measures 603 ± 398 mm³ by micro-CT of 35 excised valves (mean + 6 SD ≈
/// 3,000 mm³; Qatar Foundation Annual Research Forum, Heart Valve proceedings 2012, "micro-CT
/// … excised aortic valves"), and 701 mm³ (IQR 239–1,632) on non-contrast CT of TAVR patients,
/// where blooming enlarges it (Egypt Heart J 2022, 74:71, "Aortic valve calcium volume as
/// measured by native versus contrast-enhanced CT"). An island above this inside the band is
/// a bright blood pool the mesh's wall runs through (on realistic phantoms, 7.8–8.7 cm³ of
/// the superior vena cava's contrast under a misplaced wall), not calcium.
pub const MAX_ISLAND_MM3: f64 = 3000.0;
/// How far beyond the band (mm) an island's bright region is followed: far enough to tell a
/// vessel of 10–25 mm from a nodule that bulges out of the band by a millimetre or two.
pub const VESSEL_REACH_MM: f64 = 10.0;

/// An island left out because its bright region continues outside the band
/// ([`CaSegmentParams::max_outside_share`]).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ContinuesOutside {
    /// The island inside the band.
    pub voxels: usize,
    pub volume_mm3: f64,
    /// World RAS mm.
    pub centroid: [f64; 3],
    /// Its bright region's voxels outside the band, up to [`VESSEL_REACH_MM`] beyond it.
    pub outside_voxels: usize,
    /// Its faintest HU, the level its bright region was followed at.
    pub level_hu: f32,
}

/// Default growth floor over blood (σ).
pub const GROW_K_SIGMA: f32 = 2.5;

/// Robust blood-pool statistics inside the predicted aortic lumen.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct BloodStats {
    pub samples: usize,
    /// Median HU.
    pub median_hu: f64,
    /// 1.4826 × median absolute deviation (HU): σ of Gaussian noise, unmoved by outliers.
    pub sigma_hu: f64,
}

/// One kept calcium island.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CaIsland {
    pub voxels: usize,
    pub volume_mm3: f64,
    /// World RAS mm.
    pub centroid: [f64; 3],
}

/// `ca_segment.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CaSegmentSummary {
    pub stage_version: u32,
    pub params: CaSegmentParams,
    /// Blood pool measured in the predicted lumen (`None` when not measured or no sample).
    pub blood: Option<BloodStats>,
    /// Seed threshold actually used (HU).
    pub hu_seed: f32,
    /// Voxels in `[hu_seed, hu_upper]` anywhere in the CT.
    pub n_window_voxels: usize,
    /// … of which inside the band (the seeds).
    pub n_band_voxels: usize,
    /// Change in voxels from re-thresholding each island at its own level (before island
    /// removal; negative when the islands shrank).
    pub n_grown_voxels: isize,
    pub n_voxels: usize,
    pub volume_mm3: f64,
    pub islands: Vec<CaIsland>,
    pub removed_islands: usize,
    pub removed_island_voxels: usize,
    /// Islands left out because their bright region continues outside the band.
    #[serde(default)]
    pub continues_outside: Vec<ContinuesOutside>,
    /// Islands left out as larger than [`CaSegmentParams::max_island_mm3`].
    #[serde(default)]
    pub too_large: Vec<CaIsland>,
    /// What a reader should check (the report's amber flags): one line per island in
    /// `too_large`.
    #[serde(default)]
    pub warnings: Vec<String>,
    /// Set when the study has no calcium after segmentation.
    pub note: Option<String>,
    pub seconds: f64,
}

/// Samples the CT inside the predicted aortic lumen: from the centre of each inner (base) face
/// of the `AORTA` wall, 2, 3 and 4 mm against the wall's thickness direction, keeping samples
/// more than `clear_mm` from every heart element (`heart_vox` on `sub`, dilated here).
fn blood_stats(
    ct: &[f32],
    grid: &Grid,
    heart: &Mesh,
    sub: &Grid,
    lo: [usize; 3],
    heart_vox: &[bool],
) -> Option<BloodStats> {
    let c = heart.component_index("AORTA")?;
    let clear = dilate(heart_vox, sub, 1.5);
    let mut v: Vec<f64> = Vec::new();
    for e in heart.base_hexes(c) {
        let x = heart.elements[e as usize].coords(&heart.nodes);
        let Some(t) = tavr_mesh::mesh::hex_thickness(&x) else {
            continue;
        };
        let c0 = [0, 1, 2].map(|a| (x[0][a] + x[1][a] + x[2][a] + x[3][a]) / 4.0);
        for d in [2.0, 3.0, 4.0] {
            let p = [0, 1, 2].map(|a| c0[a] - d * t[a]);
            let q = sub.voxel(p).map(|x| x.round());
            if (0..3).any(|a| q[a] < 0.0 || q[a] as usize >= sub.dims[a]) {
                continue;
            }
            let [i, j, k] = q.map(|x| x as usize);
            if clear[sub.idx(i, j, k)] {
                continue;
            }
            v.push(f64::from(ct[grid.idx(lo[0] + i, lo[1] + j, lo[2] + k)]));
        }
    }
    if v.len() < 20 {
        return None;
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        }
    };
    let m = median(&mut v);
    let mut dev: Vec<f64> = v.iter().map(|x| (x - m).abs()).collect();
    let mad = median(&mut dev);
    Some(BloodStats {
        samples: v.len(),
        median_hu: m,
        sigma_hu: 1.4826 * mad,
    })
}

/// Segments calcium on the CT grid. `ct`: HU, i fastest. Returns the mask (0/1) and the summary.
/// Errors with the wanted band component names when the mesh has none of them.
pub fn ca_segment(
    ct: &[f32],
    grid: &Grid,
    heart: &Mesh,
    params: &CaSegmentParams,
) -> Result<(Vec<i16>, CaSegmentSummary), Vec<String>> {
    let t0 = Instant::now();
    let upper = params.hu_upper.unwrap_or(f32::INFINITY);

    // Band: voxelise the band components (tets, plus their nodes so thin leaflets are never
    // missed), in a box around them, and dilate by band_mm.
    let comps: Vec<u16> = params
        .band_components
        .iter()
        .filter_map(|n| heart.component_index(n))
        .collect();
    if comps.is_empty() {
        return Err(params.band_components.clone());
    }
    let mut mask = vec![0i16; grid.len()];
    let (band_pts, tets, all) = band_geometry(heart, &comps);
    let mut n_band = 0;
    let mut n_grown = 0isize;
    let mut blood = None;
    let mut t_seed = params.hu_lower;
    let mut sorted = Sorted::default();
    if let Some((lo, hi)) = index_box(&band_pts, grid, params.band_mm + 1.0) {
        let sub = grid.refined_box(lo, hi, 1);
        let mut b = voxelise_tets(&tets, &sub);
        for p in &band_pts {
            let v = sub.voxel(*p).map(|x| x.round());
            if (0..3).all(|a| v[a] >= 0.0 && (v[a] as usize) < sub.dims[a]) {
                b[sub.idx(v[0] as usize, v[1] as usize, v[2] as usize)] = true;
            }
        }
        let band = dilate(&b, &sub, params.band_mm);
        let hu = |n: usize| {
            let [i, j, k] = sub.ijk(n);
            ct[grid.idx(lo[0] + i, lo[1] + j, lo[2] + k)]
        };
        if params.blood_k_sigma.is_some() || params.island_level.is_some() {
            blood = blood_stats(ct, grid, heart, &sub, lo, &voxelise_tets(&all, &sub));
        }
        if let (Some(k), Some(bs)) = (params.blood_k_sigma, &blood) {
            t_seed = t_seed.max((bs.median_hu + f64::from(k) * bs.sigma_hu) as f32);
        }
        let mut sel: Vec<bool> = (0..sub.len())
            .map(|n| band[n] && (t_seed..=upper).contains(&hu(n)))
            .collect();
        n_band = sel.iter().filter(|b| **b).count();
        if let (Some(f), Some(bs)) = (params.island_level, &blood) {
            let floor = bs.median_hu + f64::from(params.grow_k_sigma) * bs.sigma_hu;
            let level = |peak: f32| {
                floor.max(bs.median_hu + f64::from(f) * (f64::from(peak) - bs.median_hu)) as f32
            };
            n_grown = rethreshold_islands(&mut sel, &band, &sub, &hu, &level, upper);
        }
        let (label, sizes) = components(&sel, &sub);
        let outside = match params.max_outside_share {
            Some(share) => {
                let mut level = vec![f32::INFINITY; sizes.len()];
                for (n, &l) in label.iter().enumerate() {
                    if l > 0 {
                        level[l as usize - 1] = level[l as usize - 1].min(hu(n));
                    }
                }
                let out = outside_voxels(ct, grid, lo, &sub, &band, &label, &level, upper);
                (0..sizes.len())
                    .map(|i| {
                        let (inside, outside) = out[i];
                        let cut = f64::from(share) * (inside + outside) as f64;
                        (outside as f64 > cut).then_some((outside, level[i]))
                    })
                    .collect()
            }
            None => vec![None; sizes.len()],
        };
        let vv = grid.voxel_volume();
        let mut sums = vec![[0.0f64; 3]; sizes.len()];
        for (n, &l) in label.iter().enumerate() {
            if l > 0 {
                let w = sub.world(sub.ijk(n).map(|x| x as f64));
                let s = &mut sums[l as usize - 1];
                *s = [s[0] + w[0], s[1] + w[1], s[2] + w[2]];
            }
        }
        let max_voxels = params.max_island_mm3.map(|v| v / vv);
        sorted = classify_islands(
            &sizes,
            &sums,
            &outside,
            params.min_island_voxels,
            max_voxels,
            vv,
        );
        for (n, &l) in label.iter().enumerate() {
            if l > 0 && sorted.kept[l as usize - 1] {
                let [i, j, k] = sub.ijk(n);
                mask[grid.idx(lo[0] + i, lo[1] + j, lo[2] + k)] = 1;
            }
        }
    }
    let n_window = ct
        .iter()
        .filter(|&&v| (t_seed..=upper).contains(&v))
        .count();
    let n_voxels = sorted.islands.iter().map(|i| i.voxels).sum::<usize>();
    let note = (n_voxels == 0).then(|| {
        format!(
            "no calcium: {n_window} voxels in [{t_seed}, {}] HU, {n_band} within {} mm of {:?}, none left after removing islands < {} voxels, {} whose bright region continues outside the band and {} too large for calcium",
            params.hu_upper.map_or("max".to_string(), |u| u.to_string()),
            params.band_mm,
            params.band_components,
            params.min_island_voxels,
            sorted.continues_outside.len(),
            sorted.too_large.len()
        )
    });
    let warnings = too_large_warnings(&sorted.too_large, params);
    let summary = CaSegmentSummary {
        stage_version: CA_SEGMENT_VERSION,
        params: params.clone(),
        blood,
        hu_seed: t_seed,
        n_window_voxels: n_window,
        n_band_voxels: n_band,
        n_grown_voxels: n_grown,
        n_voxels,
        volume_mm3: n_voxels as f64 * grid.voxel_volume(),
        islands: sorted.islands,
        removed_islands: sorted.removed,
        removed_island_voxels: sorted.removed_voxels,
        continues_outside: sorted.continues_outside,
        too_large: sorted.too_large,
        warnings,
        note,
        seconds: t0.elapsed().as_secs_f64(),
    };
    Ok((mask, summary))
}

/// One warning per island left out as too large ([`CaSegmentParams::max_island_mm3`]).
fn too_large_warnings(too_large: &[CaIsland], params: &CaSegmentParams) -> Vec<String> {
    too_large
        .iter()
        .map(|i| {
            let c = i.centroid;
            format!(
                "a bright region of {:.1} cm³ at RAS ({:.0}, {:.0}, {:.0}) mm within {} mm of the aortic wall or leaflets was left out: larger than any calcium deposit of the valve ({:.1} cm³ at most), it is contrast in a vessel or chamber the mesh's wall runs through; check the mesh there",
                i.volume_mm3 / 1000.0,
                c[0],
                c[1],
                c[2],
                params.band_mm,
                params.max_island_mm3.unwrap_or(f64::INFINITY) / 1000.0
            )
        })
        .collect()
}

/// The band components' nodes and tets, and every tet of the heart (its hex→tet split), as
/// world points.
#[allow(clippy::type_complexity)]
fn band_geometry(heart: &Mesh, comps: &[u16]) -> (Vec<P>, Vec<[P; 4]>, Vec<[P; 4]>) {
    let mut band_pts: Vec<P> = Vec::new();
    let mut tets: Vec<[P; 4]> = Vec::new();
    let mut all: Vec<[P; 4]> = Vec::new();
    let (all_tets, parent) = heart.tet_split();
    for (t, &e) in all_tets.iter().zip(&parent) {
        let x = t.map(|n| heart.nodes[n as usize]);
        if comps.contains(&heart.element_component[e as usize]) {
            tets.push(x);
        }
        all.push(x);
    }
    for &c in comps {
        band_pts.extend(
            heart
                .component_nodes(c)
                .iter()
                .map(|&n| heart.nodes[n as usize]),
        );
    }
    (band_pts, tets, all)
}

/// The islands sorted by [`classify_islands`].
#[derive(Default)]
struct Sorted {
    islands: Vec<CaIsland>,
    continues_outside: Vec<ContinuesOutside>,
    too_large: Vec<CaIsland>,
    /// Per island: written to the mask.
    kept: Vec<bool>,
    /// Islands smaller than `min_island_voxels`, and their voxels.
    removed: usize,
    removed_voxels: usize,
}

/// Sorts the islands (voxel counts `sizes`, world coordinate sums `sums`): smaller than
/// `min_island_voxels` (removed: their count and voxels), continuing outside the band (left
/// out and listed), larger than `max_voxels` (left out and listed), or calcium.
fn classify_islands(
    sizes: &[usize],
    sums: &[[f64; 3]],
    outside: &[Option<(usize, f32)>],
    min_island_voxels: usize,
    max_voxels: Option<f64>,
    vv: f64,
) -> Sorted {
    let mut out = Sorted::default();
    for ((&s, sum), o) in sizes.iter().zip(sums).zip(outside) {
        let island = CaIsland {
            voxels: s,
            volume_mm3: s as f64 * vv,
            centroid: sum.map(|x| x / s as f64),
        };
        out.kept.push(false);
        if s < min_island_voxels {
            out.removed += 1;
            out.removed_voxels += s;
        } else if let Some((outside_voxels, level_hu)) = *o {
            out.continues_outside.push(ContinuesOutside {
                voxels: s,
                volume_mm3: island.volume_mm3,
                centroid: island.centroid,
                outside_voxels,
                level_hu,
            });
        } else if max_voxels.is_some_and(|m| s as f64 > m) {
            out.too_large.push(island);
        } else {
            out.islands.push(island);
            *out.kept.last_mut().expect("pushed above") = true;
        }
    }
    out
}

/// Re-thresholds every 26-connected island of `sel` at its own `level(peak)` (`peak` its
/// brightest voxel): the island becomes the voxels of `band` with `level ≤ HU ≤ upper`
/// connected to its own voxels at or above that level, so it grows where the seed bound was
/// too high and shrinks where it was too low. Returns the change in voxel count.
fn rethreshold_islands(
    sel: &mut [bool],
    band: &[bool],
    g: &Grid,
    hu: &impl Fn(usize) -> f32,
    level: &impl Fn(f32) -> f32,
    upper: f32,
) -> isize {
    let before = sel.iter().filter(|b| **b).count() as isize;
    let (label, sizes) = components(sel, g);
    let mut peak = vec![f32::NEG_INFINITY; sizes.len()];
    for (n, &l) in label.iter().enumerate() {
        if l > 0 {
            peak[l as usize - 1] = peak[l as usize - 1].max(hu(n));
        }
    }
    let level: Vec<f32> = peak.iter().map(|&p| level(p)).collect();
    let [nx, ny, nz] = g.dims;
    sel.iter_mut().for_each(|b| *b = false);
    let mut stack: Vec<(usize, u32)> = Vec::new();
    for (n, &l) in label.iter().enumerate() {
        if l > 0 && hu(n) >= level[l as usize - 1] {
            sel[n] = true;
            stack.push((n, l));
        }
    }
    while let Some((n, l)) = stack.pop() {
        let [i, j, k] = g.ijk(n);
        for [di, dj, dk] in NEIGHBOURS_26 {
            let (a, b, c) = (i as i64 + di, j as i64 + dj, k as i64 + dk);
            if a < 0 || b < 0 || c < 0 || a >= nx as i64 || b >= ny as i64 || c >= nz as i64 {
                continue;
            }
            let m = g.idx(a as usize, b as usize, c as usize);
            if sel[m] || !band[m] {
                continue;
            }
            let v = hu(m);
            if v >= level[l as usize - 1] && v <= upper {
                sel[m] = true;
                stack.push((m, l));
            }
        }
    }
    sel.iter().filter(|b| **b).count() as isize - before
}

/// Upper bound on the voxels followed per island by [`outside_voxels`] (a 20 cm³ region at
/// 0.5 mm): enough to pass any share bound, and a bound on the time a huge region costs.
const MAX_FLOOD_VOXELS: usize = 160_000;

/// For each island `l` of `label` (on `sub`, whose voxel (0,0,0) is CT voxel `lo`): the voxels
/// (inside the band, outside it) of its bright region, the 26-connected CT voxels in
/// `[level[l], upper]` reached from it within [`VESSEL_REACH_MM`] of the band's box, stopping
/// at [`MAX_FLOOD_VOXELS`].
#[allow(clippy::too_many_arguments)] // the band's grid, mask and offset travel together
fn outside_voxels(
    ct: &[f32],
    grid: &Grid,
    lo: [usize; 3],
    sub: &Grid,
    band: &[bool],
    label: &[u32],
    level: &[f32],
    upper: f32,
) -> Vec<(usize, usize)> {
    let r = grid.spacing.map(|s| (VESSEL_REACH_MM / s).ceil() as usize);
    let elo = [0, 1, 2].map(|a| lo[a].saturating_sub(r[a]));
    let ehi = [0, 1, 2].map(|a| (lo[a] + sub.dims[a] - 1 + r[a]).min(grid.dims[a] - 1));
    let ed = [0, 1, 2].map(|a| ehi[a] - elo[a] + 1);
    let eidx =
        |g: [usize; 3]| ((g[2] - elo[2]) * ed[1] + (g[1] - elo[1])) * ed[0] + (g[0] - elo[0]);
    let in_band = |g: [usize; 3]| {
        (0..3).all(|a| g[a] >= lo[a] && g[a] < lo[a] + sub.dims[a])
            && band[sub.idx(g[0] - lo[0], g[1] - lo[1], g[2] - lo[2])]
    };
    let mut stamp = vec![0u32; ed[0] * ed[1] * ed[2]];
    let mut seeds: Vec<Vec<[usize; 3]>> = vec![Vec::new(); level.len()];
    for (n, &l) in label.iter().enumerate() {
        if l > 0 {
            let [i, j, k] = sub.ijk(n);
            seeds[l as usize - 1].push([lo[0] + i, lo[1] + j, lo[2] + k]);
        }
    }
    let mut out = Vec::with_capacity(level.len());
    let mut stack = Vec::new();
    for (l, seed) in seeds.into_iter().enumerate() {
        let mark = l as u32 + 1;
        let (mut inside, mut outside) = (0usize, 0usize);
        for g in seed {
            stamp[eidx(g)] = mark;
            stack.push(g);
        }
        while let Some(g) = stack.pop() {
            if in_band(g) {
                inside += 1;
            } else {
                outside += 1;
            }
            if inside + outside >= MAX_FLOOD_VOXELS {
                stack.clear();
                break;
            }
            for d in NEIGHBOURS_26 {
                let q = [0, 1, 2].map(|a| g[a] as i64 + d[a]);
                if (0..3).any(|a| q[a] < elo[a] as i64 || q[a] > ehi[a] as i64) {
                    continue;
                }
                let q = q.map(|x| x as usize);
                let e = eidx(q);
                if stamp[e] == mark {
                    continue;
                }
                let v = ct[grid.idx(q[0], q[1], q[2])];
                if v >= level[l] && v <= upper {
                    stamp[e] = mark;
                    stack.push(q);
                }
            }
        }
        out.push((inside, outside));
    }
    out
}

/// CT index box containing `pts` grown by `margin_mm`, clamped to the grid.
pub(crate) fn index_box(pts: &[P], g: &Grid, margin_mm: f64) -> Option<([usize; 3], [usize; 3])> {
    if pts.is_empty() {
        return None;
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in pts {
        let v = g.voxel(*p);
        for a in 0..3 {
            lo[a] = lo[a].min(v[a]);
            hi[a] = hi[a].max(v[a]);
        }
    }
    let m = g.spacing.map(|s| (margin_mm / s).ceil());
    let lo = [0, 1, 2].map(|a| (lo[a] - m[a]).floor().max(0.0));
    let hi = [0, 1, 2].map(|a| (hi[a] + m[a]).ceil().min(g.dims[a] as f64 - 1.0));
    if (0..3).any(|a| hi[a] < lo[a]) {
        return None;
    }
    Some((lo.map(|x| x as usize), hi.map(|x| x as usize)))
}
