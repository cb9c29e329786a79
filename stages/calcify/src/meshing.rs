//! `ca_mesh`: calcium tets stitched onto the heart surface (DeepCarve §IV-D recipe;
//! calcification-meshing.md §1.3 steps 4–15).
//!
//! 1. Work grid: the CT box around the calcium (+ `margin_mm`), refined `grid_refine` times.
//! 2. Voxelise the heart (voxel centre inside an element), grow it by `heart_margin_mm` and
//!    subtract it from the calcium.
//! 3. Marching tetrahedra → calcium surface; one piece per connected component.
//! 4. Ray casting (rayon, BVH): from every heart surface node near the calcium along its outward
//!    normal; a ray is valid when the first calcium hit is within `[0, ray_max_mm]` and nearer
//!    than the first non-self heart hit.
//! 5. Per component, extension direction `e = -mean(n_i)` over its valid rays; calcium nodes
//!    whose normal is within `align_angle_deg` of `e`, and whose way along `e` to the heart is
//!    at most `extend_slack_mm` longer than the component's shortest, move along `e` to the
//!    heart surface plus `overshoot_mm` (the extension bridges the gap; the space under a
//!    nodule's overhang is blood). The moved surface is voxelised, united with the calcium,
//!    closed (`closing_mm`) and the heart subtracted again.
//! 6. Marching tetrahedra, Taubin smoothing, isotropic remeshing to `target_edge_mm` (splits,
//!    collapses, angle-improving flips, relaxation projected back onto the smoothed surface).
//! 7. The contact face onto the heart: free nodes within `conform_mm` of the heart surface whose
//!    normal faces it are placed on it (0.05 mm outside), filling the `heart_margin_mm` shell
//!    where the calcium touches the heart (done again after the remeshing below).
//!    Stitch, from the heart side so it is one-to-one: a heart surface node whose nearest
//!    calcium point is a contact point (within `merge_mm` of the heart surface), on the facing
//!    sheet and within `max_snap_mm`, is inserted into the calcium surface there (an existing
//!    vertex, an edge split or a triangle split) and that vertex is moved onto it, dragging its
//!    neighbourhood along with a linear fall-off; then a few remeshing rounds with the stitched
//!    vertices fixed, and free nodes that entered the heart are pushed just outside it. If the
//!    TetGen `d` pass finds self-intersections, the smoothed surface and then short snaps
//!    (`merge_mm` only) are tried.
//! 8. Components with fewer than `min_shared_nodes` stitched nodes are dropped (reported).
//! 9. TetGen (`switches`, default `pq1.4YQ`: `Y` keeps the surface, so stitched nodes stay
//!    heart nodes) in a crash-isolated worker.
//! 10. Slivers ([`crate::sliver`]): nodes of tets below `optimise_sj` move to raise their
//!     star's smallest scaled Jacobian (Steiner nodes freely, free surface nodes sliding on the
//!     TetGen input surface, stitched nodes never); tets still below `sliver_sj_min` with two
//!     or three boundary faces are deleted (a surface edge flip or a valence-3 cap) while the
//!     boundary stays a closed 2-manifold; then the nodes are optimised again.
//!
//! # Shared nodes
//! The merged mesh (`heart_ca.vtu`) is the heart mesh, unchanged (same nodes, elements, ids),
//! with calcium nodes appended and a `CA` component of Tet4 elements; stitched calcium nodes
//! *are* heart node indices. `ca.vtu` holds the calcium alone; its `node_id`s are the merged
//! mesh's ids, so a stitched node carries its heart node id.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::time::{Duration, Instant};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tavr_mesh::{ComponentKind, Element, Mesh};
use tavr_tetgen_sys::{TetInput, WorkerCommand};
use tavr_volume::{ReadOptions, read_volume};

use crate::bvh::Bvh;
use crate::error::CalcifyError;
use crate::geom::{
    P, add, dist, dot, normalize, scale, sub, tet_volume, tri_normal, vertex_normals,
};
use crate::grid::{Grid, close, components, fill_cavities, voxelise_surface, voxelise_tets};
use crate::locate::TetLocator;
use crate::march::march;
use crate::remesh::{Surface, insert_targets, pieces, remesh, taubin};
use crate::segment::index_box;

pub const CA_MESH_VERSION: u32 = 4;

/// Parameters of `ca_mesh` (serialised into the cache key).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CaMeshParams {
    /// Work-grid refinement of the CT grid (2 → about 0.35 mm voxels on a 0.7 mm CT).
    pub grid_refine: usize,
    /// Margin of the work box around the calcium (mm).
    pub margin_mm: f64,
    /// Heart voxels are grown by this much before the subtraction (mm). 0.4 mm is one voxel of
    /// the default work grid (0.34–0.37 mm on 0.7 mm CT): the marching surface lies half a
    /// voxel outside the grown heart, so outside the mesh; without it calcium tets overlapped
    /// the heart (10–60 tet centroids inside heart elements per phantom).
    pub heart_margin_mm: f64,
    /// Valid heart→calcium ray distances are in [0, ray_max_mm].
    pub ray_max_mm: f64,
    /// Calcium nodes whose normal is within this angle of the extension direction move.
    pub align_angle_deg: f64,
    /// How far past the heart surface moved nodes go (mm).
    pub overshoot_mm: f64,
    /// Only calcium nodes whose way to the heart (along the extension direction) is at most
    /// this much longer than their component's shortest one move (mm): the extension bridges
    /// the gap between calcium and heart and leaves the space under a nodule's overhang empty.
    pub extend_slack_mm: f64,
    /// Free calcium surface nodes within this distance of the heart surface whose normal faces
    /// it are placed on it (0.05 mm outside), before stitching and again after the remeshing
    /// (mm); 0 turns it off.
    pub conform_mm: f64,
    /// Closing radius after the extension (mm).
    pub closing_mm: f64,
    /// Components with fewer work-grid voxels are dropped before meshing.
    pub min_component_voxels: usize,
    /// Taubin smoothing passes on the marching-tets surface.
    pub smooth_iters: usize,
    /// Target calcium surface edge length (mm).
    pub target_edge_mm: f64,
    /// Remeshing iterations.
    pub remesh_iters: usize,
    /// Contact tolerance: calcium nodes nearer than this to the heart surface are stitched.
    pub merge_mm: f64,
    /// A stitched node moves at most this far onto its heart node (mm).
    pub max_snap_mm: f64,
    /// Remeshing rounds after stitching (stitched nodes fixed).
    pub post_remesh_iters: usize,
    /// A kept component shares at least this many nodes with the heart.
    pub min_shared_nodes: usize,
    /// TetGen switches (no leading `-`).
    pub switches: String,
    /// TetGen worker timeout (s).
    pub timeout_s: f64,
    /// Calcium tets below this scaled Jacobian with two or three boundary faces are deleted
    /// after TetGen (surface edge flips / valence-3 caps, [`crate::sliver`]); 0 turns it off.
    pub sliver_sj_min: f64,
    /// Nodes of calcium tets below this scaled Jacobian are moved to raise their star's
    /// minimum (interior nodes freely, free surface nodes on the surface, stitched nodes
    /// never; [`crate::sliver::optimise_nodes`]); 0 turns it off.
    pub optimise_sj: f64,
    /// Calcium nodes of tets whose centroid lies in a heart element are pushed out along the
    /// heart normal by at most this much (mm) after TetGen.
    pub push_out_mm: f64,
}

impl Default for CaMeshParams {
    fn default() -> Self {
        CaMeshParams {
            grid_refine: 2,
            margin_mm: 4.0,
            heart_margin_mm: 0.4,
            ray_max_mm: 3.0,
            align_angle_deg: 60.0,
            overshoot_mm: 0.5,
            extend_slack_mm: 0.5,
            conform_mm: 0.8,
            closing_mm: 0.4,
            min_component_voxels: 8,
            smooth_iters: 6,
            target_edge_mm: 0.6,
            remesh_iters: 4,
            merge_mm: 0.3,
            max_snap_mm: 1.0,
            post_remesh_iters: 3,
            min_shared_nodes: 3,
            switches: "pq1.4YQ".into(),
            timeout_s: 60.0,
            sliver_sj_min: 0.15,
            optimise_sj: 0.3,
            push_out_mm: 0.4,
        }
    }
}

/// One calcium component after meshing.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CaComponentReport {
    pub kept: bool,
    /// Why it was dropped.
    pub reason: Option<String>,
    pub surface_nodes: usize,
    pub surface_triangles: usize,
    /// Nodes shared with the heart (stitched).
    pub shared_nodes: usize,
    /// Nodes within the contact tolerance that found no free heart node (pushed out instead).
    pub contact_unshared_nodes: usize,
    /// Enclosed volume of the surface (mm³).
    pub volume_mm3: f64,
    pub valid_rays: usize,
    pub moved_nodes: usize,
}

/// `ca_mesh.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct CaMeshSummary {
    pub stage_version: u32,
    pub params: CaMeshParams,
    pub note: Option<String>,
    pub work_grid_dims: [usize; 3],
    pub work_voxel_mm: [f64; 3],
    pub mask_voxels: usize,
    pub mask_volume_mm3: f64,
    /// Calcium voxels left after the first heart subtraction (work grid).
    pub subtracted_voxels: usize,
    pub rays_cast: usize,
    pub valid_rays: usize,
    pub components: Vec<CaComponentReport>,
    pub n_ca_nodes: usize,
    pub n_shared_nodes: usize,
    pub n_ca_tets: usize,
    pub ca_volume_mm3: f64,
    pub min_scaled_jacobian: f64,
    pub n_nonpositive_jacobian: usize,
    /// Calcium tets whose centroid lies inside a heart element.
    pub n_collisions: usize,
    /// Smallest triangle angle of the surface given to TetGen (degrees).
    pub surface_min_angle_deg: f64,
    /// Surfaces tried for TetGen and the `d`-pass verdict of each.
    pub surface_attempts: Vec<String>,
    /// Boundary slivers deleted after TetGen, and what is left below the threshold.
    pub slivers: crate::sliver::SliverReport,
    /// Seconds per step.
    pub timings: BTreeMap<String, f64>,
}

/// Result of [`ca_mesh`].
#[derive(Debug, Clone)]
pub struct CaMeshResult {
    /// The heart mesh with calcium nodes appended and a `CA` component.
    pub merged: Mesh,
    /// The calcium tets alone (node ids = merged-mesh ids).
    pub ca: Mesh,
    pub summary: CaMeshSummary,
}

struct Timer(Instant, BTreeMap<String, f64>);
impl Timer {
    fn lap(&mut self, name: &str) {
        let now = Instant::now();
        self.1
            .insert(name.to_string(), (now - self.0).as_secs_f64());
        self.0 = now;
    }
}

/// Heart surface near the work box: triangles, their nodes, outward node normals.
struct HeartSurface {
    bvh: Bvh,
    /// Heart node index → outward unit normal, for the surface nodes near the box.
    normals: HashMap<u32, P>,
    /// Triangles incident to each surface node (indices into `bvh.tris`).
    incident: HashMap<u32, Vec<u32>>,
}

fn heart_surface(heart: &Mesh, lo: P, hi: P) -> HeartSurface {
    let all = heart.outer_surface(None);
    let near = |p: P| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]);
    let tris: Vec<[u32; 3]> = all
        .into_iter()
        .filter(|t| t.iter().any(|&v| near(heart.nodes[v as usize])))
        .collect();
    let vn = vertex_normals(&heart.nodes, &tris);
    let mut normals = HashMap::new();
    let mut incident: HashMap<u32, Vec<u32>> = HashMap::new();
    for (ti, t) in tris.iter().enumerate() {
        for &v in t {
            normals.insert(v, vn[v as usize]);
            incident.entry(v).or_default().push(ti as u32);
        }
    }
    HeartSurface {
        bvh: Bvh::new(heart.nodes.clone(), tris),
        normals,
        incident,
    }
}

/// Meshes the calcium of `mask` (0/1 on `grid`) against `heart`. `study` labels errors.
pub fn ca_mesh(
    study: &str,
    mask: &[i16],
    grid: &Grid,
    heart: &Mesh,
    params: &CaMeshParams,
    worker: &WorkerCommand,
) -> Result<CaMeshResult, CalcifyError> {
    let mut tm = Timer(Instant::now(), BTreeMap::new());
    let mut s = CaMeshSummary {
        stage_version: CA_MESH_VERSION,
        params: params.clone(),
        min_scaled_jacobian: 1.0,
        ..Default::default()
    };
    let ca_pts: Vec<P> = mask
        .iter()
        .enumerate()
        .filter(|(_, v)| **v > 0)
        .map(|(n, _)| grid.world(grid.ijk(n).map(|x| x as f64)))
        .collect();
    s.mask_voxels = ca_pts.len();
    s.mask_volume_mm3 = ca_pts.len() as f64 * grid.voxel_volume();
    let empty = |mut s: CaMeshSummary, note: String, tm: Timer| {
        s.note = Some(note);
        s.timings = tm.1;
        let mut merged = heart.clone();
        merged.add_component("CA", ComponentKind::Bulk);
        Ok(CaMeshResult {
            merged,
            ca: empty_ca(),
            summary: s,
        })
    };
    let Some((lo, hi)) = index_box(&ca_pts, grid, params.margin_mm) else {
        return empty(s, "no calcium in the mask: empty calcium mesh".into(), tm);
    };

    // 1–2. Work grid, heart voxels, subtraction.
    let g = grid.refined_box(lo, hi, params.grid_refine);
    s.work_grid_dims = g.dims;
    s.work_voxel_mm = g.spacing;
    let ca_f = upsample(mask, grid, &g, lo, params.grid_refine);
    let corners: Vec<P> = (0..8)
        .map(|c| {
            g.world([0, 1, 2].map(|a| {
                if c >> a & 1 == 1 {
                    g.dims[a] as f64
                } else {
                    -1.0
                }
            }))
        })
        .collect();
    let wlo = [0, 1, 2].map(|a| corners.iter().map(|p| p[a]).fold(f64::INFINITY, f64::min));
    let whi = [0, 1, 2].map(|a| {
        corners
            .iter()
            .map(|p| p[a])
            .fold(f64::NEG_INFINITY, f64::max)
    });
    let (tets, _) = heart.tet_split();
    let heart_tets: Vec<[P; 4]> = tets
        .iter()
        .map(|t| t.map(|n| heart.nodes[n as usize]))
        .filter(|t| {
            (0..3).all(|a| {
                t.iter().any(|p| p[a] >= wlo[a] - 1.0) && t.iter().any(|p| p[a] <= whi[a] + 1.0)
            })
        })
        .collect();
    // Conservative heart voxels: centre inside an element, or within `heart_margin_mm` of one,
    // so calcium cannot leak through a thin leaflet between voxel centres.
    let heart_f = crate::grid::dilate(&voxelise_tets(&heart_tets, &g), &g, params.heart_margin_mm);
    let mut rem: Vec<bool> = ca_f.iter().zip(&heart_f).map(|(c, h)| *c && !*h).collect();
    fill_cavities(&mut rem, &g);
    drop_small(&mut rem, &g, params.min_component_voxels);
    s.subtracted_voxels = rem.iter().filter(|b| **b).count();
    tm.lap("subtract");
    if s.subtracted_voxels == 0 {
        return empty(
            s,
            "calcium lies entirely inside the heart mesh: empty calcium mesh".into(),
            tm,
        );
    }
    let hs = heart_surface(heart, sub(wlo, [3.0; 3]), add(whi, [3.0; 3]));
    let locator = TetLocator::new(heart_tets, 2.0);
    tm.lap("heart_surface");

    // 3–5. Surface, rays, extension.
    let (p0, t0) = march(&rem, &g);
    let s0 = Surface {
        points: p0,
        tris: t0,
    };
    let (tri_piece, n_pieces) = pieces(&s0);
    let ca_bvh = Bvh::new(s0.points.clone(), s0.tris.clone());
    let mut heart_nodes: Vec<(u32, P)> = hs.normals.iter().map(|(&v, &n)| (v, n)).collect();
    heart_nodes.sort_unstable_by_key(|h| h.0);
    s.rays_cast = heart_nodes.len();
    let rays: Vec<(u32, P, f64)> = heart_nodes
        .par_iter()
        .filter_map(|&(v, n)| {
            let o = heart.nodes[v as usize];
            let hc = ca_bvh.first_hit(o, n, 0.0, params.ray_max_mm, |_| false)?;
            let inc = hs.incident.get(&v);
            let hh = hs
                .bvh
                .first_hit(o, n, 1e-6, hc.t, |t| inc.is_some_and(|l| l.contains(&t)));
            if hh.is_some() {
                return None; // the heart is hit first
            }
            Some((tri_piece[hc.tri as usize], n, hc.t))
        })
        .collect();
    s.valid_rays = rays.len();
    let mut dir_sum = vec![[0.0; 3]; n_pieces];
    let mut valid_per_piece = vec![0usize; n_pieces];
    for &(k, n, _) in &rays {
        dir_sum[k as usize] = add(dir_sum[k as usize], n);
        valid_per_piece[k as usize] += 1;
    }
    tm.lap("rays");
    let cos_max = params.align_angle_deg.to_radians().cos();
    let mut node_piece = vec![0u32; s0.points.len()];
    for (t, &k) in s0.tris.iter().zip(&tri_piece) {
        for &v in t {
            node_piece[v as usize] = k;
        }
    }
    let m0 = vertex_normals(&s0.points, &s0.tris);
    let mut moved_per_piece = vec![0usize; n_pieces];
    // Distance along its piece's extension direction from each aligned node to the heart.
    let travel: Vec<Option<(P, f64)>> = (0..s0.points.len())
        .into_par_iter()
        .map(|j| {
            let k = node_piece[j] as usize;
            if valid_per_piece[k] == 0 {
                return None;
            }
            let e = normalize(scale(dir_sum[k], -1.0));
            if dot(m0[j], e) < cos_max {
                return None;
            }
            let x = s0.points[j];
            let h = hs
                .bvh
                .first_hit(x, e, 0.0, params.ray_max_mm + params.overshoot_mm, |_| {
                    false
                })?;
            Some((e, h.t))
        })
        .collect();
    // A piece bridges its gap to the heart: the nodes that move are those whose way to the
    // heart is at most `extend_slack_mm` longer than the piece's shortest one, so the space
    // under the overhang of a nodule sitting on the heart (blood, not calcium) stays empty.
    let mut gap = vec![f64::INFINITY; n_pieces];
    for (j, t) in travel.iter().enumerate() {
        if let Some((_, t)) = t {
            let k = node_piece[j] as usize;
            gap[k] = gap[k].min(*t);
        }
    }
    let moved: Vec<Option<P>> = travel
        .iter()
        .enumerate()
        .map(|(j, t)| {
            let (e, t) = (*t)?;
            if t > gap[node_piece[j] as usize] + params.extend_slack_mm {
                return None;
            }
            Some(add(s0.points[j], scale(e, t + params.overshoot_mm)))
        })
        .collect();
    let mut ext_pts = s0.points.clone();
    for (j, m) in moved.iter().enumerate() {
        if let Some(x) = m {
            ext_pts[j] = *x;
            moved_per_piece[node_piece[j] as usize] += 1;
        }
    }
    let ext = voxelise_surface(&ext_pts, &s0.tris, &g);
    let union: Vec<bool> = rem.iter().zip(&ext).map(|(a, b)| *a || *b).collect();
    let closed = close(&union, &g, params.closing_mm);
    let mut fin: Vec<bool> = closed
        .iter()
        .zip(&heart_f)
        .map(|(c, h)| *c && !*h)
        .collect();
    fill_cavities(&mut fin, &g);
    drop_small(&mut fin, &g, params.min_component_voxels);
    tm.lap("extend_close_subtract");

    // 6. Final surface.
    let (p1, t1) = march(&fin, &g);
    let mut s1 = Surface {
        points: p1,
        tris: t1,
    };
    taubin(&mut s1, params.smooth_iters, &[]);
    let reference = Bvh::new(s1.points.clone(), s1.tris.clone());
    let (remeshed, _) = remesh(
        &s1,
        params.target_edge_mm,
        params.remesh_iters,
        &[],
        Some(&reference),
    );
    tm.lap("surface_remesh");
    // Attempts: the remeshed surface, then (if stitching left it self-intersecting, which a
    // TetGen `d` pass in the worker detects) the smoothed marching-tets surface.
    let mut attempts: Vec<String> = Vec::new();
    let (pts, tris, sh) = 'attempts: {
        // Long snaps (up to `max_snap_mm`) bend the surface and may make it touch itself:
        // then short ones (`merge_mm`), which may leave small pieces unstitched.
        for (name, candidate, reach) in [
            ("remeshed", &remeshed, params.max_snap_mm),
            ("smoothed", &s1, params.max_snap_mm),
            ("remeshed, short snaps", &remeshed, params.merge_mm),
            ("smoothed, short snaps", &s1, params.merge_mm),
        ] {
            // 7. Stitch: every heart surface node whose nearest calcium surface point lies within
            // `max_snap_mm` of it and within `merge_mm` of the heart surface (a contact point),
            // on the sheet facing it (a node on the far side of a thin leaflet is near in space
            // but faces the other way), becomes a calcium vertex.
            let targets: Vec<P> = heart_nodes
                .iter()
                .map(|&(v, _)| heart.nodes[v as usize])
                .collect();
            // The contact face onto the heart first, so that the heart nodes under it are
            // contact points to stitch.
            let mut conformed = candidate.clone();
            let free = vec![false; conformed.points.len()];
            conform_to_heart(&mut conformed, &free, &hs, heart, params.conform_mm);
            let candidate = &conformed;
            let (s2, tags) = insert_targets(candidate, &targets, reach, |k, n, q| {
                dot(n, heart_nodes[k].1) < -0.3 && hs.bvh.closest(q, params.merge_mm).is_some()
            });
            let n = s2.points.len();
            let shared: Vec<Option<u32>> = tags
                .iter()
                .map(|t| t.map(|k| heart_nodes[k as usize].0))
                .collect();
            let contact_unshared = vec![false; n];
            let fixed: Vec<bool> = shared.iter().map(|s| s.is_some()).collect();
            // Remesh around the stitched (fixed) nodes: the snaps stretched their triangles.
            let (s3, from) = remesh(
                &s2,
                params.target_edge_mm,
                params.post_remesh_iters,
                &fixed,
                Some(&reference),
            );
            let pick = |v: &[bool]| -> Vec<bool> {
                from.iter()
                    .map(|&o| o != u32::MAX && v[o as usize])
                    .collect()
            };
            let shared: Vec<Option<u32>> = from
                .iter()
                .map(|&o| {
                    if o == u32::MAX {
                        None
                    } else {
                        shared[o as usize]
                    }
                })
                .collect();
            let mut contact_unshared = pick(&contact_unshared);
            let fixed = pick(&fixed);
            let mut s2 = s3;
            let n = s2.points.len();
            let mut vt: Vec<Vec<u32>> = vec![Vec::new(); n];
            for (ti, t) in s2.tris.iter().enumerate() {
                for &v in t {
                    vt[v as usize].push(ti as u32);
                }
            }
            // Push free nodes that touch or entered the heart just outside its surface.
            for j in 0..n {
                if fixed[j] {
                    continue;
                }
                let x = s2.points[j];
                // Only nodes that entered the heart move (flattening every near node onto the
                // surface folds thin calcium).
                if locator.locate(x, false).is_none() {
                    continue;
                }
                if let Some((t, q, _)) = hs.bvh.closest(x, params.max_snap_mm + 1.0) {
                    let tr = hs.bvh.tris[t as usize].map(|v| heart.nodes[v as usize]);
                    let nrm = normalize(tri_normal(tr[0], tr[1], tr[2]));
                    let target = add(q, scale(nrm, 0.05));
                    if moves_ok(&s2, &vt[j], j, target) {
                        s2.points[j] = target;
                        contact_unshared[j] = true;
                    }
                }
            }
            // The contact face onto the heart again: the remeshing moved free nodes.
            for (c, m) in contact_unshared.iter_mut().zip(conform_to_heart(
                &mut s2,
                &fixed,
                &hs,
                heart,
                params.conform_mm,
            )) {
                *c |= m;
            }
            tm.lap("stitch");

            // 8. Components: keep the stitched ones.
            let (tp, np) = pieces(&s2);
            let mut reports: Vec<CaComponentReport> = (0..np)
                .map(|_| CaComponentReport {
                    kept: true,
                    reason: None,
                    surface_nodes: 0,
                    surface_triangles: 0,
                    shared_nodes: 0,
                    contact_unshared_nodes: 0,
                    volume_mm3: 0.0,
                    valid_rays: 0,
                    moved_nodes: 0,
                })
                .collect();
            let mut piece_of_node = vec![u32::MAX; n];
            for (t, &k) in s2.tris.iter().zip(&tp) {
                let r = &mut reports[k as usize];
                r.surface_triangles += 1;
                let [a, b, c] = t.map(|v| s2.points[v as usize]);
                r.volume_mm3 += dot(a, crate::geom::cross(b, c)) / 6.0;
                for &v in t {
                    piece_of_node[v as usize] = k;
                }
            }
            for j in 0..n {
                let k = piece_of_node[j];
                if k == u32::MAX {
                    continue;
                }
                let r = &mut reports[k as usize];
                r.surface_nodes += 1;
                r.shared_nodes += usize::from(shared[j].is_some());
                r.contact_unshared_nodes += usize::from(contact_unshared[j] && shared[j].is_none());
            }
            // Ray statistics by initial piece, attributed to the final piece containing its centroid.
            let s2_bvh = Bvh::new(s2.points.clone(), s2.tris.clone());
            for (k0, c) in piece_centroids(&s0, &tri_piece, n_pieces)
                .into_iter()
                .enumerate()
            {
                if let Some((t, _, _)) = s2_bvh.closest(c, 50.0) {
                    let r = &mut reports[tp[t as usize] as usize];
                    r.valid_rays += valid_per_piece[k0];
                    r.moved_nodes += moved_per_piece[k0];
                }
            }
            for r in &mut reports {
                if r.shared_nodes < params.min_shared_nodes {
                    r.kept = false;
                    r.reason = Some(format!(
                        "unstitched: {} nodes shared with the heart (< {})",
                        r.shared_nodes, params.min_shared_nodes
                    ));
                } else if r.surface_triangles < 4 || r.volume_mm3 <= 0.0 {
                    r.kept = false;
                    r.reason = Some("degenerate surface".into());
                }
            }
            let keep_tris = s2
                .tris
                .iter()
                .zip(&tp)
                .filter(|(_, k)| reports[**k as usize].kept)
                .map(|(t, _)| *t);
            // Compact, remembering each kept node's heart node.
            let mut map = vec![u32::MAX; n];
            let mut pts = Vec::new();
            let mut sh = Vec::new();
            let tris: Vec<[u32; 3]> = keep_tris
                .map(|t| {
                    t.map(|v| {
                        if map[v as usize] == u32::MAX {
                            map[v as usize] = pts.len() as u32;
                            pts.push(s2.points[v as usize]);
                            sh.push(shared[v as usize]);
                        }
                        map[v as usize]
                    })
                })
                .collect();
            s.components = reports;
            if tris.is_empty() {
                s.timings = tm.1;
                let note =
                    "no calcium component could be stitched to the heart: empty calcium mesh"
                        .to_string();
                return empty(s, note, Timer(Instant::now(), BTreeMap::new())).map(
                    |mut r: CaMeshResult| {
                        r.summary.timings = std::mem::take(&mut r.summary.timings);
                        r
                    },
                );
            }
            let rep = tavr_tetgen_sys::check_surface(&TetInput {
                points: pts.clone(),
                triangles: tris.clone(),
                ..Default::default()
            });
            if !rep.is_valid() {
                attempts.push(format!(
                    "{name}: {} open edges, {} non-manifold edges, {} degenerate triangles",
                    rep.open_edges, rep.nonmanifold_edges, rep.degenerate_triangles
                ));
                continue;
            }
            let input = TetInput {
                points: pts.clone(),
                triangles: tris.clone(),
                ..Default::default()
            };
            let d = tavr_tetgen_sys::tetrahedralize_unchecked(
                study,
                &input,
                "pdQ",
                worker,
                Duration::from_secs_f64(params.timeout_s.max(0.1)),
            )?;
            if d.faces.is_empty() {
                attempts.push(format!("{name}: clean"));
                break 'attempts (pts, tris, sh);
            }
            attempts.push(format!("{name}: {} self-intersecting faces", d.faces.len()));
        }
        return Err(CalcifyError::BadSurface {
            study: study.into(),
            what: attempts.join("; "),
        });
    };
    s.surface_attempts = attempts;
    s.surface_min_angle_deg = min_angle_deg(&pts, &tris);
    tm.lap("clean");

    // 9. TetGen.
    let input = TetInput {
        points: pts.clone(),
        triangles: tris,
        ..Default::default()
    };
    let mut tet = tavr_tetgen_sys::tetrahedralize(
        study,
        &input,
        &params.switches,
        worker,
        Duration::from_secs_f64(params.timeout_s.max(0.1)),
    )?;
    tm.lap("tetgen");
    let protected: Vec<bool> = (0..tet.points.len())
        .map(|i| sh.get(i).is_some_and(|s| s.is_some()))
        .collect();
    if params.optimise_sj > 0.0 {
        use crate::sliver::NodeFreedom;
        let freedom: Vec<NodeFreedom> = (0..tet.points.len())
            .map(|i| {
                if protected[i] {
                    NodeFreedom::Fixed
                } else if i < tet.n_input_points {
                    NodeFreedom::Surface
                } else {
                    NodeFreedom::Interior
                }
            })
            .collect();
        let reference = Bvh::new(pts.clone(), input.triangles.clone());
        s.slivers.node_moves = crate::sliver::optimise_nodes(
            &mut tet.points,
            &tet.tets,
            &freedom,
            &reference,
            params.optimise_sj,
            8,
        );
        if params.sliver_sj_min > 0.0 {
            let moves = s.slivers.node_moves;
            s.slivers = crate::sliver::remove_boundary_slivers(
                &tet.points,
                &mut tet.tets,
                &protected,
                params.sliver_sj_min,
            );
            s.slivers.node_moves = moves
                + crate::sliver::optimise_nodes(
                    &mut tet.points,
                    &tet.tets,
                    &freedom,
                    &reference,
                    params.optimise_sj,
                    4,
                );
        }
    } else if params.sliver_sj_min > 0.0 {
        s.slivers = crate::sliver::remove_boundary_slivers(
            &tet.points,
            &mut tet.tets,
            &protected,
            params.sliver_sj_min,
        );
    }
    // Collisions: free calcium nodes of tets whose centroid is inside a heart element move
    // out along the heart normal (stitched nodes stay; stars stay above the sliver bound).
    {
        let fixed: Vec<bool> = (0..tet.points.len()).map(|i| protected[i]).collect();
        let (moves, _) = crate::sliver::push_out_of(
            &mut tet.points,
            &tet.tets,
            &fixed,
            |p| locator.locate(p, true).is_some(),
            |p| {
                let (t, q, _) = hs.bvh.closest(p, params.max_snap_mm + 1.0)?;
                let tr = hs.bvh.tris[t as usize].map(|v| heart.nodes[v as usize]);
                Some((q, normalize(tri_normal(tr[0], tr[1], tr[2]))))
            },
            params.push_out_mm,
            params.sliver_sj_min.max(0.1),
        );
        s.slivers.push_out_moves = moves;
    }
    tm.lap("collisions");
    let mut used = vec![false; tet.points.len()];
    for t in &tet.tets {
        for &v in t {
            used[v as usize] = true;
        }
    }
    tm.lap("slivers");

    // Outputs.
    let mut merged = heart.clone();
    let ca_comp = merged.add_component("CA", ComponentKind::Bulk);
    let max_id = heart.node_ids.iter().copied().max().unwrap_or(0);
    let mut node_of: Vec<u32> = Vec::with_capacity(tet.points.len());
    for (i, p) in tet.points.iter().enumerate() {
        if !used[i] {
            node_of.push(u32::MAX); // dropped with a sliver cap
        } else if let Some(Some(h)) = sh.get(i) {
            node_of.push(*h);
        } else {
            let id = max_id + 1 + (merged.nodes.len() - heart.nodes.len()) as u64;
            merged.nodes.push(*p);
            merged.node_ids.push(id);
            node_of.push((merged.nodes.len() - 1) as u32);
        }
    }
    let max_eid = heart.element_ids.iter().copied().max().unwrap_or(0);
    for t in &tet.tets {
        let mut e = t.map(|v| node_of[v as usize]);
        let x = e.map(|v| merged.nodes[v as usize]);
        if tet_volume(x[0], x[1], x[2], x[3]) < 0.0 {
            e.swap(0, 1);
        }
        merged.elements.push(Element::tet(e));
        merged
            .element_ids
            .push(max_eid + 1 + (merged.elements.len() - heart.elements.len() - 1) as u64);
        merged.element_component.push(ca_comp);
    }
    let contact: Vec<u32> = {
        let mut v: Vec<u32> = sh.iter().flatten().copied().collect();
        v.sort_unstable();
        v
    };
    merged
        .node_sets
        .insert("CA_CONTACT".into(), contact.clone());
    let ca = extract_component(&merged, ca_comp);

    s.n_ca_nodes = ca.nodes.len();
    s.n_shared_nodes = contact.len();
    s.n_ca_tets = ca.elements.len();
    let q = tavr_mesh::quality::summary(&ca);
    s.min_scaled_jacobian = q.min_scaled_jacobian();
    s.n_nonpositive_jacobian = q.n_nonpositive();
    s.ca_volume_mm3 = q.all.total_volume;
    s.n_collisions = ca
        .elements
        .par_iter()
        .filter(|e| {
            let x = e
                .nodes()
                .iter()
                .map(|&v| ca.nodes[v as usize])
                .collect::<Vec<_>>();
            let c = [0, 1, 2].map(|a| x.iter().map(|p| p[a]).sum::<f64>() / 4.0);
            locator.locate(c, true).is_some()
        })
        .count();
    tm.lap("outputs");
    s.timings = tm.1;
    Ok(CaMeshResult {
        merged,
        ca,
        summary: s,
    })
}

fn empty_ca() -> Mesh {
    let mut m = Mesh::new();
    m.add_component("CA", ComponentKind::Bulk);
    m
}

/// The elements of one component as their own mesh (node ids kept).
pub fn extract_component(m: &Mesh, comp: u16) -> Mesh {
    let mut out = Mesh::new();
    let c = out.add_component(
        &m.components[comp as usize].name,
        m.components[comp as usize].kind,
    );
    let mut map: HashMap<u32, u32> = HashMap::new();
    for e in m.component_elements(comp) {
        let el = &m.elements[e as usize];
        let nodes: Vec<u32> = el
            .nodes()
            .iter()
            .map(|&v| {
                *map.entry(v).or_insert_with(|| {
                    out.nodes.push(m.nodes[v as usize]);
                    out.node_ids.push(m.node_ids[v as usize]);
                    (out.nodes.len() - 1) as u32
                })
            })
            .collect();
        out.elements.push(Element::new(el.kind, &nodes));
        out.element_ids.push(m.element_ids[e as usize]);
        out.element_component.push(c);
    }
    out
}

/// The contact face onto the heart: free nodes within `reach` of the heart surface whose normal
/// faces it go onto it (0.05 mm outside), so the calcium fills the `heart_margin_mm` shell that
/// the subtraction left empty where it touches the heart. A few passes: a node whose move would
/// flip a triangle may go once its neighbours went. Returns which nodes moved.
fn conform_to_heart(
    s: &mut Surface,
    fixed: &[bool],
    hs: &HeartSurface,
    heart: &Mesh,
    reach: f64,
) -> Vec<bool> {
    let n = s.points.len();
    let mut moved = vec![false; n];
    if reach <= 0.0 {
        return moved;
    }
    let mut vt: Vec<Vec<u32>> = vec![Vec::new(); n];
    for (ti, t) in s.tris.iter().enumerate() {
        for &v in t {
            vt[v as usize].push(ti as u32);
        }
    }
    for _ in 0..3 {
        let vn = vertex_normals(&s.points, &s.tris);
        for j in 0..n {
            if fixed[j] {
                continue;
            }
            let x = s.points[j];
            let Some((t, q, _)) = hs.bvh.closest(x, reach) else {
                continue;
            };
            let tr = hs.bvh.tris[t as usize].map(|v| heart.nodes[v as usize]);
            let nrm = normalize(tri_normal(tr[0], tr[1], tr[2]));
            if dot(vn[j], nrm) > -0.5 {
                continue;
            }
            let target = add(q, scale(nrm, 0.05));
            if dist(x, target) > 1e-3 && moves_ok(s, &vt[j], j, target) {
                s.points[j] = target;
                moved[j] = true;
            }
        }
    }
    moved
}

/// Would moving node `j` to `x` keep its triangles non-degenerate and unflipped?
fn moves_ok(s: &Surface, tris: &[u32], j: usize, x: P) -> bool {
    tris.iter().all(|&t| {
        let tr = s.tris[t as usize];
        let before = tri_normal(
            s.points[tr[0] as usize],
            s.points[tr[1] as usize],
            s.points[tr[2] as usize],
        );
        let p = tr.map(|v| {
            if v as usize == j {
                x
            } else {
                s.points[v as usize]
            }
        });
        let after = tri_normal(p[0], p[1], p[2]);
        let (lb, la) = (crate::geom::norm(before), crate::geom::norm(after));
        la > 1e-4 && lb > 0.0 && dot(before, after) / (lb * la) > 0.3
    })
}

/// Smallest corner angle over the triangles (degrees; 60 for an empty list).
fn min_angle_deg(p: &[P], tris: &[[u32; 3]]) -> f64 {
    let mut m = 60.0f64;
    for t in tris {
        for k in 0..3 {
            let a = p[t[k] as usize];
            let u = sub(p[t[(k + 1) % 3] as usize], a);
            let v = sub(p[t[(k + 2) % 3] as usize], a);
            let c = dot(u, v) / (crate::geom::norm(u) * crate::geom::norm(v)).max(1e-300);
            m = m.min(c.clamp(-1.0, 1.0).acos().to_degrees());
        }
    }
    m
}

/// Mean triangle-corner position of each of the `n` pieces (`tp`: piece per triangle).
fn piece_centroids(s: &Surface, tp: &[u32], n: usize) -> Vec<P> {
    let mut c = vec![[0.0; 3]; n];
    let mut w = vec![0.0f64; n];
    for (t, &k) in s.tris.iter().zip(tp) {
        for &v in t {
            c[k as usize] = add(c[k as usize], s.points[v as usize]);
            w[k as usize] += 1.0;
        }
    }
    c.iter()
        .zip(&w)
        .map(|(c, w)| scale(*c, 1.0 / w.max(1.0)))
        .collect()
}

fn drop_small(mask: &mut [bool], g: &Grid, min: usize) {
    let (label, sizes) = components(mask, g);
    for (m, l) in mask.iter_mut().zip(label) {
        if l > 0 && sizes[l as usize - 1] < min {
            *m = false;
        }
    }
}

/// Work-grid calcium: trilinear interpolation of the 0/1 CT mask ≥ 0.5.
fn upsample(mask: &[i16], ct: &Grid, g: &Grid, lo: [usize; 3], r: usize) -> Vec<bool> {
    let r = r.max(1) as f64;
    let at = |i: i64, j: i64, k: i64| -> f64 {
        if i < 0
            || j < 0
            || k < 0
            || i >= ct.dims[0] as i64
            || j >= ct.dims[1] as i64
            || k >= ct.dims[2] as i64
        {
            return 0.0;
        }
        f64::from(u8::from(
            mask[ct.idx(i as usize, j as usize, k as usize)] > 0,
        ))
    };
    (0..g.len())
        .into_par_iter()
        .map(|n| {
            let f = g.ijk(n);
            let c = [0, 1, 2].map(|a| lo[a] as f64 + (f[a] as f64 + 0.5) / r - 0.5);
            let b = c.map(|x| x.floor());
            let w = [0, 1, 2].map(|a| c[a] - b[a]);
            let mut v = 0.0;
            for corner in 0..8 {
                let d = [corner & 1, (corner >> 1) & 1, (corner >> 2) & 1];
                let wt: f64 = (0..3)
                    .map(|a| if d[a] == 1 { w[a] } else { 1.0 - w[a] })
                    .product();
                if wt > 0.0 {
                    v += wt
                        * at(
                            b[0] as i64 + d[0] as i64,
                            b[1] as i64 + d[1] as i64,
                            b[2] as i64 + d[2] as i64,
                        );
                }
            }
            v >= 0.5
        })
        .collect()
}

/// The `ca_mesh` stage: reads the heart mesh and `ca_mask_dir/ca_mask.nii.gz`, writes
/// `out_dir/heart_ca.vtu` (merged), `out_dir/ca.vtu` (calcium only) and `out_dir/ca_mesh.json`,
/// each atomically. A study without calcium gets an empty `CA` component and a note.
pub fn ca_mesh_stage(
    study: &str,
    heart_vtu: &Path,
    ca_mask_dir: &Path,
    params: &CaMeshParams,
    worker: &WorkerCommand,
    out_dir: &Path,
) -> Result<CaMeshSummary, CalcifyError> {
    let heart = tavr_mesh::vtu::read_vtu(heart_vtu).map_err(|source| CalcifyError::ReadMesh {
        path: heart_vtu.into(),
        source,
    })?;
    let mp = ca_mask_dir.join("ca_mask.nii.gz");
    let vol =
        read_volume(&mp, &ReadOptions::default()).map_err(|source| CalcifyError::ReadVolume {
            path: mp.clone(),
            source,
        })?;
    let grid = Grid::new(vol.dims, vol.affine)
        .ok_or_else(|| CalcifyError::SingularAffine { path: mp.clone() })?;
    let mask: Vec<i16> = vol.data.iter().map(|&v| i16::from(v > 0.5)).collect();
    let r = ca_mesh(study, &mask, &grid, &heart, params, worker)?;
    std::fs::create_dir_all(out_dir).map_err(|e| CalcifyError::Write {
        path: out_dir.into(),
        source: Box::new(e),
    })?;
    for (name, m) in [("heart_ca.vtu", &r.merged), ("ca.vtu", &r.ca)] {
        let p = out_dir.join(name);
        tavr_mesh::vtu::write_vtu(m, &p, &[]).map_err(|e| CalcifyError::Write {
            path: p.clone(),
            source: Box::new(e),
        })?;
    }
    let jp = out_dir.join("ca_mesh.json");
    tavr_volume::write::write_json_atomic(&jp, &r.summary).map_err(|e| CalcifyError::Write {
        path: jp.clone(),
        source: Box::new(e),
    })?;
    Ok(r.summary)
}
