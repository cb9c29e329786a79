//! `ca_mesh`: calcium tets stitched onto the heart surface (the calcification meshing recipe of
//! Pak et al., IEEE TMI 2024, §IV-D, from the collision removal to TetGen).
//!
//! 1. Work grid (`work_grid`): the CT box around the calcium (+ `margin_mm`), refined `grid_refine`
//!    times.
//! 2. Voxelise the heart (`subtract_heart`; voxel centre inside an element), grow it by
//!    `heart_margin_mm` and subtract it from the calcium.
//! 3. Marching tetrahedra → calcium surface; one piece per connected component (`first_surface`).
//! 4. Ray casting (`cast_rays`; rayon, BVH): from every heart surface node near the calcium along
//!    its outward normal; a ray is valid when the first calcium hit is within `[0, ray_max_mm]` and
//!    nearer than the first non-self heart hit.
//! 5. Extension (`extend`). Per component, extension direction `e = -mean(n_i)` over its valid
//!    rays; calcium nodes whose normal is within `align_angle_deg` of `e`, and whose way along `e`
//!    to the heart is at most `extend_slack_mm` longer than the component's shortest, move along
//!    `e` to the heart surface plus `overshoot_mm` (the extension bridges the gap; the space under
//!    a nodule's overhang is blood). The moved surface is voxelised, united with the calcium,
//!    closed (`closing_mm`) and the heart subtracted again.
//! 6. Marching tetrahedra and Taubin smoothing (`final_surface`); the surface is split into pieces,
//!    one per connected component of the final calcium in the marching tetrahedra's own
//!    connectivity ([`crate::grid::marching_components`]: each is bounded by one closed sheet).
//!    Heart surface nodes are shared out once among the pieces (`share_heart_nodes`), each to the
//!    piece nearest to it, so no heart node can be stitched into two pieces whatever strategy each
//!    piece ends up with.
//! 7. Per piece (`mesh_pieces`, `mesh_piece`), strategies in order (`strategies`): the surface
//!    remeshed to `target_edge_mm` (splits, collapses, angle-improving flips, relaxation projected
//!    back onto the smoothed surface), the smoothed surface, both again with short snaps
//!    (`merge_mm` only), then the surface remeshed to `retry_target_edge_mm` and one smoothed
//!    `retry_smooth_iters` times, each with long and short snaps. For each: the contact face onto
//!    the heart (free nodes within `conform_mm` of the heart surface whose normal faces it are
//!    placed on it, 0.05 mm outside, filling the `heart_margin_mm` shell where the calcium touches
//!    the heart; done again after the remeshing below); stitching, from the heart side so it is
//!    one-to-one: a heart surface node of the piece whose nearest calcium point is a contact point
//!    (within `merge_mm` of the heart surface), on the facing sheet and within the snap reach, is
//!    inserted into the calcium surface there (an existing vertex, an edge split or a triangle
//!    split) and that vertex is moved onto it, dragging its neighbourhood along with a linear
//!    fall-off (`stitch`); then a few remeshing rounds with the stitched vertices fixed, and free
//!    nodes that entered the heart are pushed just outside it.
//! 8. The strategy fails if a sheet has fewer than `min_shared_nodes` stitched nodes, the surface
//!    is not a closed 2-manifold, or the TetGen `d` pass finds self-intersections; else TetGen
//!    (`switches`, default `pq1.4YQ`: `Y` keeps the surface, so stitched nodes stay heart nodes;
//!    then `fallback_switches`, `pYQ`) meshes it in a crash-isolated worker, or the strategy fails
//!    with TetGen's refusal, crash or timeout. A piece no strategy meshes is left out:
//!    `dropped_pieces` in the summary lists it (index, volume, voxels, centroid, each strategy's
//!    reason) and the study goes on. The study fails only when the cause is not a piece: unreadable
//!    inputs, a worker that cannot start or write its files, invalid switches, or a worker that
//!    crashes on a unit cube as well (so the worker, not the surface, is broken). The meshed pieces
//!    together get a `d` pass too (`drop_crossing_pieces`); of pieces that cross each other the
//!    smallest is left out until none do.
//! 9. The pieces' tets are put in one mesh (`join_pieces`).
//! 10. Slivers (`remove_slivers`, [`crate::sliver`]): nodes of tets below `optimise_sj` move to
//!     raise their star's smallest scaled Jacobian (Steiner nodes freely, free surface nodes
//!     sliding on the TetGen input surface, stitched nodes never); tets still below `sliver_sj_min`
//!     with two or three boundary faces are deleted (a surface edge flip or a valence-3 cap) while
//!     the boundary stays a closed 2-manifold; then the nodes are optimised again. Free calcium
//!     nodes of tets whose centroid lies in a heart element are then pushed out along the heart
//!     normal, by at most `push_out_mm` (`push_out_collisions`).
//!
//! The outputs: `merge_into_heart` and `summarise_ca`.
//!
//! # Shared nodes
//! The merged mesh (`heart_ca.vtu`) is the heart mesh, unchanged (same nodes, elements, ids),
//! with calcium nodes appended and a `CA` component of Tet4 elements; stitched calcium nodes
//! *are* heart node indices. `ca.vtu` holds the calcium alone; its `node_id`s are the merged
//! mesh's ids, so a stitched node carries its heart node id.

use std::collections::{BTreeMap, HashMap};
use std::time::{Duration, Instant};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tavr_mesh::{ComponentKind, Element, Mesh};
use tavr_tetgen_sys::{TetInput, TetgenError, WorkerCommand};

use crate::bvh::Bvh;
use crate::error::CalcifyError;
use crate::geom::{
    P, add, dist, dot, normalize, scale, sub, tet_volume, tri_normal, vertex_normals,
};
use crate::grid::{
    Grid, close, components, fill_cavities, marching_components, voxelise_surface, voxelise_tets,
};
use crate::locate::TetLocator;
use crate::march::{march, march_with_inside};
use crate::remesh::{Surface, compact, insert_targets, pieces, remesh, taubin};
use crate::segment::index_box;

/// Version of the calcium meshing (part of the cache key with the params).
pub const CA_MESH_VERSION: u32 = 5;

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
    /// TetGen switches tried on a piece whose clean surface `switches` could not mesh (TetGen
    /// refused, crashed or timed out); empty turns it off. `pYQ`: no quality bound, so no
    /// Steiner points that a small feature can make fail; `Y` still keeps the surface.
    pub fallback_switches: String,
    /// A piece no earlier strategy meshed is remeshed to this target edge length (mm) and tried
    /// again; 0 turns it off.
    pub retry_target_edge_mm: f64,
    /// A piece no earlier strategy meshed is smoothed with this many Taubin passes (instead of
    /// `smooth_iters`), remeshed and tried again; ≤ `smooth_iters` turns it off.
    pub retry_smooth_iters: usize,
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
            fallback_switches: "pYQ".into(),
            retry_target_edge_mm: 1.0,
            retry_smooth_iters: 24,
            timeout_s: 60.0,
            sliver_sj_min: 0.15,
            optimise_sj: 0.3,
            push_out_mm: 0.4,
        }
    }
}

/// One calcium piece (a connected component of the final calcium mask in the marching
/// tetrahedra's connectivity, [`crate::grid::marching_components`]) after meshing.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct CaComponentReport {
    /// Piece index (components in voxel scan order of the work grid).
    pub index: usize,
    pub kept: bool,
    /// Why it was dropped.
    pub reason: Option<String>,
    /// The strategy that meshed it.
    pub strategy: Option<String>,
    /// Every strategy tried, in order, with its outcome.
    pub attempts: Vec<String>,
    /// Voxels of the piece on the work grid (the CT grid refined `grid_refine` times).
    pub work_voxels: usize,
    /// `work_voxels` × the work voxel volume (mm³).
    pub voxel_volume_mm3: f64,
    /// Mean of its voxel centres (world RAS mm).
    pub centroid_ras_mm: [f64; 3],
    pub surface_nodes: usize,
    pub surface_triangles: usize,
    /// Nodes shared with the heart (stitched).
    pub shared_nodes: usize,
    /// Nodes within the contact tolerance that found no free heart node (pushed out instead).
    pub contact_unshared_nodes: usize,
    /// Enclosed volume of the surface (mm³; of the last strategy tried).
    pub volume_mm3: f64,
    pub valid_rays: usize,
    pub moved_nodes: usize,
}

/// A piece left out of the mesh because no strategy meshed it (`ca_mesh.json`
/// `dropped_pieces`).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct DroppedPiece {
    /// Its index in `components`.
    pub index: usize,
    /// Its voxels on the work grid × the work voxel volume (mm³).
    pub volume_mm3: f64,
    /// Its voxels on the work grid (the CT grid refined `grid_refine` times).
    pub work_voxels: usize,
    /// Mean of its voxel centres (world RAS mm).
    pub centroid_ras_mm: [f64; 3],
    /// Each strategy tried and why it failed, in order.
    pub reasons: Vec<String>,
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
    /// Pieces left out of the mesh (the study goes on without them).
    pub dropped_pieces: Vec<DroppedPiece>,
    /// Sum of their `volume_mm3` (mm³).
    pub dropped_volume_mm3: f64,
    pub n_ca_nodes: usize,
    pub n_shared_nodes: usize,
    pub n_ca_tets: usize,
    pub ca_volume_mm3: f64,
    pub min_scaled_jacobian: f64,
    pub n_nonpositive_jacobian: usize,
    /// Calcium tets whose centroid lies inside a heart element.
    pub n_collisions: usize,
    /// Smallest triangle angle of the surfaces given to TetGen (degrees).
    pub surface_min_angle_deg: f64,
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
        *self.1.entry(name.to_string()).or_default() += (now - self.0).as_secs_f64();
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
///
/// The steps of the module docs, one (private) function each: `work_grid` (1), `subtract_heart`
/// (2), `first_surface` (3), `cast_rays` (4), `extend` (5), `final_surface` and
/// `share_heart_nodes` (6), `mesh_pieces` (7–8, per piece `mesh_piece`), `drop_crossing_pieces`
/// (8, the pieces together), `join_pieces` (9), `remove_slivers` and `push_out_collisions` (10),
/// then `merge_into_heart` and `summarise_ca` for the outputs.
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
    let ca_pts = mask_points(mask, grid);
    s.mask_voxels = ca_pts.len();
    s.mask_volume_mm3 = ca_pts.len() as f64 * grid.voxel_volume();
    let Some((lo, hi)) = index_box(&ca_pts, grid, params.margin_mm) else {
        let note = "no calcium in the mask: empty calcium mesh".into();
        return Ok(empty_result(heart, s, note, tm));
    };

    // 1–2. Work grid, heart voxels, subtraction.
    let (g, wlo, whi) = work_grid(grid, lo, hi, params.grid_refine);
    s.work_grid_dims = g.dims;
    s.work_voxel_mm = g.spacing;
    let subtracted = subtract_heart(mask, grid, &g, lo, (wlo, whi), heart, params);
    s.subtracted_voxels = subtracted.rem.iter().filter(|b| **b).count();
    tm.lap("subtract");
    if s.subtracted_voxels == 0 {
        let note = "calcium lies entirely inside the heart mesh: empty calcium mesh".into();
        return Ok(empty_result(heart, s, note, tm));
    }
    let Subtracted {
        rem,
        heart_f,
        heart_tets,
    } = subtracted;
    let hs = heart_surface(heart, sub(wlo, [3.0; 3]), add(whi, [3.0; 3]));
    let locator = TetLocator::new(heart_tets, 2.0);
    tm.lap("heart_surface");

    // 3–5. Surface, rays, extension.
    let first = first_surface(&rem, &g);
    let mut heart_nodes: Vec<(u32, P)> = hs.normals.iter().map(|(&v, &n)| (v, n)).collect();
    heart_nodes.sort_unstable_by_key(|h| h.0);
    s.rays_cast = heart_nodes.len();
    let rays = cast_rays(heart, &hs, &heart_nodes, &first, params.ray_max_mm);
    s.valid_rays = rays.valid;
    tm.lap("rays");
    let (fin, moved_per_piece) = extend(&first, &rays, &hs, &rem, &heart_f, &g, params);
    tm.lap("extend_close_subtract");

    // 6. Final surface, one piece per connected component of the final calcium in the marching
    // tetrahedra's own connectivity, so that each piece is bounded by one closed sheet.
    let fs = final_surface(&fin, &g, params.smooth_iters);
    let shares = share_heart_nodes(
        &fs,
        heart,
        &heart_nodes,
        &first,
        &rays.valid_per_piece,
        &moved_per_piece,
        params,
    );
    tm.lap("surface_remesh");

    // 7–9 per piece: the strategies of [`strategies`] in order, each stitched, checked (closed
    // 2-manifold, every sheet stitched, TetGen `d` pass) and given to TetGen; a piece no
    // strategy meshes is left out and listed in `dropped_pieces`.
    let mut cx = PieceContext {
        study,
        params,
        heart,
        hs: &hs,
        locator: &locator,
        heart_nodes: &heart_nodes,
        worker,
        worker_proven: false,
    };
    let mut meshed = mesh_pieces(&mut cx, &fs, &shares, &g, &mut s.components, &mut tm)?;
    drop_crossing_pieces(&mut cx, &mut meshed, &mut s.components)?;
    list_dropped(&mut s);
    if meshed.is_empty() {
        let note = format!(
            "no calcium piece could be meshed and stitched to the heart: {} piece(s), {:.1} mm³, left out (dropped_pieces); empty calcium mesh",
            s.dropped_pieces.len(),
            s.dropped_volume_mm3
        );
        return Ok(empty_result(heart, s, note, tm));
    }
    let (input, _) = union_surface(&meshed);
    s.surface_min_angle_deg = min_angle_deg(&input.points, &input.triangles);
    // 9. The pieces' tets in one mesh.
    let Joined {
        mut tet,
        sh,
        freedom,
    } = join_pieces(&meshed);
    tm.lap("clean");

    // 10. Slivers, then collisions.
    let protected: Vec<bool> = sh.iter().map(Option::is_some).collect();
    remove_slivers(
        &mut tet,
        &freedom,
        &protected,
        input,
        params,
        &mut s.slivers,
    );
    s.slivers.push_out_moves =
        push_out_collisions(&mut tet, &protected, &locator, &hs, heart, params);
    tm.lap("collisions");
    let mut used = vec![false; tet.points.len()];
    for t in &tet.tets {
        for &v in t {
            used[v as usize] = true;
        }
    }
    tm.lap("slivers");

    // Outputs.
    let (merged, ca_comp, contact) = merge_into_heart(heart, &tet, &sh, &used);
    let ca = extract_component(&merged, ca_comp);
    summarise_ca(&mut s, &ca, &contact, &locator);
    tm.lap("outputs");
    s.timings = tm.1;
    Ok(CaMeshResult {
        merged,
        ca,
        summary: s,
    })
}

/// The world centres of the mask's calcium voxels, in voxel order.
fn mask_points(mask: &[i16], grid: &Grid) -> Vec<P> {
    mask.iter()
        .enumerate()
        .filter(|(_, v)| **v > 0)
        .map(|(n, _)| grid.world(grid.ijk(n).map(|x| x as f64)))
        .collect()
}

/// The result without calcium: the heart with an empty `CA` component, `note` saying why.
fn empty_result(heart: &Mesh, mut s: CaMeshSummary, note: String, tm: Timer) -> CaMeshResult {
    s.note = Some(note);
    s.timings = tm.1;
    let mut merged = heart.clone();
    merged.add_component("CA", ComponentKind::Bulk);
    CaMeshResult {
        merged,
        ca: empty_ca(),
        summary: s,
    }
}

/// Step 1: the work grid, the CT box `lo..=hi` around the calcium refined `refine` times, and
/// the world bounding box of its corner voxels one voxel further out (low, high corner).
fn work_grid(grid: &Grid, lo: [usize; 3], hi: [usize; 3], refine: usize) -> (Grid, P, P) {
    let g = grid.refined_box(lo, hi, refine);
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
    (g, wlo, whi)
}

/// What step 2 leaves on the work grid.
struct Subtracted {
    /// The calcium minus the grown heart, cavities filled, small components dropped.
    rem: Vec<bool>,
    /// The heart voxels, grown by `heart_margin_mm`.
    heart_f: Vec<bool>,
    /// The heart's tets (hex→tet split) near the work box.
    heart_tets: Vec<[P; 4]>,
}

/// Step 2: the CT mask upsampled onto the work grid `g` (whose box starts at CT voxel `lo`),
/// the heart voxelised (its tets near the world box `wbox`), grown by `heart_margin_mm` and
/// subtracted from the calcium.
fn subtract_heart(
    mask: &[i16],
    grid: &Grid,
    g: &Grid,
    lo: [usize; 3],
    (wlo, whi): (P, P),
    heart: &Mesh,
    params: &CaMeshParams,
) -> Subtracted {
    let ca_f = upsample(mask, grid, g, lo, params.grid_refine);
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
    let heart_f = crate::grid::dilate(&voxelise_tets(&heart_tets, g), g, params.heart_margin_mm);
    let mut rem: Vec<bool> = ca_f.iter().zip(&heart_f).map(|(c, h)| *c && !*h).collect();
    fill_cavities(&mut rem, g);
    drop_small(&mut rem, g, params.min_component_voxels);
    Subtracted {
        rem,
        heart_f,
        heart_tets,
    }
}

/// The calcium surface of step 3, split into its connected pieces.
struct FirstSurface {
    surface: Surface,
    /// Piece of each triangle.
    tri_piece: Vec<u32>,
    n_pieces: usize,
    bvh: Bvh,
}

/// Step 3: marching tetrahedra on the subtracted calcium; one piece per connected component.
fn first_surface(rem: &[bool], g: &Grid) -> FirstSurface {
    let (p0, t0) = march(rem, g);
    let s0 = Surface {
        points: p0,
        tris: t0,
    };
    let (tri_piece, n_pieces) = pieces(&s0);
    let bvh = Bvh::new(s0.points.clone(), s0.tris.clone());
    FirstSurface {
        surface: s0,
        tri_piece,
        n_pieces,
        bvh,
    }
}

/// The valid rays of step 4, per piece of the first surface.
struct Rays {
    /// Sum of the heart normals of the piece's valid rays.
    dir_sum: Vec<P>,
    valid_per_piece: Vec<usize>,
    /// All valid rays.
    valid: usize,
}

/// Step 4: a ray from every heart surface node in `heart_nodes` along its outward normal; valid
/// when the first calcium hit is within `[0, ray_max_mm]` and nearer than the first non-self
/// heart hit.
fn cast_rays(
    heart: &Mesh,
    hs: &HeartSurface,
    heart_nodes: &[(u32, P)],
    first: &FirstSurface,
    ray_max_mm: f64,
) -> Rays {
    let rays: Vec<(u32, P, f64)> = heart_nodes
        .par_iter()
        .filter_map(|&(v, n)| {
            let o = heart.nodes[v as usize];
            let hc = first.bvh.first_hit(o, n, 0.0, ray_max_mm, |_| false)?;
            let inc = hs.incident.get(&v);
            let hh = hs
                .bvh
                .first_hit(o, n, 1e-6, hc.t, |t| inc.is_some_and(|l| l.contains(&t)));
            if hh.is_some() {
                return None; // the heart is hit first
            }
            Some((first.tri_piece[hc.tri as usize], n, hc.t))
        })
        .collect();
    let mut dir_sum = vec![[0.0; 3]; first.n_pieces];
    let mut valid_per_piece = vec![0usize; first.n_pieces];
    for &(k, n, _) in &rays {
        dir_sum[k as usize] = add(dir_sum[k as usize], n);
        valid_per_piece[k as usize] += 1;
    }
    Rays {
        dir_sum,
        valid_per_piece,
        valid: rays.len(),
    }
}

/// Step 5: the extension. Per piece, direction `e = -mean(n_i)` over its valid rays; the nodes
/// whose normal is within `align_angle_deg` of `e` and whose way along `e` to the heart is at
/// most `extend_slack_mm` longer than the piece's shortest move along `e` to the heart surface
/// plus `overshoot_mm`. The moved surface is voxelised, united with the calcium, closed and the
/// heart subtracted again. Returns the final calcium mask and the moved nodes per piece.
fn extend(
    first: &FirstSurface,
    rays: &Rays,
    hs: &HeartSurface,
    rem: &[bool],
    heart_f: &[bool],
    g: &Grid,
    params: &CaMeshParams,
) -> (Vec<bool>, Vec<usize>) {
    let (s0, n_pieces) = (&first.surface, first.n_pieces);
    let cos_max = params.align_angle_deg.to_radians().cos();
    let mut node_piece = vec![0u32; s0.points.len()];
    for (t, &k) in s0.tris.iter().zip(&first.tri_piece) {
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
            if rays.valid_per_piece[k] == 0 {
                return None;
            }
            let e = normalize(scale(rays.dir_sum[k], -1.0));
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
    let ext = voxelise_surface(&ext_pts, &s0.tris, g);
    let union: Vec<bool> = rem.iter().zip(&ext).map(|(a, b)| *a || *b).collect();
    let closed = close(&union, g, params.closing_mm);
    let mut fin: Vec<bool> = closed.iter().zip(heart_f).map(|(c, h)| *c && !*h).collect();
    fill_cavities(&mut fin, g);
    drop_small(&mut fin, g, params.min_component_voxels);
    (fin, moved_per_piece)
}

/// The final calcium surface of step 6 and its pieces.
struct FinalSurface {
    /// Marching-tets surface, unsmoothed.
    mt: Surface,
    /// After `smooth_iters` Taubin passes.
    smoothed: Surface,
    /// Piece of each triangle (a connected component of the final calcium).
    tri_piece: Vec<u32>,
    /// Work-grid voxels of each piece.
    sizes: Vec<usize>,
    /// Sum of each piece's voxel centres (world).
    centroid_sum: Vec<P>,
}

/// Step 6, the surface: marching tetrahedra on the final calcium `fin` and Taubin smoothing;
/// one piece per connected component of `fin` in the marching tetrahedra's own connectivity
/// ([`crate::grid::marching_components`]), so that each piece is bounded by one closed sheet.
fn final_surface(fin: &[bool], g: &Grid, smooth_iters: usize) -> FinalSurface {
    let (p1, t1, inside) = march_with_inside(fin, g);
    let (label, sizes) = marching_components(fin, g);
    let tri_piece1: Vec<u32> = t1
        .iter()
        .map(|t| label[inside[t[0] as usize]].saturating_sub(1))
        .collect();
    let mt = Surface {
        points: p1,
        tris: t1,
    };
    let mut s1 = mt.clone();
    taubin(&mut s1, smooth_iters, &[]);
    let mut centroid = vec![[0.0; 3]; sizes.len()];
    for (n, &l) in label.iter().enumerate() {
        if l > 0 {
            let c = &mut centroid[l as usize - 1];
            *c = add(*c, g.world(g.ijk(n).map(|x| x as f64)));
        }
    }
    FinalSurface {
        mt,
        smoothed: s1,
        tri_piece: tri_piece1,
        sizes,
        centroid_sum: centroid,
    }
}

/// What step 6 gives each final piece besides its surface.
struct Shares {
    /// The heart nodes each piece may stitch (indices into `heart_nodes`).
    targets_of: Vec<Vec<usize>>,
    /// Valid rays and moved nodes of the first surface's pieces, per final piece.
    rays_of: Vec<(usize, usize)>,
}

/// Step 6, the sharing: each heart node goes to the final piece nearest to it, and the ray
/// statistics of the first surface's pieces to the final piece nearest each one's centroid.
fn share_heart_nodes(
    fs: &FinalSurface,
    heart: &Mesh,
    heart_nodes: &[(u32, P)],
    first: &FirstSurface,
    valid_per_piece: &[usize],
    moved_per_piece: &[usize],
    params: &CaMeshParams,
) -> Shares {
    // Heart nodes are shared out once, from the whole surface: each goes to the piece nearest
    // to it, and only that piece may stitch it. Stitching stays one-to-one from the heart side
    // (as when all pieces were stitched together), whichever strategy each piece ends up with,
    // so no heart node joins two calcium pieces and the pieces can be meshed one by one.
    let s1_bvh = Bvh::new(fs.smoothed.points.clone(), fs.smoothed.tris.clone());
    let mut targets_of: Vec<Vec<usize>> = vec![Vec::new(); fs.sizes.len()];
    for (k, &(v, _)) in heart_nodes.iter().enumerate() {
        let reach = params.max_snap_mm + params.conform_mm;
        if let Some((t, _, _)) = s1_bvh.closest(heart.nodes[v as usize], reach) {
            targets_of[fs.tri_piece[t as usize] as usize].push(k);
        }
    }
    // Ray statistics by initial piece, attributed to the final piece nearest its centroid.
    let mut rays_of = vec![(0usize, 0usize); fs.sizes.len()];
    for (k0, c) in piece_centroids(&first.surface, &first.tri_piece, first.n_pieces)
        .into_iter()
        .enumerate()
    {
        if let Some((t, _, _)) = s1_bvh.closest(c, 50.0) {
            let r = &mut rays_of[fs.tri_piece[t as usize] as usize];
            r.0 += valid_per_piece[k0];
            r.1 += moved_per_piece[k0];
        }
    }
    Shares {
        targets_of,
        rays_of,
    }
}

/// Steps 7–8 for every piece, in order ([`mesh_piece`]); pushes each piece's report onto
/// `reports` and returns the pieces that were meshed.
fn mesh_pieces(
    cx: &mut PieceContext<'_>,
    fs: &FinalSurface,
    shares: &Shares,
    g: &Grid,
    reports: &mut Vec<CaComponentReport>,
    tm: &mut Timer,
) -> Result<Vec<MeshedPiece>, CalcifyError> {
    let mut meshed: Vec<MeshedPiece> = Vec::new();
    for (i, &n_vox) in fs.sizes.iter().enumerate() {
        let of_piece = |s: &Surface| {
            let tris = s
                .tris
                .iter()
                .zip(&fs.tri_piece)
                .filter(|(_, k)| **k as usize == i)
                .map(|(t, _)| *t);
            compact(&s.points, tris).0
        };
        let piece = PieceInput {
            mt: of_piece(&fs.mt),
            smoothed: of_piece(&fs.smoothed),
            targets: &shares.targets_of[i],
        };
        let mut report = CaComponentReport {
            index: i,
            work_voxels: n_vox,
            voxel_volume_mm3: n_vox as f64 * g.voxel_volume(),
            centroid_ras_mm: scale(fs.centroid_sum[i], 1.0 / n_vox.max(1) as f64),
            valid_rays: shares.rays_of[i].0,
            moved_nodes: shares.rays_of[i].1,
            ..Default::default()
        };
        if let Some(m) = mesh_piece(cx, &piece, &mut report, tm)? {
            meshed.push(m);
        }
        reports.push(report);
    }
    Ok(meshed)
}

/// Step 8, the pieces together: pieces meshed one by one may still cross each other, so the
/// union gets a `d` pass too, and the smallest piece of a crossing is left out (its report in
/// `reports` says so) until none is left.
fn drop_crossing_pieces(
    cx: &mut PieceContext<'_>,
    meshed: &mut Vec<MeshedPiece>,
    reports: &mut [CaComponentReport],
) -> Result<(), CalcifyError> {
    while meshed.len() > 1 {
        let (union, owner) = union_surface(meshed);
        let d = match cx.tetgen(&union, "pdQ")? {
            Ok(d) => d,
            Err(why) => {
                return Err(CalcifyError::BadSurface {
                    study: cx.study.into(),
                    what: format!("the {} meshed pieces together: {why}", meshed.len()),
                });
            }
        };
        let crossing: std::collections::BTreeSet<usize> = d
            .faces
            .iter()
            .flatten()
            .filter_map(|&v| owner.get(v as usize).copied())
            .collect();
        let Some(&j) = crossing.iter().min_by(|&&a, &&b| {
            meshed[a]
                .volume_mm3
                .total_cmp(&meshed[b].volume_mm3)
                .then(a.cmp(&b))
        }) else {
            break;
        };
        let others: Vec<String> = crossing
            .iter()
            .filter(|&&k| k != j)
            .map(|&k| meshed[k].index.to_string())
            .collect();
        let gone = meshed.remove(j);
        if let Some(r) = reports.iter_mut().find(|r| r.index == gone.index) {
            r.kept = false;
            r.attempts.push(format!(
                "with the other pieces: {} self-intersecting faces, crossing piece(s) [{}] (the smallest of a crossing is left out)",
                d.faces.len(),
                others.join(", ")
            ));
            r.reason = Some("its surface crosses another piece's".into());
        }
    }
    Ok(())
}

/// `dropped_pieces` and `dropped_volume_mm3` from the pieces' reports.
fn list_dropped(s: &mut CaMeshSummary) {
    for r in s.components.iter().filter(|r| !r.kept) {
        s.dropped_pieces.push(DroppedPiece {
            index: r.index,
            volume_mm3: r.voxel_volume_mm3,
            work_voxels: r.work_voxels,
            centroid_ras_mm: r.centroid_ras_mm,
            reasons: r.attempts.clone(),
        });
    }
    s.dropped_volume_mm3 = s.dropped_pieces.iter().map(|d| d.volume_mm3).sum();
}

/// The meshed pieces as one tet mesh (step 9).
struct Joined {
    tet: tavr_tetgen_sys::TetMesh,
    /// Each node's heart node (stitched input points).
    sh: Vec<Option<u32>>,
    /// How the sliver pass may move each node.
    freedom: Vec<crate::sliver::NodeFreedom>,
}

/// Step 9: the pieces' tets in one mesh; per node its heart node (stitched input points) and
/// how the sliver pass may move it.
fn join_pieces(meshed: &[MeshedPiece]) -> Joined {
    let mut tet = tavr_tetgen_sys::TetMesh::default();
    let mut sh: Vec<Option<u32>> = Vec::new();
    let mut freedom: Vec<crate::sliver::NodeFreedom> = Vec::new();
    for m in meshed {
        use crate::sliver::NodeFreedom;
        let off = tet.points.len() as u32;
        for (i, p) in m.tet.points.iter().enumerate() {
            let h = if i < m.tet.n_input_points {
                m.sh.get(i).copied().flatten()
            } else {
                None
            };
            tet.points.push(*p);
            sh.push(h);
            freedom.push(if h.is_some() {
                NodeFreedom::Fixed
            } else if i < m.tet.n_input_points {
                NodeFreedom::Surface
            } else {
                NodeFreedom::Interior
            });
        }
        tet.tets
            .extend(m.tet.tets.iter().map(|t| t.map(|v| v + off)));
        tet.n_input_points += m.tet.n_input_points;
    }
    Joined { tet, sh, freedom }
}

/// Step 10, slivers ([`crate::sliver`]): nodes of tets below `optimise_sj` move to raise their
/// star's smallest scaled Jacobian (sliding on `input`, the TetGen input surface, when on the
/// surface), tets still below `sliver_sj_min` with two or three boundary faces are deleted
/// (`protected` nodes stay), then the nodes are optimised again. Fills `report`.
fn remove_slivers(
    tet: &mut tavr_tetgen_sys::TetMesh,
    freedom: &[crate::sliver::NodeFreedom],
    protected: &[bool],
    input: TetInput,
    params: &CaMeshParams,
    report: &mut crate::sliver::SliverReport,
) {
    let (pts, tris) = (input.points, input.triangles);
    if params.optimise_sj > 0.0 {
        let reference = Bvh::new(pts, tris);
        report.node_moves = crate::sliver::optimise_nodes(
            &mut tet.points,
            &tet.tets,
            freedom,
            &reference,
            params.optimise_sj,
            8,
        );
        if params.sliver_sj_min > 0.0 {
            let moves = report.node_moves;
            *report = crate::sliver::remove_boundary_slivers(
                &tet.points,
                &mut tet.tets,
                protected,
                params.sliver_sj_min,
            );
            report.node_moves = moves
                + crate::sliver::optimise_nodes(
                    &mut tet.points,
                    &tet.tets,
                    freedom,
                    &reference,
                    params.optimise_sj,
                    4,
                );
        }
    } else if params.sliver_sj_min > 0.0 {
        *report = crate::sliver::remove_boundary_slivers(
            &tet.points,
            &mut tet.tets,
            protected,
            params.sliver_sj_min,
        );
    }
}

/// Step 10, collisions: free calcium nodes of tets whose centroid is inside a heart element
/// move out along the heart normal by at most `push_out_mm` (`protected`, stitched, nodes
/// stay; stars stay above the sliver bound). Returns the number of moves.
fn push_out_collisions(
    tet: &mut tavr_tetgen_sys::TetMesh,
    protected: &[bool],
    locator: &TetLocator,
    hs: &HeartSurface,
    heart: &Mesh,
    params: &CaMeshParams,
) -> usize {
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
    moves
}

/// The merged mesh: `heart` with the `used` calcium nodes of `tet` appended (a stitched node,
/// `sh`, is its heart node), a `CA` component of its tets and the `CA_CONTACT` node set.
/// Returns the mesh, the `CA` component and the contact nodes (sorted).
fn merge_into_heart(
    heart: &Mesh,
    tet: &tavr_tetgen_sys::TetMesh,
    sh: &[Option<u32>],
    used: &[bool],
) -> (Mesh, u16, Vec<u32>) {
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
    (merged, ca_comp, contact)
}

/// The summary's counts and quality of the calcium mesh `ca`; collisions are tets whose
/// centroid `locator` finds in a heart element.
fn summarise_ca(s: &mut CaMeshSummary, ca: &Mesh, contact: &[u32], locator: &TetLocator) {
    s.n_ca_nodes = ca.nodes.len();
    s.n_shared_nodes = contact.len();
    s.n_ca_tets = ca.elements.len();
    let q = tavr_mesh::quality::summary(ca);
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
}

fn empty_ca() -> Mesh {
    let mut m = Mesh::new();
    m.add_component("CA", ComponentKind::Bulk);
    m
}

/// What every piece's meshing shares.
struct PieceContext<'a> {
    study: &'a str,
    params: &'a CaMeshParams,
    heart: &'a Mesh,
    hs: &'a HeartSurface,
    locator: &'a TetLocator,
    heart_nodes: &'a [(u32, P)],
    worker: &'a WorkerCommand,
    /// A worker call of this study succeeded or TetGen itself answered (so a later crash or
    /// timeout is the input's doing, not a broken worker's).
    worker_proven: bool,
}

impl PieceContext<'_> {
    /// TetGen on `input` (already checked closed and manifold). `Ok(Err(why))` is a failure
    /// of this input (TetGen refused it, crashed or hung on it); `Err` one of the study (the
    /// worker cannot start, its files cannot be written, the switches are invalid, or the
    /// worker crashes on a unit cube too, so it is the worker that is broken).
    fn tetgen(
        &mut self,
        input: &TetInput,
        switches: &str,
    ) -> Result<Result<tavr_tetgen_sys::TetMesh, String>, CalcifyError> {
        let timeout = Duration::from_secs_f64(self.params.timeout_s.max(0.1));
        let e = match tavr_tetgen_sys::tetrahedralize_unchecked(
            self.study,
            input,
            switches,
            self.worker,
            timeout,
        ) {
            Ok(m) => {
                self.worker_proven = true;
                return Ok(Ok(m));
            }
            Err(e) => e,
        };
        let Some(why) = piece_failure(&e) else {
            return Err(e.into());
        };
        if matches!(
            e,
            TetgenError::Rejected { .. } | TetgenError::InvalidSurface { .. }
        ) {
            self.worker_proven = true;
        } else if !self.worker_proven {
            let cube = tavr_tetgen_sys::cube([0.0; 3], [1.0; 3]);
            if tavr_tetgen_sys::tetrahedralize(self.study, &cube, "pQ", self.worker, timeout)
                .is_err()
            {
                return Err(e.into());
            }
            self.worker_proven = true;
        }
        Ok(Err(why))
    }
}

/// A TetGen error that belongs to the input surface (a piece), as a short reason; `None` for
/// one of the environment or the parameters.
fn piece_failure(e: &TetgenError) -> Option<String> {
    match e {
        TetgenError::Crashed {
            switches, signal, ..
        } => Some(format!("TetGen `{switches}` crashed (signal {signal})")),
        TetgenError::Timeout {
            switches, seconds, ..
        } => Some(format!("TetGen `{switches}` killed after {seconds:.1} s")),
        TetgenError::Rejected {
            switches,
            status,
            message,
            ..
        } => Some(format!(
            "TetGen `{switches}` refused it: {status}: {message}"
        )),
        TetgenError::InvalidSurface {
            switches, report, ..
        } => Some(format!(
            "TetGen `{switches}` refused the surface: {} open edges, {} non-manifold edges, {} degenerate triangles",
            report.open_edges, report.nonmanifold_edges, report.degenerate_triangles
        )),
        _ => None,
    }
}

/// One piece's surfaces before stitching (same vertices and triangles, compacted from the
/// whole marching surface) and the heart nodes it may stitch (indices into `heart_nodes`).
struct PieceInput<'a> {
    /// Marching-tets surface, unsmoothed.
    mt: Surface,
    /// After `smooth_iters` Taubin passes.
    smoothed: Surface,
    targets: &'a [usize],
}

/// A meshed piece: the surface given to TetGen, each surface vertex's heart node, the tets.
struct MeshedPiece {
    index: usize,
    volume_mm3: f64,
    pts: Vec<P>,
    tris: Vec<[u32; 3]>,
    sh: Vec<Option<u32>>,
    tet: tavr_tetgen_sys::TetMesh,
}

/// The surface a strategy starts from.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Shape {
    /// Smoothed and remeshed to `target_edge_mm`.
    Remeshed,
    /// Smoothed only (marching-tets triangles).
    Smoothed,
    /// Smoothed and remeshed to `retry_target_edge_mm`.
    Coarser,
    /// `retry_smooth_iters` Taubin passes, then remeshed to `target_edge_mm`.
    Smoother,
}

/// The surface strategies, in the order they are tried: the first four are the long-standing
/// ones (the remeshed surface, the smoothed one, then both with short snaps: long snaps bend
/// the surface and may make it touch itself), then a remeshing at another edge length and a
/// smoother surface (the error's old hint: raise `target_edge_mm`), each with long then short
/// snaps. Each is given to TetGen with `switches`, then `fallback_switches`.
fn strategies(p: &CaMeshParams) -> Vec<(String, Shape, f64)> {
    let (long, short) = (p.max_snap_mm, p.merge_mm);
    let mut v = vec![
        ("remeshed".to_string(), Shape::Remeshed, long),
        ("smoothed".to_string(), Shape::Smoothed, long),
        ("remeshed, short snaps".to_string(), Shape::Remeshed, short),
        ("smoothed, short snaps".to_string(), Shape::Smoothed, short),
    ];
    let mut more = |name: String, shape: Shape| {
        v.push((name.clone(), shape, long));
        v.push((format!("{name}, short snaps"), shape, short));
    };
    if p.retry_target_edge_mm > 0.0 && p.retry_target_edge_mm != p.target_edge_mm {
        more(
            format!("remeshed at {} mm", p.retry_target_edge_mm),
            Shape::Coarser,
        );
    }
    if p.retry_smooth_iters > p.smooth_iters {
        more(
            format!("smoothed ×{} and remeshed", p.retry_smooth_iters),
            Shape::Smoother,
        );
    }
    v
}

/// Meshes one piece: the strategies in order until one gives a stitched, self-intersection-free
/// surface that TetGen meshes. Fills `r`; `Ok(None)` when every strategy failed (the piece is
/// left out), `Err` only for a failure of the study ([`PieceContext::tetgen`]).
fn mesh_piece(
    cx: &mut PieceContext<'_>,
    piece: &PieceInput<'_>,
    r: &mut CaComponentReport,
    tm: &mut Timer,
) -> Result<Option<MeshedPiece>, CalcifyError> {
    let p = cx.params;
    let mut shapes: Vec<(Shape, Surface, Bvh, f64)> = Vec::new();
    for (name, shape, reach) in strategies(p) {
        if !shapes.iter().any(|s| s.0 == shape) {
            let (base, edge) = match shape {
                Shape::Coarser => (piece.smoothed.clone(), p.retry_target_edge_mm),
                Shape::Smoother => {
                    let mut m = piece.mt.clone();
                    taubin(&mut m, p.retry_smooth_iters, &[]);
                    (m, p.target_edge_mm)
                }
                _ => (piece.smoothed.clone(), p.target_edge_mm),
            };
            let reference = Bvh::new(base.points.clone(), base.tris.clone());
            let surface = if shape == Shape::Smoothed {
                base
            } else {
                remesh(&base, edge, p.remesh_iters, &[], Some(&reference)).0
            };
            shapes.push((shape, surface, reference, edge));
            tm.lap("surface_remesh");
        }
        let Some((_, surface, reference, edge)) = shapes.iter().find(|s| s.0 == shape) else {
            continue;
        };
        let (s2, shared, contact_unshared) = stitch(cx, surface, reference, *edge, reach, piece);
        tm.lap("stitch");
        // Every sheet must be stitched: an unstitched one would float free in the model.
        let (fewest, n_sheets) = count_stitched(&s2, &shared, &contact_unshared, r);
        if fewest < p.min_shared_nodes {
            r.attempts.push(if n_sheets > 1 {
                format!(
                    "{name}: unstitched: a sheet of {n_sheets} shares {fewest} nodes with the heart (< {})",
                    p.min_shared_nodes
                )
            } else {
                format!(
                    "{name}: unstitched: {fewest} nodes shared with the heart (< {})",
                    p.min_shared_nodes
                )
            });
            continue;
        }
        if s2.tris.len() < 4 || r.volume_mm3 <= 0.0 {
            r.attempts.push(format!(
                "{name}: degenerate surface ({} triangles)",
                s2.tris.len()
            ));
            continue;
        }
        let (clean, from) = compact(&s2.points, s2.tris.iter().copied());
        let sh: Vec<Option<u32>> = from.iter().map(|&o| shared[o as usize]).collect();
        let input = TetInput {
            points: clean.points,
            triangles: clean.tris,
            ..Default::default()
        };
        let rep = tavr_tetgen_sys::check_surface(&input);
        if !rep.is_valid() {
            r.attempts.push(format!(
                "{name}: {} open edges, {} non-manifold edges, {} degenerate triangles",
                rep.open_edges, rep.nonmanifold_edges, rep.degenerate_triangles
            ));
            continue;
        }
        match cx.tetgen(&input, "pdQ")? {
            Ok(d) if d.faces.is_empty() => {}
            Ok(d) => {
                r.attempts
                    .push(format!("{name}: {} self-intersecting faces", d.faces.len()));
                continue;
            }
            Err(why) => {
                r.attempts
                    .push(format!("{name}: self-intersection check: {why}"));
                continue;
            }
        }
        tm.lap("clean");
        match tetgen_with_fallback(cx, &input, tm)? {
            Ok((sw, tried, tet)) => {
                r.attempts.push(if tried.is_empty() {
                    format!("{name}: meshed")
                } else {
                    format!("{name}: meshed with `{sw}` ({})", tried.join("; "))
                });
                r.kept = true;
                r.reason = None;
                r.strategy = Some(if tried.is_empty() {
                    name
                } else {
                    format!("{name}, TetGen `{sw}`")
                });
                return Ok(Some(MeshedPiece {
                    index: r.index,
                    volume_mm3: r.voxel_volume_mm3,
                    pts: input.points,
                    tris: input.triangles,
                    sh,
                    tet,
                }));
            }
            Err(tried) => r
                .attempts
                .push(format!("{name}: clean surface, but {}", tried.join("; "))),
        }
    }
    r.kept = false;
    r.reason = Some(format!(
        "no strategy meshed it ({} tried, see attempts)",
        r.attempts.len()
    ));
    Ok(None)
}

/// Fills `r`'s surface counts for the stitched surface `s2` (`shared`: each vertex's heart
/// node; `contact_unshared`: free vertices on the heart): nodes, triangles, enclosed volume,
/// stitched and contact-but-unstitched nodes. Returns the fewest stitched nodes of any of its
/// sheets (connected pieces) and the number of sheets.
fn count_stitched(
    s2: &Surface,
    shared: &[Option<u32>],
    contact_unshared: &[bool],
    r: &mut CaComponentReport,
) -> (usize, usize) {
    let (tp, n_sheets) = pieces(s2);
    let mut sheet_shared = vec![0usize; n_sheets];
    let mut seen = vec![false; s2.points.len()];
    r.surface_nodes = 0;
    r.volume_mm3 = 0.0;
    r.shared_nodes = 0;
    r.contact_unshared_nodes = 0;
    for (t, &k) in s2.tris.iter().zip(&tp) {
        let [a, b, c] = t.map(|v| s2.points[v as usize]);
        r.volume_mm3 += dot(a, crate::geom::cross(b, c)) / 6.0;
        for &v in t {
            if !std::mem::replace(&mut seen[v as usize], true) {
                r.surface_nodes += 1;
                let stitched = shared[v as usize].is_some();
                sheet_shared[k as usize] += usize::from(stitched);
                r.shared_nodes += usize::from(stitched);
                r.contact_unshared_nodes += usize::from(contact_unshared[v as usize] && !stitched);
            }
        }
    }
    r.surface_triangles = s2.tris.len();
    let fewest = sheet_shared.iter().copied().min().unwrap_or(0);
    (fewest, n_sheets)
}

/// TetGen on a piece's checked surface `input` with `switches`, then `fallback_switches` (when
/// set and different). `Ok(Ok((switches, earlier failures, tets)))` when one meshed it,
/// `Ok(Err(failures))` when none did, `Err` for a failure of the study.
#[allow(clippy::type_complexity)]
fn tetgen_with_fallback(
    cx: &mut PieceContext<'_>,
    input: &TetInput,
    tm: &mut Timer,
) -> Result<Result<(String, Vec<String>, tavr_tetgen_sys::TetMesh), Vec<String>>, CalcifyError> {
    let p = cx.params;
    let mut tried = Vec::new();
    let mut switch_list = vec![p.switches.as_str()];
    if !p.fallback_switches.is_empty() && p.fallback_switches != p.switches {
        switch_list.push(p.fallback_switches.as_str());
    }
    for sw in switch_list {
        let got = cx.tetgen(input, sw)?;
        tm.lap("tetgen");
        match got {
            Ok(tet) => return Ok(Ok((sw.to_string(), tried, tet))),
            Err(why) => tried.push(why),
        }
    }
    Ok(Err(tried))
}

/// Stitches one piece's `candidate` surface to its heart nodes (step 7): the contact face put
/// on the heart, each of the piece's heart nodes whose nearest calcium point is a contact point
/// on the facing sheet within `reach` inserted, remeshing to `edge` around the stitched nodes,
/// free nodes that entered the heart pushed out, the contact face put on the heart again.
/// Returns the surface, each vertex's heart node, and which free vertices lie on the heart.
fn stitch(
    cx: &PieceContext<'_>,
    candidate: &Surface,
    reference: &Bvh,
    edge: f64,
    reach: f64,
    piece: &PieceInput<'_>,
) -> (Surface, Vec<Option<u32>>, Vec<bool>) {
    let (p, hs, heart) = (cx.params, cx.hs, cx.heart);
    let targets: Vec<P> = piece
        .targets
        .iter()
        .map(|&k| heart.nodes[cx.heart_nodes[k].0 as usize])
        .collect();
    // The contact face onto the heart first, so that the heart nodes under it are contact
    // points to stitch.
    let mut conformed = candidate.clone();
    let free = vec![false; conformed.points.len()];
    conform_to_heart(&mut conformed, &free, hs, heart, p.conform_mm);
    // A heart node on the far side of a thin leaflet is near in space but faces the other way.
    let (s2, tags) = insert_targets(&conformed, &targets, reach, |k, n, q| {
        dot(n, cx.heart_nodes[piece.targets[k]].1) < -0.3 && hs.bvh.closest(q, p.merge_mm).is_some()
    });
    let shared: Vec<Option<u32>> = tags
        .iter()
        .map(|t| t.map(|k| cx.heart_nodes[piece.targets[k as usize]].0))
        .collect();
    let fixed: Vec<bool> = shared.iter().map(Option::is_some).collect();
    // Remesh around the stitched (fixed) nodes: the snaps stretched their triangles.
    let (mut s3, from) = remesh(&s2, edge, p.post_remesh_iters, &fixed, Some(reference));
    let shared: Vec<Option<u32>> = from
        .iter()
        .map(|&o| shared.get(o as usize).copied().flatten())
        .collect();
    let fixed: Vec<bool> = shared.iter().map(Option::is_some).collect();
    let n = s3.points.len();
    let mut contact_unshared = vec![false; n];
    let mut vt: Vec<Vec<u32>> = vec![Vec::new(); n];
    for (ti, t) in s3.tris.iter().enumerate() {
        for &v in t {
            vt[v as usize].push(ti as u32);
        }
    }
    // Push free nodes that entered the heart just outside its surface (flattening every near
    // node onto the surface folds thin calcium).
    for j in 0..n {
        if fixed[j] || cx.locator.locate(s3.points[j], false).is_none() {
            continue;
        }
        if let Some((t, q, _)) = hs.bvh.closest(s3.points[j], p.max_snap_mm + 1.0) {
            let tr = hs.bvh.tris[t as usize].map(|v| heart.nodes[v as usize]);
            let target = add(q, scale(normalize(tri_normal(tr[0], tr[1], tr[2])), 0.05));
            if moves_ok(&s3, &vt[j], j, target) {
                s3.points[j] = target;
                contact_unshared[j] = true;
            }
        }
    }
    // The contact face onto the heart again: the remeshing moved free nodes.
    let moved = conform_to_heart(&mut s3, &fixed, hs, heart, p.conform_mm);
    for (c, m) in contact_unshared.iter_mut().zip(moved) {
        *c |= m;
    }
    (s3, shared, contact_unshared)
}

/// The surfaces of `pieces` as one TetGen input, and the piece (position in `pieces`) of each
/// point.
fn union_surface(pieces: &[MeshedPiece]) -> (TetInput, Vec<usize>) {
    let mut input = TetInput::default();
    let mut owner = Vec::new();
    for (k, m) in pieces.iter().enumerate() {
        let off = input.points.len() as u32;
        input.points.extend_from_slice(&m.pts);
        input
            .triangles
            .extend(m.tris.iter().map(|t| t.map(|v| v + off)));
        owner.extend(std::iter::repeat_n(k, m.pts.len()));
    }
    (input, owner)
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
