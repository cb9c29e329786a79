//! VTK XML UnstructuredGrid (`.vtu`) writer and reader, via vtkio 0.7.0-rc2.
//!
//! The file is what people open in ParaView and what later stages read back. vtkio writes
//! inline base64 binary arrays (`format="binary"`, XML version 1.0), which VTK 9 and meshio 5
//! both read (checked against VTK 9.7.2 and meshio 5.3.5 when this was written, and by
//! `tests/fixtures/meshio/check_meshio.py`).
//!
//! # Contents
//! - Points: node coordinates (Float64, RAS mm); point data `node_id` (Int64), then any
//!   Float64 3-vector arrays the caller passes ([`write_vtu_with`], e.g. a displacement).
//! - Cells: VTK types 10/12/13/14, nodes permuted by [`ElementKind::vtk_order`] (the identity
//!   for all four kinds; measured against VTK 9.7.2) and back on reading.
//! - Cell data: `component` (Int32 component index), `element_id` (Int64), the quality arrays
//!   `scaled_jacobian`, `volume`, `skew`, `thickness` (Float64, NaN where undefined; see
//!   [`crate::quality`]), then any extra Float64 arrays the caller passes.
//! - Component names and kinds: vtkio cannot write XML `FieldData`, so the component table is
//!   stored in the **name** of one more cell array, `component_names:<NAME>/<kind>,…` (kinds
//!   `thin` / `bulk`, in component order), whose values are each cell's kind (UInt8: 0 thin,
//!   1 bulk). Component names must therefore pass [`crate::inp::validate_name`], which keeps
//!   `,`, `/` and `:` out of them. A file without that array reads back with components
//!   `COMPONENT_<i>` (bulk), or with names the caller supplies ([`read_vtu_with`]).
//!
//! Node and element sets are not stored (use the `.inp` deck for those).

use std::io::BufReader;
use std::path::{Path, PathBuf};

use vtkio::model::{
    Attribute, Attributes, ByteOrder, CellType, Cells, DataSet, IOBuffer, Piece,
    UnstructuredGridPiece, Version, VertexNumbers, Vtk,
};

use crate::element::{Element, ElementKind};
use crate::fsutil::atomic_write;
use crate::inp::{NameProblem, validate_name};
use crate::mesh::{Component, ComponentKind, Mesh};
use crate::quality::{QualityArrays, element_quality};

/// Prefix of the cell array whose name carries the component table.
pub const COMPONENT_NAMES_PREFIX: &str = "component_names:";
/// Cell-data array names the writer always uses.
pub const RESERVED_CELL_ARRAYS: [&str; 6] = [
    "component",
    "element_id",
    "scaled_jacobian",
    "volume",
    "skew",
    "thickness",
];

/// Errors of the `.vtu` writer and reader.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum VtuError {
    #[error("failed to write `{path}`")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("failed to read `{path}`")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("vtkio failed on `{path}`")]
    Vtk {
        path: PathBuf,
        #[source]
        source: vtkio::Error,
    },
    #[error("vtkio panicked while parsing `{path}` (the file is malformed)")]
    VtkPanic { path: PathBuf },
    #[error("mesh is inconsistent: {reason}")]
    InvalidMesh { reason: String },
    #[error("component name `{name}` cannot be stored: {problem}")]
    BadComponentName { name: String, problem: NameProblem },
    #[error("extra cell array `{name}` has {len} values for {expected} cells")]
    ExtraLength {
        name: String,
        len: usize,
        expected: usize,
    },
    #[error("point array `{name}` has {len} values for {expected} points")]
    PointLength {
        name: String,
        len: usize,
        expected: usize,
    },
    #[error("extra cell array name `{name}` is not allowed: {reason}")]
    BadArrayName { name: String, reason: &'static str },
    #[error("`{path}` is not a single-piece inline UnstructuredGrid: {reason}")]
    NotUnstructured { path: PathBuf, reason: String },
    #[error(
        "`{path}`: cell {cell} has unsupported VTK type {cell_type} (supported: tetra, hexahedron, wedge, pyramid)"
    )]
    UnsupportedCell {
        path: PathBuf,
        cell: usize,
        cell_type: String,
    },
    #[error("`{path}`: bad connectivity: {reason}")]
    BadConnectivity { path: PathBuf, reason: String },
    #[error("`{path}`: bad array `{name}`: {reason}")]
    BadArray {
        path: PathBuf,
        name: String,
        reason: String,
    },
}

// ---------------------------------------------------------------------------------------------
// Writer
// ---------------------------------------------------------------------------------------------

/// Writes `mesh` to `path` atomically, with quality cell data and `extra` Float64 cell arrays
/// (each parallel to `mesh.elements`).
pub fn write_vtu(mesh: &Mesh, path: &Path, extra: &[(&str, &[f64])]) -> Result<(), VtuError> {
    let bytes = to_vtu_bytes(mesh, extra)?;
    atomic_write(path, &bytes).map_err(|source| VtuError::Write {
        path: path.to_path_buf(),
        source,
    })
}

fn component_table_name(components: &[Component]) -> String {
    let parts: Vec<String> = components
        .iter()
        .map(|c| {
            let k = match c.kind {
                ComponentKind::Thin => "thin",
                ComponentKind::Bulk => "bulk",
            };
            format!("{}/{k}", c.name)
        })
        .collect();
    format!("{COMPONENT_NAMES_PREFIX}{}", parts.join(","))
}

/// Renders `mesh` as `.vtu` bytes (see [`write_vtu`]).
pub fn to_vtu_bytes(mesh: &Mesh, extra: &[(&str, &[f64])]) -> Result<Vec<u8>, VtuError> {
    to_vtu_bytes_with(mesh, extra, &[])
}

/// [`write_vtu`] with Float64 3-vector point arrays too (`point_vectors`, each parallel to
/// `mesh.nodes`; VTK `Vectors`, e.g. a displacement ParaView can warp by).
pub fn write_vtu_with(
    mesh: &Mesh,
    path: &Path,
    extra: &[(&str, &[f64])],
    point_vectors: &[(&str, &[[f64; 3]])],
) -> Result<(), VtuError> {
    let bytes = to_vtu_bytes_with(mesh, extra, point_vectors)?;
    atomic_write(path, &bytes).map_err(|source| VtuError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// Checks an extra array's name: printable ASCII without markup characters, not reserved,
/// not used twice (`seen` collects the names of its kind).
fn check_array_name<'a>(name: &'a str, seen: &mut Vec<&'a str>) -> Result<(), VtuError> {
    let bad = |reason| VtuError::BadArrayName {
        name: name.to_string(),
        reason,
    };
    if name.is_empty() {
        return Err(bad("it is empty"));
    }
    if !name
        .chars()
        .all(|c| c.is_ascii_graphic() && !"<>&\"'".contains(c))
    {
        return Err(bad(
            "only printable ASCII without spaces, < > & \" ' is allowed",
        ));
    }
    if name.starts_with(COMPONENT_NAMES_PREFIX) || seen.contains(&name) {
        return Err(bad("it is reserved or used twice"));
    }
    seen.push(name);
    Ok(())
}

/// [`to_vtu_bytes`] with 3-vector point arrays ([`write_vtu_with`]).
pub fn to_vtu_bytes_with(
    mesh: &Mesh,
    extra: &[(&str, &[f64])],
    point_vectors: &[(&str, &[[f64; 3]])],
) -> Result<Vec<u8>, VtuError> {
    mesh.check()
        .map_err(|reason| VtuError::InvalidMesh { reason })?;
    for c in &mesh.components {
        validate_name(&c.name).map_err(|problem| VtuError::BadComponentName {
            name: c.name.clone(),
            problem,
        })?;
    }
    let ne = mesh.elements.len();
    let mut seen: Vec<&str> = RESERVED_CELL_ARRAYS.to_vec();
    for (name, values) in extra {
        if values.len() != ne {
            return Err(VtuError::ExtraLength {
                name: name.to_string(),
                len: values.len(),
                expected: ne,
            });
        }
        check_array_name(name, &mut seen)?;
    }
    let mut seen_points = vec!["node_id"];
    for (name, values) in point_vectors {
        if values.len() != mesh.nodes.len() {
            return Err(VtuError::PointLength {
                name: name.to_string(),
                len: values.len(),
                expected: mesh.nodes.len(),
            });
        }
        check_array_name(name, &mut seen_points)?;
    }

    let points: Vec<f64> = mesh.nodes.iter().flat_map(|p| p.iter().copied()).collect();
    let mut connectivity = Vec::with_capacity(ne * 8);
    let mut offsets = Vec::with_capacity(ne);
    let mut types = Vec::with_capacity(ne);
    for e in &mesh.elements {
        let n = e.nodes();
        for &k in e.kind.vtk_order() {
            connectivity.push(u64::from(n[k]));
        }
        offsets.push(connectivity.len() as u64);
        types.push(cell_type(e.kind));
    }

    let q = QualityArrays::from_qualities(&element_quality(mesh));
    let mut cell = vec![
        Attribute::scalars("component", 1).with_data(
            mesh.element_component
                .iter()
                .map(|&c| i32::from(c))
                .collect::<Vec<i32>>(),
        ),
        Attribute::scalars("element_id", 1).with_data(
            mesh.element_ids
                .iter()
                .map(|&i| i as i64)
                .collect::<Vec<i64>>(),
        ),
    ];
    for (name, values) in q.named() {
        cell.push(Attribute::generic(name, 1).with_data(values.to_vec()));
    }
    for (name, values) in extra {
        cell.push(Attribute::generic(*name, 1).with_data(values.to_vec()));
    }
    let kinds: Vec<u8> = mesh
        .element_component
        .iter()
        .map(|&c| match mesh.components[c as usize].kind {
            ComponentKind::Thin => 0,
            ComponentKind::Bulk => 1,
        })
        .collect();
    cell.push(Attribute::generic(component_table_name(&mesh.components), 1).with_data(kinds));
    let mut point = vec![
        Attribute::scalars("node_id", 1).with_data(
            mesh.node_ids
                .iter()
                .map(|&i| i as i64)
                .collect::<Vec<i64>>(),
        ),
    ];
    for (name, values) in point_vectors {
        let flat: Vec<f64> = values.iter().flatten().copied().collect();
        point.push(Attribute::vectors(*name).with_data(flat));
    }

    let vtk = Vtk {
        version: Version::new_xml(1, 0),
        title: String::new(),
        byte_order: ByteOrder::LittleEndian,
        file_path: None,
        data: DataSet::inline(UnstructuredGridPiece {
            points: IOBuffer::F64(points),
            cells: Cells {
                cell_verts: VertexNumbers::XML {
                    connectivity,
                    offsets,
                },
                types,
            },
            data: Attributes { point, cell },
        }),
    };
    let mut out = Vec::new();
    vtk.write_xml(&mut out).map_err(|source| VtuError::Vtk {
        path: PathBuf::from("<memory>"),
        source,
    })?;
    Ok(out)
}

fn cell_type(k: ElementKind) -> CellType {
    match k {
        ElementKind::Tet4 => CellType::Tetra,
        ElementKind::Pyramid5 => CellType::Pyramid,
        ElementKind::Wedge6 => CellType::Wedge,
        ElementKind::Hex8 => CellType::Hexahedron,
    }
}

// ---------------------------------------------------------------------------------------------
// Reader
// ---------------------------------------------------------------------------------------------

/// A mesh read back from a `.vtu`, with its Float64 cell arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct VtuMesh {
    pub mesh: Mesh,
    /// Every cell array that is not an id or component array, converted to f64, in file order
    /// (the quality arrays and any extras).
    pub cell_data: Vec<(String, Vec<f64>)>,
}

/// Reads a `.vtu` written by [`write_vtu`] (or any VTK file with linear 3D cells).
pub fn read_vtu(path: &Path) -> Result<Mesh, VtuError> {
    Ok(read_vtu_with(path, None)?.mesh)
}

/// Reads a `.vtu`, keeping its cell arrays. `components`, if given, names the component
/// indices found in the `component` array (overriding any stored table).
pub fn read_vtu_with(path: &Path, components: Option<&[Component]>) -> Result<VtuMesh, VtuError> {
    let p = || path.to_path_buf();
    let file = std::fs::File::open(path).map_err(|source| VtuError::Read { path: p(), source })?;
    // vtkio unwraps in places on malformed input; a bad file must not take the stage down.
    let parsed = std::panic::catch_unwind(move || Vtk::parse_xml(BufReader::new(file)))
        .map_err(|_| VtuError::VtkPanic { path: p() })?;
    let vtk = parsed.map_err(|source| VtuError::Vtk { path: p(), source })?;
    let not_ug = |reason: &str| VtuError::NotUnstructured {
        path: p(),
        reason: reason.to_string(),
    };
    let DataSet::UnstructuredGrid { pieces, .. } = vtk.data else {
        return Err(not_ug("not an UnstructuredGrid"));
    };
    if pieces.len() != 1 {
        return Err(not_ug(&format!("{} pieces", pieces.len())));
    }
    let Some(Piece::Inline(piece)) = pieces.into_iter().next() else {
        return Err(not_ug("the piece is not inline"));
    };
    from_piece(*piece, path, components)
}

/// The mesh of one inline piece: points, cells, the id and component arrays, the component
/// list (`components`, else the file's table, else `COMPONENT_<i>`), then [`Mesh::check`].
fn from_piece(
    piece: UnstructuredGridPiece,
    path: &Path,
    components: Option<&[Component]>,
) -> Result<VtuMesh, VtuError> {
    let mut mesh = Mesh::new();
    mesh.nodes = piece_points(piece.points, path)?;
    let nn = mesh.nodes.len();
    mesh.node_ids = (1..=nn as u64).collect();
    mesh.elements = piece_cells(piece.cells, nn, path)?;
    let ne = mesh.elements.len();
    mesh.element_ids = (1..=ne as u64).collect();
    mesh.element_component = vec![0; ne];
    let (table, cell_data, have_component) = cell_arrays(piece.data.cell, &mut mesh, path)?;
    point_ids(piece.data.point, &mut mesh, path)?;
    mesh.components = component_list(&mesh, have_component, components, table, path)?;
    mesh.check().map_err(|reason| bad_conn(path, reason))?;
    Ok(VtuMesh { mesh, cell_data })
}

fn bad_array(path: &Path, name: &str, reason: String) -> VtuError {
    VtuError::BadArray {
        path: path.to_path_buf(),
        name: name.to_string(),
        reason,
    }
}

fn bad_conn(path: &Path, reason: String) -> VtuError {
    VtuError::BadConnectivity {
        path: path.to_path_buf(),
        reason,
    }
}

/// The piece's points (x, y, z triples).
fn piece_points(points: IOBuffer, path: &Path) -> Result<Vec<[f64; 3]>, VtuError> {
    let coords: Vec<f64> = points
        .cast_into::<f64>()
        .ok_or_else(|| bad_array(path, "Points", "not numeric".into()))?;
    if !coords.len().is_multiple_of(3) {
        return Err(bad_array(
            path,
            "Points",
            format!("{} values is not a multiple of 3", coords.len()),
        ));
    }
    Ok(coords.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// The piece's cells as elements in Abaqus node order (XML or legacy vertex lists; `nn` points).
fn piece_cells(cells: Cells, nn: usize, path: &Path) -> Result<Vec<Element>, VtuError> {
    let (connectivity, offsets) = match cells.cell_verts {
        VertexNumbers::XML {
            connectivity,
            offsets,
        } => (connectivity, offsets),
        VertexNumbers::Legacy { vertices, .. } => {
            let (mut conn, mut offs, mut k) = (Vec::new(), Vec::new(), 0usize);
            while k < vertices.len() {
                let n = vertices[k] as usize;
                let cell = vertices
                    .get(k + 1..k + 1 + n)
                    .ok_or_else(|| bad_conn(path, "truncated legacy cell list".into()))?;
                conn.extend(cell.iter().map(|&v| u64::from(v)));
                offs.push(conn.len() as u64);
                k += 1 + n;
            }
            (conn, offs)
        }
    };
    // Some writers put a leading 0 in the offsets.
    let offsets: &[u64] = if offsets.len() == cells.types.len() + 1 && offsets.first() == Some(&0) {
        &offsets[1..]
    } else {
        &offsets
    };
    if offsets.len() != cells.types.len() {
        return Err(bad_conn(
            path,
            format!("{} offsets for {} cells", offsets.len(), cells.types.len()),
        ));
    }
    let mut elements = Vec::new();
    let mut start = 0usize;
    for (c, (&end, &t)) in offsets.iter().zip(&cells.types).enumerate() {
        let kind = match t {
            CellType::Tetra => ElementKind::Tet4,
            CellType::Pyramid => ElementKind::Pyramid5,
            CellType::Wedge => ElementKind::Wedge6,
            CellType::Hexahedron => ElementKind::Hex8,
            other => {
                return Err(VtuError::UnsupportedCell {
                    path: path.to_path_buf(),
                    cell: c,
                    cell_type: format!("{other:?}"),
                });
            }
        };
        let end = end as usize;
        let cell = connectivity
            .get(start..end)
            .filter(|s| s.len() == kind.n_nodes())
            .ok_or_else(|| {
                bad_conn(
                    path,
                    format!("cell {c} has a bad offset range {start}..{end}"),
                )
            })?;
        let mut nodes = [0u32; 8];
        for (i, &k) in kind.vtk_order().iter().enumerate() {
            let v = cell[i];
            if v as usize >= nn {
                return Err(bad_conn(
                    path,
                    format!("cell {c} refers to point {v} of {nn}"),
                ));
            }
            // vtk[i] = abaqus[perm[i]]
            nodes[k] = v as u32;
        }
        elements.push(Element::new(kind, &nodes[..kind.n_nodes()]));
        start = end;
    }
    Ok(elements)
}

/// The scalar cell arrays: `component` and `element_id` into `mesh`; returns the component
/// table (from the `component_names:` array), the other arrays in file order, and whether a
/// `component` array was there.
#[allow(clippy::type_complexity)]
fn cell_arrays(
    cell: Vec<Attribute>,
    mesh: &mut Mesh,
    path: &Path,
) -> Result<(Option<Vec<Component>>, Vec<(String, Vec<f64>)>, bool), VtuError> {
    let ne = mesh.elements.len();
    let mut table: Option<Vec<Component>> = None;
    let mut cell_data = Vec::new();
    let mut have_component = false;
    for attr in cell {
        let Attribute::DataArray(a) = attr else {
            continue;
        };
        if a.elem.num_comp() != 1 {
            continue;
        }
        let values: Vec<f64> = a
            .data
            .cast_into::<f64>()
            .ok_or_else(|| bad_array(path, &a.name, "not numeric".into()))?;
        if values.len() != ne {
            return Err(bad_array(
                path,
                &a.name,
                format!("{} values for {ne} cells", values.len()),
            ));
        }
        if let Some(rest) = a.name.strip_prefix(COMPONENT_NAMES_PREFIX) {
            table = Some(parse_component_table(rest).map_err(|r| bad_array(path, &a.name, r))?);
            continue;
        }
        match a.name.as_str() {
            "component" => {
                have_component = true;
                for (i, v) in values.iter().enumerate() {
                    if !(v.fract() == 0.0 && *v >= 0.0 && *v < f64::from(u16::MAX)) {
                        return Err(bad_array(
                            path,
                            "component",
                            format!("cell {i} has component {v}"),
                        ));
                    }
                    mesh.element_component[i] = *v as u16;
                }
            }
            "element_id" => {
                mesh.element_ids =
                    ids_from(&values).map_err(|r| bad_array(path, "element_id", r))?
            }
            _ => cell_data.push((a.name, values)),
        }
    }
    Ok((table, cell_data, have_component))
}

/// The `node_id` point array, if there is one, into `mesh.node_ids`.
fn point_ids(point: Vec<Attribute>, mesh: &mut Mesh, path: &Path) -> Result<(), VtuError> {
    let nn = mesh.nodes.len();
    for attr in point {
        let Attribute::DataArray(a) = attr else {
            continue;
        };
        if a.name == "node_id" && a.elem.num_comp() == 1 {
            let values: Vec<f64> = a
                .data
                .cast_into::<f64>()
                .ok_or_else(|| bad_array(path, "node_id", "not numeric".into()))?;
            if values.len() != nn {
                return Err(bad_array(
                    path,
                    "node_id",
                    format!("{} values for {nn} points", values.len()),
                ));
            }
            mesh.node_ids = ids_from(&values).map_err(|r| bad_array(path, "node_id", r))?;
        }
    }
    Ok(())
}

/// The mesh's components: `components` if given, else the file's `table`, else one
/// `COMPONENT_<i>` per component index used; the list must cover every index.
fn component_list(
    mesh: &Mesh,
    have_component: bool,
    components: Option<&[Component]>,
    table: Option<Vec<Component>>,
    path: &Path,
) -> Result<Vec<Component>, VtuError> {
    let ne = mesh.elements.len();
    let n_comp = if have_component || ne > 0 {
        mesh.element_component
            .iter()
            .map(|&c| c as usize + 1)
            .max()
            .unwrap_or(0)
    } else {
        0
    };
    Ok(match components.map(<[Component]>::to_vec).or(table) {
        Some(list) => {
            if list.len() < n_comp {
                return Err(bad_array(
                    path,
                    "component",
                    format!(
                        "component index {} but only {} component names",
                        n_comp - 1,
                        list.len()
                    ),
                ));
            }
            list
        }
        None => (0..n_comp)
            .map(|i| Component {
                name: format!("COMPONENT_{i}"),
                kind: ComponentKind::Bulk,
            })
            .collect(),
    })
}

fn ids_from(values: &[f64]) -> Result<Vec<u64>, String> {
    values
        .iter()
        .map(|&v| {
            if v.fract() == 0.0 && (1.0..=9.007e15).contains(&v) {
                Ok(v as u64)
            } else {
                Err(format!("{v} is not a positive integer id"))
            }
        })
        .collect()
}

fn parse_component_table(s: &str) -> Result<Vec<Component>, String> {
    if s.is_empty() {
        return Ok(Vec::new());
    }
    s.split(',')
        .map(|part| {
            let (name, kind) = part
                .split_once('/')
                .ok_or(format!("`{part}` is not NAME/kind"))?;
            let kind = match kind {
                "thin" => ComponentKind::Thin,
                "bulk" => ComponentKind::Bulk,
                k => return Err(format!("unknown component kind `{k}`")),
            };
            validate_name(name).map_err(|e| format!("component name `{name}`: {e}"))?;
            Ok(Component {
                name: name.to_string(),
                kind,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn mixed_mesh() -> Mesh {
        let mut m = Mesh::new();
        for z in 0..3 {
            for (x, y) in [(0., 0.), (1., 0.), (1., 1.), (0., 1.)] {
                m.add_node([x, y, z as f64]);
            }
        }
        let top = m.add_node([0.5, 0.5, 3.0]);
        let a = m.add_component("AORTA", ComponentKind::Thin);
        let lv = m.add_component("LV", ComponentKind::Bulk);
        m.add_element(a, Element::hex([0, 1, 2, 3, 4, 5, 6, 7]));
        m.add_element(lv, Element::wedge([4, 5, 6, 8, 9, 10]));
        m.add_element(
            lv,
            Element::new(ElementKind::Pyramid5, &[8, 9, 10, 11, top]),
        );
        m.add_element(a, Element::tet([4, 6, 7, 11]));
        m.node_ids = m.node_ids.iter().map(|i| i + 100).collect();
        m.element_ids = vec![5, 6, 70, 8];
        m
    }

    #[test]
    fn vtu_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("m.vtu");
        let m = mixed_mesh();
        let loss: Vec<f64> = vec![0.5, 1.5, 2.5, f64::NAN];
        write_vtu(&m, &path, &[("loss", &loss)]).expect("write");
        let back = read_vtu_with(&path, None).expect("read");
        let b = &back.mesh;
        assert_eq!(b.nodes, m.nodes);
        assert_eq!(b.node_ids, m.node_ids);
        assert_eq!(b.elements, m.elements, "wedge order must be restored");
        assert_eq!(b.element_ids, m.element_ids);
        assert_eq!(b.element_component, m.element_component);
        assert_eq!(b.components, m.components);
        let names: Vec<&str> = back.cell_data.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            ["scaled_jacobian", "volume", "skew", "thickness", "loss"]
        );
        let sj = &back.cell_data[0].1;
        assert!((sj[0] - 1.0).abs() < 1e-12, "{sj:?}");
        assert!(sj.iter().all(|&v| v > 0.5 && v <= 1.0 + 1e-12), "{sj:?}");
        assert_eq!(back.cell_data[4].1[..3], loss[..3]);
        assert!(back.cell_data[4].1[3].is_nan());
    }

    #[test]
    fn vtu_writer_rejects_bad_extras_and_names() {
        let m = mixed_mesh();
        let short = [1.0];
        assert!(matches!(
            to_vtu_bytes(&m, &[("x", &short)]),
            Err(VtuError::ExtraLength { .. })
        ));
        let ok = [1.0; 4];
        assert!(matches!(
            to_vtu_bytes(&m, &[("volume", &ok)]),
            Err(VtuError::BadArrayName { .. })
        ));
        assert!(matches!(
            to_vtu_bytes(&m, &[("a<b", &ok)]),
            Err(VtuError::BadArrayName { .. })
        ));
        let mut m2 = m.clone();
        m2.components[0].name = "A,B".into();
        assert!(matches!(
            to_vtu_bytes(&m2, &[]),
            Err(VtuError::BadComponentName { .. })
        ));
    }

    #[test]
    fn point_vectors_are_written_as_three_component_arrays_and_read_back_past() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("m.vtu");
        let m = mixed_mesh();
        let disp: Vec<[f64; 3]> = (0..m.nodes.len()).map(|i| [i as f64, 0.5, -1.0]).collect();
        write_vtu_with(&m, &path, &[], &[("displacement", &disp)]).expect("write");
        let text = std::fs::read_to_string(&path).expect("read");
        let tag = text
            .split('<')
            .find(|t| t.contains("Name=\"displacement\""))
            .expect("the array");
        assert!(tag.contains("NumberOfComponents=\"3\""), "{tag}");
        assert!(tag.contains("Float64"), "{tag}");
        let back = read_vtu(&path).expect("read back");
        assert_eq!(back.nodes, m.nodes);
        assert_eq!(back.node_ids, m.node_ids);
        assert!(matches!(
            to_vtu_bytes_with(&m, &[], &[("d", &disp[..2])]),
            Err(VtuError::PointLength { .. })
        ));
        assert!(matches!(
            to_vtu_bytes_with(&m, &[], &[("node_id", &disp)]),
            Err(VtuError::BadArrayName { .. })
        ));
        // Without point arrays the bytes are those of `to_vtu_bytes`.
        assert_eq!(
            to_vtu_bytes_with(&m, &[], &[]).expect("with"),
            to_vtu_bytes(&m, &[]).expect("plain")
        );
    }

    #[test]
    fn vtu_reader_rejects_garbage_without_panicking() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("bad.vtu");
        for text in [
            "",
            "not xml",
            "<VTKFile type=\"UnstructuredGrid\" version=\"1.0\"><UnstructuredGrid></UnstructuredGrid></VTKFile>",
            "<VTKFile type=\"PolyData\" version=\"1.0\"><PolyData><Piece NumberOfPoints=\"0\"></Piece></PolyData></VTKFile>",
        ] {
            std::fs::write(&path, text).expect("write");
            assert!(read_vtu(&path).is_err(), "{text}");
        }
        assert!(matches!(
            read_vtu(&dir.path().join("missing.vtu")),
            Err(VtuError::Read { .. })
        ));
    }

    #[test]
    fn component_names_supplied_by_caller() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("m.vtu");
        write_vtu(&mixed_mesh(), &path, &[]).expect("write");
        let names = [
            Component {
                name: "X".into(),
                kind: ComponentKind::Bulk,
            },
            Component {
                name: "Y".into(),
                kind: ComponentKind::Thin,
            },
        ];
        let back = read_vtu_with(&path, Some(&names)).expect("read");
        assert_eq!(back.mesh.components, names);
        let too_few = &names[..1];
        assert!(read_vtu_with(&path, Some(too_few)).is_err());
    }
}
