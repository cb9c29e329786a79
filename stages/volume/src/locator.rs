//! Atlas locator: the ROI centre at which a blood-pool atlas of the model's crop frame best
//! matches the scan.
//!
//! The blood-pool centroid of [`crate::crop::auto_centre`] depends on how much aorta, atrium
//! and ventricle the scan holds: on the generated phantoms it lands 12.5 mm (mean) from the
//! centre of the heart mesh's bounding box, which is where the model's crops are centred in
//! training labels (fea_templates/default-coarse/model/MODEL.md; issue 7). An atlas fixes the
//! offset by matching the *shape* of the blood pool instead of its centroid.
//!
//! The atlas is `P(x)`, the fraction of training studies whose CT is contrast blood
//! (`[min_hu, max_hu]` of [`AutoCentreParams`]) at offset `x` from their truth centre, on an
//! axis-aligned RAS grid (odd side, spacing `h`). Locating maximises the correlation
//! `S(c) = Σₓ (P(x) − P̄) · m(c + x)` of the zero-mean atlas with the scan's blood mask `m`
//! over every centre `c` of a world-aligned lattice of spacing `h` (first on a 2h lattice with
//! both sides averaged 2×2×2, then at `h` within ±2h of the best, then a parabola per axis for
//! the sub-voxel peak). A blood voxel where the atlas expects tissue lowers the score, so the
//! match is not pulled towards the largest bright region. (Template matching by correlation
//! is the textbook method; written here because it is ~100 lines on the locator's coarse
//! grids and no crate in the workspace offers it.)
//!
//! # File
//! A NIfTI-1 f32 volume (`locator.nii.gz` in a model folder): the values are `P`, and the
//! affine maps voxel indices to the offset from the crop centre in mm (voxel `(n−1)/2` at 0),
//! so any viewer overlays it on a crop-frame picture.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::affine::Affine;
use crate::aorta::{AortaGuide, Tube};
use crate::error::{CropError, ReadError, WriteError};
use crate::lattice::{resample, world_lattice};
use crate::read::{ReadOptions, Volume, read_volume};

/// File name of the atlas in a model folder.
pub const ATLAS_FILE: &str = "locator.nii.gz";

/// Parameters of the automatic ROI-centre locators ([`crate::crop::auto_centre`] and the
/// atlas, [`BloodAtlas::locate_guided`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AutoCentreParams {
    /// Spacing of the coarse world-aligned grid the locator works on (mm).
    pub grid_mm: f64,
    /// Contrast blood-pool HU range (inclusive).
    pub min_hu: f32,
    pub max_hu: f32,
    /// Components smaller than this (after erosion) are ignored (ml).
    pub min_volume_ml: f64,
    /// Centrality weight: a component's score is its volume × exp(−d² / 2σ²), d = distance of
    /// its centroid from the scan centre (mm).
    pub centrality_sigma_mm: f64,
    /// A blood-pool atlas of the model's crop frame ([`crate::locator`]): when set, the centre
    /// is where the atlas matches best, not the blood-pool centroid. A model folder's
    /// `locator.nii.gz` sets it unless the cohort does.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub atlas: Option<AtlasRef>,
    /// With an atlas: put the template's aortic root on an ascending aorta the tube finder
    /// sees ([`crate::aorta`]).
    pub aorta: AortaGuide,
}

impl Default for AutoCentreParams {
    fn default() -> Self {
        AutoCentreParams {
            grid_mm: 4.0,
            min_hu: 200.0,
            max_hu: 1200.0,
            min_volume_ml: 10.0,
            centrality_sigma_mm: 60.0,
            atlas: None,
            aorta: AortaGuide::default(),
        }
    }
}

/// A configured atlas: its file and the BLAKE3 of its bytes (what cache keys see: the planner
/// drops the `path` of any `{path, blake3}` object from keys, `pipeline::key::without_file_paths`;
/// the file is checked against the digest when read).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AtlasRef {
    pub path: PathBuf,
    pub blake3: String,
}

impl AtlasRef {
    /// The reference of an existing atlas file.
    pub fn of(path: &Path) -> Result<AtlasRef, CropError> {
        let bytes =
            std::fs::read(path).map_err(|e| atlas_err(path, format!("cannot read it: {e}")))?;
        Ok(AtlasRef {
            path: path.to_path_buf(),
            blake3: blake3::hash(&bytes).to_hex().to_string(),
        })
    }
}

fn atlas_err(path: &Path, reason: String) -> CropError {
    CropError::Atlas {
        path: path.to_path_buf(),
        reason,
    }
}

/// A blood-pool atlas (see the module docs).
///
/// # Shapes
/// `prob.len() == side³`, NIfTI order (R fastest), `side` odd.
#[derive(Clone, Debug, PartialEq)]
pub struct BloodAtlas {
    pub spacing_mm: f64,
    pub side: usize,
    pub prob: Vec<f32>,
}

/// Where [`BloodAtlas::locate`] put the centre.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AtlasMatch {
    /// World RAS mm.
    pub centre: [f64; 3],
    /// `S(c)` at the best lattice centre, divided by `Σ|P − P̄|` (1 is a perfect match).
    pub score: f64,
}

/// Accumulates a [`BloodAtlas`] study by study.
#[derive(Clone, Debug)]
pub struct AtlasBuilder {
    spacing_mm: f64,
    side: usize,
    sum: Vec<f32>,
    studies: usize,
}

impl AtlasBuilder {
    /// `side` voxels (odd) of `spacing_mm`.
    pub fn new(spacing_mm: f64, side: usize) -> AtlasBuilder {
        assert!(
            side % 2 == 1 && side >= 3,
            "atlas side must be odd and ≥ 3, got {side}"
        );
        assert!(
            spacing_mm.is_finite() && spacing_mm > 0.0,
            "atlas spacing {spacing_mm}"
        );
        AtlasBuilder {
            spacing_mm,
            side,
            sum: vec![0.0; side * side * side],
            studies: 0,
        }
    }

    /// Adds one study's blood mask around its truth `centre` (world RAS mm).
    pub fn add(
        &mut self,
        vol: &Volume,
        centre: [f64; 3],
        p: &AutoCentreParams,
    ) -> Result<(), CropError> {
        let m = blood_mask(
            vol,
            &frame(self.spacing_mm, self.side, centre),
            [self.side; 3],
            p,
        )?;
        for (s, v) in self.sum.iter_mut().zip(m) {
            *s += v;
        }
        self.studies += 1;
        Ok(())
    }

    /// Adds the studies of another builder of the same grid.
    pub fn merge(&mut self, other: &AtlasBuilder) {
        assert!(
            other.side == self.side && other.spacing_mm == self.spacing_mm,
            "atlas grids differ"
        );
        for (s, o) in self.sum.iter_mut().zip(&other.sum) {
            *s += o;
        }
        self.studies += other.studies;
    }

    /// Studies added so far.
    pub fn studies(&self) -> usize {
        self.studies
    }

    /// The atlas (`None` before any study).
    pub fn finish(self) -> Option<BloodAtlas> {
        (self.studies > 0).then(|| {
            let n = self.studies as f32;
            BloodAtlas {
                spacing_mm: self.spacing_mm,
                side: self.side,
                prob: self.sum.into_iter().map(|s| s / n).collect(),
            }
        })
    }
}

/// Grid → world of an atlas of `side` voxels of `h` mm centred on `centre`.
fn frame(h: f64, side: usize, centre: [f64; 3]) -> Affine {
    let a0 = (side - 1) as f64 / 2.0;
    Affine::scale_translate([h; 3], centre.map(|c| c - a0 * h))
}

/// 1 where the resampled scan is in the blood range, else 0 (outside the scan: air).
fn blood_mask(
    vol: &Volume,
    grid: &Affine,
    dims: [usize; 3],
    p: &AutoCentreParams,
) -> Result<Vec<f32>, CropError> {
    let hu = resample(vol, grid, dims, -1024.0)?;
    Ok(hu
        .into_iter()
        .map(|v| f32::from(v >= p.min_hu && v <= p.max_hu))
        .collect())
}

/// Largest scan lattice side (voxels) the locator searches; larger scans are refused.
const MAX_SIDE: usize = 400;

impl BloodAtlas {
    /// Writes the atlas as NIfTI (atomically).
    pub fn write(&self, path: &Path) -> Result<(), WriteError> {
        crate::write::write_nifti_f32(
            path,
            [self.side; 3],
            &self.prob,
            &frame(self.spacing_mm, self.side, [0.0; 3]),
        )
    }

    /// Reads an atlas written by [`BloodAtlas::write`], checking its bytes against `r.blake3`.
    pub fn read(r: &AtlasRef) -> Result<BloodAtlas, CropError> {
        let path = &r.path;
        let now = AtlasRef::of(path)?;
        if now.blake3 != r.blake3 {
            return Err(atlas_err(
                path,
                format!(
                    "its BLAKE3 is {}, the configuration expects {}",
                    now.blake3, r.blake3
                ),
            ));
        }
        let vol = read_volume(path, &ReadOptions::default())
            .map_err(|e: ReadError| atlas_err(path, e.to_string()))?;
        let side = vol.dims[0];
        if vol.dims != [side; 3] || side % 2 == 0 || side < 3 {
            return Err(atlas_err(
                path,
                format!("dims {:?}: expected an odd cube", vol.dims),
            ));
        }
        let h = vol.affine.0[0][0];
        let want = frame(h, side, [0.0; 3]);
        let close = (0..3).all(|r| {
            (0..4).all(|c| (vol.affine.0[r][c] - want.0[r][c]).abs() <= 1e-4 * h.abs().max(1.0))
        });
        if !(h.is_finite() && h > 0.0 && close) {
            return Err(atlas_err(
                path,
                "its affine is not an axis-aligned RAS grid centred on 0".into(),
            ));
        }
        if let Some(v) = vol.data.iter().find(|v| !(0.0..=1.0).contains(*v)) {
            return Err(atlas_err(path, format!("value {v} outside [0, 1]")));
        }
        Ok(BloodAtlas {
            spacing_mm: h,
            side,
            prob: vol.data,
        })
    }

    /// The centre at which the atlas best matches `vol`'s blood mask (module docs).
    pub fn locate(&self, vol: &Volume, p: &AutoCentreParams) -> Result<AtlasMatch, CropError> {
        Ok(self
            .scores(vol, p)?
            .best(None)
            .expect("an unconstrained search has a best centre"))
    }

    /// The atlas's centre with the template's aortic root on an ascending aorta
    /// ([`crate::aorta`], step 4): among the finder's tubes of median radius ≥
    /// `min_aorta_radius_mm`, the one whose constrained match scores best. The atlas alone
    /// decides when the guide is off, when no tube qualifies, or when no centre puts the root
    /// near any.
    pub fn locate_guided(
        &self,
        vol: &Volume,
        p: &AutoCentreParams,
    ) -> Result<GuidedMatch, CropError> {
        let sc = self.scores(vol, p)?;
        let alone = sc
            .best(None)
            .expect("an unconstrained search has a best centre");
        let g = &p.aorta;
        let mut out = GuidedMatch {
            centre: alone.centre,
            score: alone.score,
            tube: None,
            candidates: 0,
            atlas_alone: alone,
        };
        if !g.enabled {
            return Ok(out);
        }
        let found = crate::aorta::find(vol, &g.finder)?;
        let candidates: Vec<&Tube> = found
            .tubes
            .iter()
            .filter(|t| t.radius_mm >= g.finder.min_aorta_radius_mm)
            .collect();
        out.candidates = candidates.len();
        let mut best: Option<(AtlasMatch, &Tube)> = None;
        for t in candidates {
            let on_tube = |c: [f64; 3]| {
                let root = [0, 1, 2].map(|a| c[a] + g.root_offset_mm[a]);
                t.distance_to_centreline(root, g.below_mm) <= g.tolerance_mm
            };
            if let Some(m) = sc.best(Some(&on_tube))
                && best.as_ref().is_none_or(|b| m.score > b.0.score)
            {
                best = Some((m, t));
            }
        }
        if let Some((m, t)) = best {
            out.centre = m.centre;
            out.score = m.score;
            out.tube = Some(t.clone());
        }
        Ok(out)
    }

    /// The blood mask and the coarse scores of every centre, for [`Scores::best`].
    fn scores<'a>(&'a self, vol: &Volume, p: &AutoCentreParams) -> Result<Scores<'a>, CropError> {
        let h = self.spacing_mm;
        let (grid, dims) = world_lattice(vol, h);
        if dims.iter().any(|d| !(3..=MAX_SIDE).contains(d)) {
            return Err(CropError::BadVolume {
                reason: format!(
                    "scan lattice {dims:?} at the atlas spacing {h} mm is outside 3..={MAX_SIDE} per axis"
                ),
            });
        }
        let m = blood_mask(vol, &grid, dims, p)?;
        let mean = self.prob.iter().map(|&v| f64::from(v)).sum::<f64>() / self.prob.len() as f64;
        let w: Vec<f32> = self
            .prob
            .iter()
            .map(|&v| (f64::from(v) - mean) as f32)
            .collect();
        let norm: f64 = w.iter().map(|v| f64::from(v.abs())).sum();
        // Coarse: both sides averaged 2×2×2 (odd atlas side s → (s+1)/2, centred), every
        // lattice centre.
        let (mc, dc) = halve(&m, dims);
        let (wc, sc) = halve_centred(&w, self.side);
        let coarse = all_scores(&mc, dc, &wc, sc, None);
        Ok(Scores {
            atlas: self,
            grid,
            dims,
            m,
            w,
            norm,
            coarse,
            coarse_dims: dc,
        })
    }
}

/// Where [`BloodAtlas::locate_guided`] put the centre.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GuidedMatch {
    /// World RAS mm.
    pub centre: [f64; 3],
    /// The normalised correlation there ([`AtlasMatch::score`]).
    pub score: f64,
    /// The tube the template's root was put on; `None` when the atlas alone decided.
    pub tube: Option<Tube>,
    /// Tubes wide enough to be the ascending aorta.
    pub candidates: usize,
    /// The atlas's own optimum, unconstrained.
    pub atlas_alone: AtlasMatch,
}

/// One scan's blood mask against one atlas, with every coarse centre scored.
struct Scores<'a> {
    atlas: &'a BloodAtlas,
    grid: Affine,
    dims: [usize; 3],
    m: Vec<f32>,
    w: Vec<f32>,
    norm: f64,
    coarse: Vec<f64>,
    coarse_dims: [usize; 3],
}

impl Scores<'_> {
    /// The best centre `allowed` accepts (all when `None`), refined on the fine lattice and
    /// to sub-voxel by a parabola; `None` when it accepts no coarse centre.
    fn best(&self, allowed: Option<&(dyn Fn([f64; 3]) -> bool + Sync)>) -> Option<AtlasMatch> {
        let (grid, dims, dc) = (&self.grid, self.dims, self.coarse_dims);
        let mut coarse = self.coarse.clone();
        if let Some(ok) = allowed {
            // The coarse centre b is the fine centre 2b + 1 (below).
            mask_refused(
                &mut coarse,
                dc,
                |b| grid.apply(b.map(|v| 2.0 * v + 1.0)),
                ok,
            );
        }
        let best = argmax(&coarse, dc);
        if !coarse[best[0] + dc[0] * (best[1] + dc[1] * best[2])].is_finite() {
            return None;
        }
        // Fine: within ±2 voxels of the coarse optimum (whose fine centre is at 2b + 1: the
        // coarse scan voxel b spans fine 2b, 2b + 1, the coarse atlas centre fine −1, 0).
        let guess = best.map(|b| 2 * b as i64 + 1);
        let mut fine = all_scores(&self.m, dims, &self.w, self.atlas.side, Some((guess, 2)));
        if let Some(ok) = allowed {
            mask_refused(&mut fine, dims, |q| grid.apply(q), ok);
        }
        let c = argmax(&fine, dims);
        // Sub-voxel: a parabola through the best score and its neighbours on each axis.
        let at = |q: [usize; 3]| fine[q[0] + dims[0] * (q[1] + dims[1] * q[2])];
        let s = at(c);
        let mut idx = c.map(|v| v as f64);
        for a in 0..3 {
            if c[a] == 0 || c[a] + 1 >= dims[a] {
                continue;
            }
            let (mut l, mut r) = (c, c);
            l[a] -= 1;
            r[a] += 1;
            let (sl, sr) = (at(l), at(r));
            let den = sl - 2.0 * s + sr;
            if sl.is_finite() && sr.is_finite() && den < 0.0 {
                idx[a] += (0.5 * (sl - sr) / den).clamp(-0.5, 0.5);
            }
        }
        Some(AtlasMatch {
            centre: grid.apply(idx),
            score: if self.norm > 0.0 { s / self.norm } else { 0.0 },
        })
    }
}

/// Sets the scores of the lattice centres `allowed` refuses to −∞ (`world` maps an index).
fn mask_refused(
    s: &mut [f64],
    d: [usize; 3],
    world: impl Fn([f64; 3]) -> [f64; 3] + Sync,
    allowed: &(dyn Fn([f64; 3]) -> bool + Sync),
) {
    s.par_iter_mut().enumerate().for_each(|(i, v)| {
        if v.is_finite() && !allowed(world(unflat(i, d).map(|u| u as f64))) {
            *v = f64::NEG_INFINITY;
        }
    });
}

fn unflat(i: usize, d: [usize; 3]) -> [usize; 3] {
    [i % d[0], (i / d[0]) % d[1], i / (d[0] * d[1])]
}

fn argmax(s: &[f64], d: [usize; 3]) -> [usize; 3] {
    let i = s
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(i, _)| i);
    unflat(i, d)
}

/// 2×2×2 mean of a volume (a trailing odd voxel averaged alone).
fn halve(v: &[f32], d: [usize; 3]) -> (Vec<f32>, [usize; 3]) {
    let o = d.map(|n| n.div_ceil(2));
    let mut out = vec![0f32; o[0] * o[1] * o[2]];
    let mut cnt = vec![0f32; out.len()];
    for k in 0..d[2] {
        for j in 0..d[1] {
            for i in 0..d[0] {
                let t = i / 2 + o[0] * (j / 2 + o[1] * (k / 2));
                out[t] += v[i + d[0] * (j + d[1] * k)];
                cnt[t] += 1.0;
            }
        }
    }
    for (x, c) in out.iter_mut().zip(&cnt) {
        *x /= c;
    }
    (out, o)
}

/// [`halve`] of an odd cube of side `s` padded by one zero voxel in front of each axis (an
/// even side, so each coarse voxel pairs fine voxels `2q − 1, 2q`); the fine centre `(s − 1)/2`
/// falls in coarse voxel `(s + 1)/4`, which is the coarse side's `side / 2` that
/// [`all_scores`] takes as the centre. Returns the cube and its side.
fn halve_centred(w: &[f32], s: usize) -> (Vec<f32>, usize) {
    let p = s + 1;
    let mut padded = vec![0f32; p * p * p];
    for k in 0..s {
        for j in 0..s {
            let src = &w[s * (j + s * k)..][..s];
            padded[1 + p * (j + 1 + p * (k + 1))..][..s].copy_from_slice(src);
        }
    }
    let (out, o) = halve(&padded, [p; 3]);
    (out, o[0])
}

/// `S(c)` at every lattice centre `c` (or those within `±r` of `around`; −∞ elsewhere) of the
/// atlas `w` (side `s`, centre voxel `s/2`) against the mask `m` (zero outside).
fn all_scores(
    m: &[f32],
    d: [usize; 3],
    w: &[f32],
    s: usize,
    window: Option<([i64; 3], i64)>,
) -> Vec<f64> {
    let a0 = (s / 2) as i64;
    let n = d[0] * d[1] * d[2];
    (0..n)
        .into_par_iter()
        .map(|ci| {
            let c = unflat(ci, d).map(|v| v as i64);
            if let Some((g, r)) = window
                && (0..3).any(|a| (c[a] - g[a]).abs() > r)
            {
                return f64::NEG_INFINITY;
            }
            let mut acc = 0f64;
            for k in 0..s as i64 {
                let z = c[2] + k - a0;
                if z < 0 || z >= d[2] as i64 {
                    continue;
                }
                for j in 0..s as i64 {
                    let y = c[1] + j - a0;
                    if y < 0 || y >= d[1] as i64 {
                        continue;
                    }
                    // Overlapping x range of this atlas row and the scan row.
                    let x0 = (a0 - c[0]).max(0);
                    let x1 = (d[0] as i64 - c[0] + a0).min(s as i64);
                    if x0 >= x1 {
                        continue;
                    }
                    let wr =
                        &w[(s as i64 * (j + s as i64 * k)) as usize..][x0 as usize..x1 as usize];
                    let mb = (c[0] + x0 - a0) as usize + d[0] * (y as usize + d[1] * z as usize);
                    let mr = &m[mb..mb + wr.len()];
                    acc += f64::from(wr.iter().zip(mr).map(|(a, b)| a * b).sum::<f32>());
                }
            }
            acc
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::crop::{CentreChoice, CropParams, crop};

    /// A 200 × 200 × 160 mm scan (2 mm voxels) of a "heart": a 40 mm ball of blood (LV) with a
    /// 12 mm tube going up and to the right (aorta) whose length varies, placed so that the
    /// heart's reference point is `at`; plus a bright 20 mm ball far off (a distractor of the
    /// blood-pool centroid when `distractor`).
    fn scan(at: [f64; 3], tube_mm: f64, distractor: bool) -> Volume {
        let dims = [100, 100, 80];
        let aff = Affine::scale_translate([2.0; 3], [-100.0, -100.0, -80.0]);
        let mut data = Vec::with_capacity(dims.iter().product());
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let p = aff.apply([i as f64, j as f64, k as f64]);
                    let q = [p[0] - at[0], p[1] - at[1], p[2] - at[2]];
                    let lv = (q[0] + 5.0).hypot(q[1]).hypot(q[2] + 12.0) < 20.0;
                    // Tube axis from (0, 0, 0) along (1, 0, 1)/√2, radius 6 mm.
                    let t = (q[0] + q[2]) / 2f64.sqrt();
                    let r = (q[0] - t / 2f64.sqrt())
                        .hypot(q[1])
                        .hypot(q[2] - t / 2f64.sqrt());
                    let ao = (0.0..tube_mm).contains(&t) && r < 6.0;
                    let far =
                        distractor && (p[0] + 70.0).hypot(p[1] - 60.0).hypot(p[2] - 40.0) < 12.0;
                    data.push(if lv || ao || far { 400.0 } else { 0.0 });
                }
            }
        }
        Volume::new(dims, data, aff).expect("volume")
    }

    fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
        (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
    }

    fn atlas() -> BloodAtlas {
        let p = AutoCentreParams::default();
        let mut b = AtlasBuilder::new(4.0, 31);
        for (k, at) in [[0.0, 0.0, 0.0], [7.0, -3.0, 2.0], [-5.0, 4.0, -6.0]]
            .into_iter()
            .enumerate()
        {
            b.add(&scan(at, 30.0 + 10.0 * k as f64, false), at, &p)
                .expect("add");
        }
        assert_eq!(b.studies(), 3);
        b.finish().expect("atlas")
    }

    #[test]
    fn atlas_finds_the_heart_where_the_blood_pool_centroid_is_pulled_away() {
        let a = atlas();
        assert!(a.prob.iter().all(|v| (0.0..=1.0).contains(v)));
        let p = AutoCentreParams::default();
        for (at, tube) in [([11.0, 6.5, -3.2], 60.0), ([-9.3, -12.0, 8.0], 25.0)] {
            let vol = scan(at, tube, true);
            let m = a.locate(&vol, &p).expect("locate");
            let (pool, choice) = crate::crop::auto_centre(&vol, &p).expect("pool");
            assert!(
                matches!(choice, CentreChoice::BloodPool { .. }),
                "{choice:?}"
            );
            assert!(
                dist(m.centre, at) < 1.5,
                "atlas {:?} vs {at:?} (pool {pool:?})",
                m.centre
            );
            assert!(
                dist(pool, at) > 4.0,
                "the test should pull the centroid away: {pool:?} vs {at:?}"
            );
            assert!(m.score > 0.3 && m.score <= 1.0, "score {}", m.score);
        }
    }

    #[test]
    fn atlas_file_round_trips_and_is_checked() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join(ATLAS_FILE);
        let a = atlas();
        a.write(&path).expect("write");
        let r = AtlasRef::of(&path).expect("ref");
        assert_eq!(BloodAtlas::read(&r).expect("read"), a);

        // A stale digest, a missing file and a non-atlas volume are errors naming the file.
        let stale = AtlasRef {
            blake3: "0".repeat(64),
            ..r.clone()
        };
        let e = BloodAtlas::read(&stale).expect_err("stale").to_string();
        assert!(e.contains(ATLAS_FILE) && e.contains("BLAKE3"), "{e}");
        let gone = AtlasRef {
            path: dir.path().join("nope.nii.gz"),
            ..r.clone()
        };
        assert!(
            BloodAtlas::read(&gone)
                .expect_err("missing")
                .to_string()
                .contains("nope.nii.gz")
        );
        let even = dir.path().join("even.nii.gz");
        crate::write::write_nifti_f32(
            &even,
            [4; 3],
            &[0.5; 64],
            &Affine::scale_translate([4.0; 3], [-6.0; 3]),
        )
        .expect("write");
        let e = BloodAtlas::read(&AtlasRef::of(&even).expect("ref"))
            .expect_err("even")
            .to_string();
        assert!(e.contains("odd cube"), "{e}");
    }

    #[test]
    fn crop_uses_a_configured_atlas() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join(ATLAS_FILE);
        atlas().write(&path).expect("write");
        let at = [11.0, 6.5, -3.2];
        let vol = scan(at, 60.0, true);
        let mut params = CropParams {
            size: 16,
            spacing_mm: 4.0,
            ..CropParams::default()
        };
        params.auto_centre.atlas = Some(AtlasRef::of(&path).expect("ref"));
        // The atlas alone: this scan's 12 mm "aorta" is no ascending aorta for the guide.
        params.auto_centre.aorta.enabled = false;
        let c = crop(&vol, &params).expect("crop");
        let CentreChoice::Atlas {
            from_blood_pool_mm,
            grid_mm,
            ..
        } = c.centre_choice
        else {
            panic!("{:?}", c.centre_choice)
        };
        assert_eq!(grid_mm, 4.0);
        assert!(from_blood_pool_mm > 4.0);
        assert!(dist(c.geometry.centre, at) < 1.5, "{:?}", c.geometry.centre);
        // Without it, the blood-pool centroid; serialised params without an atlas are unchanged.
        params.auto_centre.atlas = None;
        assert!(matches!(
            crop(&vol, &params).expect("crop").centre_choice,
            CentreChoice::BloodPool { .. }
        ));
        assert!(
            !serde_json::to_string(&params)
                .expect("json")
                .contains("atlas")
        );
    }

    /// [`scan`] at the origin plus a free-standing vertical tube of radius 13 mm at
    /// x = 40 mm, z ∈ [−20, 60] (an ascending aorta for the finder).
    fn scan_with_aorta() -> Volume {
        let mut v = scan([0.0; 3], 30.0, false);
        let d = v.dims;
        for k in 0..d[2] {
            for j in 0..d[1] {
                for i in 0..d[0] {
                    let p = v.affine.apply([i as f64, j as f64, k as f64]);
                    if (p[0] - 40.0).hypot(p[1]) < 13.0 && (-20.0..=60.0).contains(&p[2]) {
                        v.data[i + d[0] * (j + d[1] * k)] = 400.0;
                    }
                }
            }
        }
        v
    }

    #[test]
    fn guide_puts_the_template_root_on_the_ascending_aorta() {
        let a = atlas();
        let vol = scan_with_aorta();
        let line = |x: [f64; 3]| (x[0] - 40.0).hypot(x[1]);
        let mut p = AutoCentreParams::default();
        // The template's root where the atlas's optimum (the origin) puts it on the tube:
        // the guide keeps the atlas's centre and names the tube.
        p.aorta.root_offset_mm = [40.0, 0.0, 20.0];
        let g = a.locate_guided(&vol, &p).expect("guided");
        let t = g.tube.as_ref().expect("a tube");
        assert!(
            line(t.bottom) < 2.5 && (t.radius_mm - 13.0).abs() < 2.5,
            "{t:?}"
        );
        assert!(dist(g.centre, g.atlas_alone.centre) < 1.5, "{g:?}");
        assert!(dist(g.centre, [0.0; 3]) < 1.5, "{g:?}");
        // Root 20 mm beside the tube at the atlas's optimum: the centre moves until the root
        // is within the tolerance of the tube's centre line (a lattice step of slack).
        p.aorta.root_offset_mm = [20.0, 0.0, 20.0];
        let g = a.locate_guided(&vol, &p).expect("guided");
        let root = [0, 1, 2].map(|i| g.centre[i] + p.aorta.root_offset_mm[i]);
        assert!(g.tube.is_some(), "{g:?}");
        assert!(line(root) <= p.aorta.tolerance_mm + 2.0, "root {root:?}");
        assert!(dist(g.centre, g.atlas_alone.centre) > 5.0, "{g:?}");
        assert!(g.score < g.atlas_alone.score);
        // No tube wide enough, or the guide off: the atlas alone.
        p.aorta.finder.min_aorta_radius_mm = 30.0;
        let g = a.locate_guided(&vol, &p).expect("guided");
        assert!(g.tube.is_none() && g.candidates == 0 && g.centre == g.atlas_alone.centre);
        p.aorta.finder.min_aorta_radius_mm = 10.0;
        p.aorta.enabled = false;
        let g = a.locate_guided(&vol, &p).expect("guided");
        assert!(g.tube.is_none() && g.centre == g.atlas_alone.centre);
        // The crop records what the guide did and warns when it found nothing.
        p.aorta.enabled = true;
        p.aorta.finder.min_aorta_radius_mm = 30.0;
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join(ATLAS_FILE);
        a.write(&path).expect("write");
        p.atlas = Some(AtlasRef::of(&path).expect("ref"));
        let params = CropParams {
            auto_centre: p,
            ..CropParams::default()
        };
        let c = crop(&vol, &params).expect("crop");
        let CentreChoice::Atlas {
            aorta: Some(rec), ..
        } = c.centre_choice
        else {
            panic!("{:?}", c.centre_choice)
        };
        assert!(rec.tube.is_none() && rec.moved_mm == 0.0, "{rec:?}");
    }

    #[test]
    fn centreline_distance_extends_below_the_lowest_section() {
        let t = Tube {
            bottom: [0.0, 0.0, 0.0],
            top: [0.0, 0.0, 40.0],
            axis: [0.0, 0.0, 1.0],
            radius_mm: 14.0,
            length_mm: 40.0,
            sections: vec![([0.0, 0.0, 0.0], 14.0), ([0.0, 0.0, 40.0], 14.0)],
        };
        assert!((t.distance_to_centreline([3.0, 4.0, 20.0], 25.0) - 5.0).abs() < 1e-9);
        assert!((t.distance_to_centreline([0.0, 0.0, -20.0], 25.0)).abs() < 1e-9);
        assert!((t.distance_to_centreline([0.0, 0.0, -30.0], 25.0) - 5.0).abs() < 1e-9);
        assert!((t.distance_to_centreline([0.0, 0.0, -30.0], 0.0) - 30.0).abs() < 1e-9);
    }
}
