//! Both stages end to end on generated phantoms, with the truth mesh as the predicted heart.

mod common;

use tavr_calcify::grid::Grid;
use tavr_calcify::{CaMeshParams, CaSegmentParams, ca_mesh_stage, ca_segment_stage, metrics};
use tavr_mesh::{ComponentKind, Element, Mesh};
use tavr_tetgen_sys::WorkerCommand;

#[test]
fn tetgen_worker_entry() {
    common::worker_entry();
}

#[test]
fn calcified_study_is_meshed_and_stitched() {
    // Seed 7, study 12: four nodules, 230 truth voxels, blood 413 HU; production template.
    let s = common::study_at(12, tavr_template::Resolution::Fine);
    let dir = tempfile::tempdir().expect("tmp");
    let d = dir.path();
    common::write_inputs(&s, d);
    let seg = ca_segment_stage(
        &d.join("ct.nii.gz"),
        &d.join("heart.vtu"),
        &CaSegmentParams::default(),
        d,
    )
    .expect("segment");
    assert!(seg.n_voxels > 0 && seg.note.is_none(), "{seg:?}");
    let t = std::time::Instant::now();
    let sum = ca_mesh_stage(
        "phantom-006",
        &d.join("heart.vtu"),
        d,
        &CaMeshParams::default(),
        &common::worker(),
        d,
    )
    .expect("mesh");
    let secs = t.elapsed().as_secs_f64();
    for f in [
        "ca_mask.nii.gz",
        "ca_segment.json",
        "heart_ca.vtu",
        "ca.vtu",
        "ca_mesh.json",
    ] {
        assert!(d.join(f).exists(), "{f}");
    }
    assert!(sum.n_ca_tets > 0);
    assert_eq!(sum.n_nonpositive_jacobian, 0);
    assert_eq!(sum.n_collisions, 0);
    // Slivers (four surface nodes, which TetGen cannot split with `Y`) are optimised or
    // deleted: the minimum is well above the qc fail gate 0.05.
    assert!(sum.min_scaled_jacobian >= 0.1, "{:?}", sum.slivers);
    // The seed threshold adapted to the measured blood pool.
    let blood = seg.blood.as_ref().expect("blood measured");
    assert!(
        (blood.median_hu - s.params.hu.blood).abs() < 15.0,
        "{blood:?}"
    );
    for c in sum.components.iter().filter(|c| c.kept) {
        assert!(c.shared_nodes >= 3, "{c:?}");
    }
    assert!(sum.components.iter().all(|c| c.kept || c.reason.is_some()));

    // The merged mesh keeps the heart unchanged and shares the contact nodes.
    let heart = &s.patient.mesh;
    let merged = tavr_mesh::vtu::read_vtu(&d.join("heart_ca.vtu")).expect("merged");
    let nh = heart.nodes.len();
    assert_eq!(&merged.nodes[..nh], &heart.nodes[..]);
    assert_eq!(
        &merged.elements[..heart.elements.len()],
        &heart.elements[..]
    );
    let ca_c = merged.component_index("CA").expect("CA component");
    let ca_nodes = merged.component_nodes(ca_c);
    let shared = ca_nodes.iter().filter(|&&n| (n as usize) < nh).count();
    assert_eq!(shared, sum.n_shared_nodes);
    let surf: std::collections::HashSet<u32> =
        heart.outer_surface(None).into_iter().flatten().collect();
    assert!(
        ca_nodes
            .iter()
            .filter(|&&n| (n as usize) < nh)
            .all(|n| surf.contains(n)),
        "shared nodes are heart surface nodes"
    );
    let q = tavr_mesh::quality::summary(&merged);
    let caq = q
        .per_component
        .iter()
        .find(|c| c.name == "CA")
        .expect("CA stats");
    assert_eq!(caq.stats.n_nonpositive, 0);

    // ca.vtu: calcium alone, stitched nodes carry their heart node id.
    let ca = tavr_mesh::vtu::read_vtu(&d.join("ca.vtu")).expect("ca");
    assert_eq!(ca.elements.len(), sum.n_ca_tets);
    let heart_ids: std::collections::HashSet<u64> = heart.node_ids.iter().copied().collect();
    assert_eq!(
        ca.node_ids.iter().filter(|i| heart_ids.contains(i)).count(),
        sum.n_shared_nodes
    );

    // Dice on the CT grid against the truth mask (the phantom's calcium is what lies outside
    // the truth mesh) and against it minus the voxelised heart.
    let g = Grid::new(s.params.dims, s.params.affine).expect("grid");
    let vox = metrics::voxelise_mesh(&merged, Some(ca_c), &g);
    let heart_v = metrics::voxelise_mesh(heart, None, &g);
    let truth_out: Vec<bool> = s
        .ca_mask
        .iter()
        .zip(&heart_v)
        .map(|(&v, h)| v > 0 && !*h)
        .collect();
    let segm =
        tavr_volume::read_volume(d.join("ca_mask.nii.gz"), &Default::default()).expect("mask");
    let segb: Vec<bool> = segm.data.iter().map(|v| *v > 0.5).collect();
    let truth: Vec<bool> = s.ca_mask.iter().map(|&v| v > 0).collect();
    let dsc = metrics::dice(&vox, &truth_out);
    eprintln!(
        "phantom-012: {secs:.2} s, {} tets, {} shared, {} collisions, min SJ {:.3}, DSC seg vs truth {:.3}, mesh vs truth-heart {dsc:.3}, vs truth {:.3}",
        sum.n_ca_tets,
        sum.n_shared_nodes,
        sum.n_collisions,
        sum.min_scaled_jacobian,
        metrics::dice(&segb, &truth),
        metrics::dice(&vox, &truth)
    );
    assert!(metrics::dice(&segb, &truth) >= 0.85);
    assert!(dsc >= 0.7, "DSC {dsc}");
    // 0.90 measured (README "Measured"); issue 8 asks for 0.80.
    assert!(
        metrics::dice(&vox, &truth) >= 0.85,
        "DSC vs truth {}",
        metrics::dice(&vox, &truth)
    );
    // No time limit here: speed is a benchmark's job (`cargo bench -p tavr-calcify --bench
    // ca_mesh`), and a wall-clock assert fails on a loaded 2-core machine (70 s seen beside
    // other tests, 7 s alone). The time is printed above.
}

/// A bright blood pool (542 HU) with noise σ 39 HU (near the top of the phantom's 15–40 HU)
/// no longer floods the band: the seed bound rose above 590 HU to blood + 4σ.
#[test]
fn bright_blood_pool_is_not_segmented() {
    let mut s = common::study(7);
    // Phantom-007's own draw is σ 21 HU; the same study rendered again at 39 HU.
    s.params.noise_sigma_hu = 39.0;
    (s.ct, s.ca_mask) = tavr_phantom::render::render(&s.params, &s.patient, 7);
    let g = Grid::new(s.params.dims, s.params.affine).expect("grid");
    let ct: Vec<f32> = s.ct.iter().map(|&v| f32::from(v)).collect();
    let truth: Vec<bool> = s.ca_mask.iter().map(|&v| v > 0).collect();
    let fixed = CaSegmentParams {
        blood_k_sigma: None,
        island_level: None,
        ..Default::default()
    };
    let (m0, s0) = tavr_calcify::ca_segment(&ct, &g, &s.patient.mesh, &fixed).expect("seg");
    let (m1, s1) = tavr_calcify::ca_segment(&ct, &g, &s.patient.mesh, &CaSegmentParams::default())
        .expect("seg");
    let b = |m: &[i16]| m.iter().map(|&v| v > 0).collect::<Vec<_>>();
    let (d0, d1) = (
        metrics::dice(&b(&m0), &truth),
        metrics::dice(&b(&m1), &truth),
    );
    eprintln!(
        "phantom-007 (coarse): fixed 590 HU: {} voxels, DSC {d0:.3}; adaptive {:.0} HU: {} voxels, DSC {d1:.3}",
        s0.n_voxels, s1.hu_seed, s1.n_voxels
    );
    assert!(s1.hu_seed > 650.0);
    assert!(d0 < 0.3 && d1 > 0.75, "{d0} {d1}");
}

#[test]
fn study_without_calcium_gives_an_empty_mesh_and_a_note() {
    let s = common::study(0); // seed 7, study 0: no nodules
    let dir = tempfile::tempdir().expect("tmp");
    let d = dir.path();
    common::write_inputs(&s, d);
    let seg = ca_segment_stage(
        &d.join("ct.nii.gz"),
        &d.join("heart.vtu"),
        &CaSegmentParams::default(),
        d,
    )
    .expect("segment");
    assert_eq!(seg.n_voxels, 0);
    assert!(seg.note.is_some());
    // A worker that would crash: it must never be started for an empty study.
    let crash = WorkerCommand::new("/bin/sh", ["-c", "kill -SEGV $$"]);
    let sum = ca_mesh_stage(
        "phantom-000",
        &d.join("heart.vtu"),
        d,
        &CaMeshParams::default(),
        &crash,
        d,
    )
    .expect("mesh");
    assert_eq!(sum.n_ca_tets, 0);
    assert!(
        sum.note
            .as_deref()
            .is_some_and(|n| n.contains("no calcium")),
        "{:?}",
        sum.note
    );
    let merged = tavr_mesh::vtu::read_vtu(&d.join("heart_ca.vtu")).expect("merged");
    assert_eq!(merged.elements.len(), s.patient.mesh.elements.len());
}

#[test]
fn tetgen_crash_fails_only_that_study() {
    let s = common::study(4); // small calcification (17 truth voxels)
    let dir = tempfile::tempdir().expect("tmp");
    let d = dir.path();
    common::write_inputs(&s, d);
    ca_segment_stage(
        &d.join("ct.nii.gz"),
        &d.join("heart.vtu"),
        &CaSegmentParams::default(),
        d,
    )
    .expect("segment");
    let crash = WorkerCommand::new("/bin/sh", ["-c", "kill -SEGV $$"]);
    let out = d.join("crashed");
    let e = ca_mesh_stage(
        "phantom-004",
        &d.join("heart.vtu"),
        d,
        &CaMeshParams::default(),
        &crash,
        &out,
    )
    .expect_err("worker crashes");
    let msg = e.to_string();
    assert!(
        msg.contains("phantom-004") && msg.contains("signal 11"),
        "{msg}"
    );
    assert!(!out.join("ca_mesh.json").exists(), "no partial outputs");
    // The same process meshes the study with a working worker.
    let ok = ca_mesh_stage(
        "phantom-004",
        &d.join("heart.vtu"),
        d,
        &CaMeshParams::default(),
        &common::worker(),
        d,
    )
    .expect("mesh");
    assert!(ok.n_ca_tets > 0);
}

/// A block of hexes standing in for the heart: `[4, 20] × [4, 20] × [4, 7]` mm, 0.5 mm hexes
/// (top surface nodes 0.5 mm apart, dense enough to stitch a 1.4 mm nodule by many nodes).
fn heart_block() -> Mesh {
    let (n, nz, h) = (32usize, 6usize, 0.5);
    let mut m = Mesh::new();
    let c = m.add_component("LV", ComponentKind::Bulk);
    let id = |i: usize, j: usize, k: usize| ((k * (n + 1) + j) * (n + 1) + i) as u32;
    for k in 0..=nz {
        for j in 0..=n {
            for i in 0..=n {
                m.add_node([4.0 + h * i as f64, 4.0 + h * j as f64, 4.0 + h * k as f64]);
            }
        }
    }
    for k in 0..nz {
        for j in 0..n {
            for i in 0..n {
                // Abaqus C3D8 order: the bottom face counter-clockwise, then the top one.
                let corner = [0, 1, 3, 2, 4, 5, 7, 6]
                    .map(|b: usize| id(i + (b & 1), j + ((b >> 1) & 1), k + ((b >> 2) & 1)));
                m.add_element(c, Element::hex(corner));
            }
        }
    }
    m
}

/// One piece meshes, two cannot: a large nodule on the heart whose surfaces crash TetGen (a
/// worker double that aborts on large requests) and a small one floating 5.7 mm above the
/// heart (out of ray range, so nothing stitches it: a real product failure). The stage
/// succeeds with the good piece stitched to the heart and lists the other two with their
/// volumes and every strategy's reason.
#[test]
fn a_piece_that_cannot_be_meshed_is_left_out_and_listed() {
    let dir = tempfile::tempdir().expect("tmp");
    let d = dir.path();
    let heart = heart_block();
    tavr_mesh::vtu::write_vtu(&heart, &d.join("heart.vtu"), &[]).expect("vtu");
    // CT grid: 0.7 mm voxels, [0, 28) × [0, 28) × [0, 21) mm.
    let dims = [40, 40, 30];
    let affine = tavr_volume::affine::Affine::scale_translate([0.7; 3], [0.0; 3]);
    let g = Grid::new(dims, affine).expect("grid");
    // (centre, radius): good on the heart, bad on the heart, floating.
    let balls = [
        ([8.0, 10.0, 7.3], 1.4),
        ([15.0, 11.0, 7.3], 3.2),
        ([11.0, 17.0, 14.0], 1.3),
    ];
    let mask: Vec<i16> = (0..g.len())
        .map(|n| {
            let x = g.world(g.ijk(n).map(|v| v as f64));
            let inside = balls
                .iter()
                .any(|(c, r)| (0..3).map(|a| (x[a] - c[a]).powi(2)).sum::<f64>() < r * r);
            i16::from(inside)
        })
        .collect();
    tavr_volume::write_nifti_i16(d.join("ca_mask.nii.gz"), dims, &mask, &affine).expect("mask");
    let out = d.join("out");
    let sum = ca_mesh_stage(
        "two-of-three",
        &d.join("heart.vtu"),
        d,
        &CaMeshParams::default(),
        &common::worker_aborting_above(4_500),
        &out,
    )
    .expect("one unmeshable piece does not fail the study");
    for c in &sum.components {
        eprintln!(
            "piece {} kept {} at {:?}: {} voxels, {} surface nodes, {} shared, {:?}",
            c.index,
            c.kept,
            c.centroid_ras_mm,
            c.work_voxels,
            c.surface_nodes,
            c.shared_nodes,
            c.attempts
        );
    }
    assert_eq!(sum.components.len(), 3, "{:?}", sum.components);
    // Each ball's piece, by its voxel centroid.
    let piece_at = |c: [f64; 3]| {
        sum.components
            .iter()
            .find(|r| (0..3).all(|a| (r.centroid_ras_mm[a] - c[a]).abs() < 1.5))
            .unwrap_or_else(|| panic!("no piece near {c:?}: {:?}", sum.components))
    };
    // The good piece: meshed by the first strategy, stitched.
    let good = piece_at([8.0, 10.0, 8.0]);
    assert!(good.kept, "{good:?}");
    assert_eq!(good.strategy.as_deref(), Some("remeshed"));
    assert!(good.shared_nodes >= 3, "{good:?}");
    // The two others: listed, every strategy tried.
    assert_eq!(sum.dropped_pieces.len(), 2, "{:?}", sum.dropped_pieces);
    let [bad, floating] = [[15.0, 11.0, 8.6], [11.0, 17.0, 14.0]].map(|c| {
        let index = piece_at(c).index;
        sum.dropped_pieces
            .iter()
            .find(|p| p.index == index)
            .unwrap_or_else(|| panic!("piece {index} not listed: {:?}", sum.dropped_pieces))
    });
    for p in [bad, floating] {
        assert_eq!(p.reasons.len(), 8, "{p:?}");
        assert!(
            (p.volume_mm3 - p.work_voxels as f64 * sum.work_voxel_mm.iter().product::<f64>()).abs()
                < 1e-9
        );
    }
    assert!(
        bad.reasons.iter().all(|r| r.contains("crashed (signal 6)")),
        "{bad:?}"
    );
    assert!(
        floating.reasons.iter().all(|r| r.contains("unstitched")),
        "{floating:?}"
    );
    // Volumes: the cap above the grown heart (height 3.1 mm: 65 mm³) and the whole ball (9.2).
    assert!(bad.volume_mm3 > 30.0 && bad.volume_mm3 < 130.0, "{bad:?}");
    assert!(
        floating.volume_mm3 > 4.0 && floating.volume_mm3 < 18.0,
        "{floating:?}"
    );
    assert!((sum.dropped_volume_mm3 - bad.volume_mm3 - floating.volume_mm3).abs() < 1e-9);

    // The merged mesh: the heart unchanged, the good piece's tets on shared heart nodes.
    let merged = tavr_mesh::vtu::read_vtu(&out.join("heart_ca.vtu")).expect("merged");
    let nh = heart.nodes.len();
    assert_eq!(&merged.nodes[..nh], &heart.nodes[..]);
    let ca_c = merged.component_index("CA").expect("CA component");
    let ca_nodes = merged.component_nodes(ca_c);
    let shared = ca_nodes.iter().filter(|&&n| (n as usize) < nh).count();
    assert_eq!(shared, sum.n_shared_nodes);
    assert_eq!(shared, good.shared_nodes);
    assert!(sum.n_ca_tets > 0 && sum.n_nonpositive_jacobian == 0);
    // Only the good piece is in it: every calcium node lies near the good ball.
    assert!(ca_nodes.iter().all(|&n| {
        let x = merged.nodes[n as usize];
        (x[0] - 8.0).abs() < 3.0 && (x[1] - 10.0).abs() < 3.0
    }));

    // ca_mesh.json carries the list, with units in the field names.
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("ca_mesh.json")).expect("json"))
            .expect("parse");
    let list = v["dropped_pieces"].as_array().expect("dropped_pieces");
    assert_eq!(list.len(), 2);
    for p in list {
        for f in [
            "index",
            "volume_mm3",
            "work_voxels",
            "centroid_ras_mm",
            "reasons",
        ] {
            assert!(p.get(f).is_some(), "{f} in {p}");
        }
    }
    assert!(v["dropped_volume_mm3"].as_f64().is_some_and(|x| x > 0.0));
}

/// A bright vessel beside the aortic wall (undiluted contrast in the superior vena cava, as on
/// the public real CTA) is cut by the band into a "calcium" island unless the island's bright
/// region is followed outside the band: then it is left out, listed, and the true calcium
/// stays as it was.
#[test]
fn a_bright_vessel_beside_the_wall_is_not_calcium() {
    let s = common::study(7);
    let g = Grid::new(s.params.dims, s.params.affine).expect("grid");
    let mut ct: Vec<f32> = s.ct.iter().map(|&v| f32::from(v)).collect();
    let params = CaSegmentParams::default();
    let (m_clean, s_clean) =
        tavr_calcify::ca_segment(&ct, &g, &s.patient.mesh, &params).expect("seg");
    assert!(
        s_clean.continues_outside.is_empty(),
        "{:?}",
        s_clean.continues_outside
    );
    // A 1200 HU ball of radius 9 mm whose near side reaches 1 mm outside the wall's outermost
    // node on +x: inside the 4 mm band there, mostly outside it.
    let mesh = &s.patient.mesh;
    let aorta = mesh.component_index("AORTA").expect("AORTA");
    let far = mesh
        .component_nodes(aorta)
        .into_iter()
        .map(|n| mesh.nodes[n as usize])
        .max_by(|a, b| a[0].total_cmp(&b[0]))
        .expect("node");
    let c = [far[0] + 10.0, far[1], far[2]];
    let mut painted = 0;
    for (n, v) in ct.iter_mut().enumerate() {
        let [i, j, k] = g.ijk(n);
        let w = g.world([i as f64, j as f64, k as f64]);
        if (0..3).map(|a| (w[a] - c[a]).powi(2)).sum::<f64>() < 81.0 {
            *v = 1200.0;
            painted += 1;
        }
    }
    assert!(painted > 1000, "the ball lies in the CT: {painted} voxels");
    let (_, s_kept) = tavr_calcify::ca_segment(
        &ct,
        &g,
        mesh,
        &CaSegmentParams {
            max_outside_share: None,
            ..Default::default()
        },
    )
    .expect("seg");
    assert!(
        s_kept.n_voxels > s_clean.n_voxels + 20,
        "without the rule the vessel's cut becomes calcium: {} vs {}",
        s_kept.n_voxels,
        s_clean.n_voxels
    );
    let (m, summary) = tavr_calcify::ca_segment(&ct, &g, mesh, &params).expect("seg");
    assert_eq!(
        summary.continues_outside.len(),
        1,
        "{:?}",
        summary.continues_outside
    );
    let v = &summary.continues_outside[0];
    assert!(v.outside_voxels > v.voxels, "{v:?}");
    assert_eq!(m, m_clean, "the true calcium is kept exactly");
}

/// A bright blood pool that the mesh's wall runs through (on realistic phantoms, the superior
/// vena cava under a misplaced wall) lies almost wholly inside the band, so the outside-share
/// rule keeps it; it is far larger than any calcium deposit, so the volume bound leaves it
/// out, lists it with a warning, and the true calcium stays as it was.
#[test]
fn a_blood_pool_under_the_wall_is_not_calcium() {
    let s = common::study(7);
    let g = Grid::new(s.params.dims, s.params.affine).expect("grid");
    let mut ct: Vec<f32> = s.ct.iter().map(|&v| f32::from(v)).collect();
    let params = CaSegmentParams::default();
    let mesh = &s.patient.mesh;
    let (m_clean, s_clean) = tavr_calcify::ca_segment(&ct, &g, mesh, &params).expect("seg");
    assert!(s_clean.too_large.is_empty(), "{:?}", s_clean.too_large);
    // 900 HU within 3 mm of the wall's nodes in its top quarter (the nodes above the 75th
    // percentile of height), a shell about the wall that the 4 mm band holds.
    let aorta = mesh.component_index("AORTA").expect("AORTA");
    let mut pts: Vec<[f64; 3]> = mesh
        .component_nodes(aorta)
        .into_iter()
        .map(|n| mesh.nodes[n as usize])
        .collect();
    pts.sort_by(|a, b| a[2].total_cmp(&b[2]));
    let top = &pts[pts.len() * 3 / 4..];
    let r = 3.0;
    for p in top {
        let v = g.voxel(*p);
        let h = g.spacing.map(|s| (r / s).ceil() as i64);
        for dk in -h[2]..=h[2] {
            for dj in -h[1]..=h[1] {
                for di in -h[0]..=h[0] {
                    let q = [
                        v[0].round() as i64 + di,
                        v[1].round() as i64 + dj,
                        v[2].round() as i64 + dk,
                    ];
                    if (0..3).any(|a| q[a] < 0 || q[a] >= g.dims[a] as i64) {
                        continue;
                    }
                    let q = q.map(|x| x as usize);
                    let w = g.world(q.map(|x| x as f64));
                    if (0..3).map(|a| (w[a] - p[a]).powi(2)).sum::<f64>() < r * r {
                        ct[g.idx(q[0], q[1], q[2])] = 900.0;
                    }
                }
            }
        }
    }
    let (_, s_kept) = tavr_calcify::ca_segment(
        &ct,
        &g,
        mesh,
        &CaSegmentParams {
            max_island_mm3: None,
            ..Default::default()
        },
    )
    .expect("seg");
    assert!(
        s_kept.volume_mm3 > s_clean.volume_mm3 + 3000.0,
        "without the bound the pool becomes calcium: {} vs {} mm³",
        s_kept.volume_mm3,
        s_clean.volume_mm3
    );
    let (m, summary) = tavr_calcify::ca_segment(&ct, &g, mesh, &params).expect("seg");
    assert_eq!(summary.too_large.len(), 1, "{:?}", summary.too_large);
    assert!(summary.too_large[0].volume_mm3 > 3000.0);
    assert_eq!(summary.warnings.len(), 1, "{:?}", summary.warnings);
    assert!(summary.warnings[0].contains("larger than any calcium deposit"));
    assert_eq!(m, m_clean, "the true calcium is kept exactly");
}
