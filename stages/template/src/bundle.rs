//! Template bundles: a folder with `bundle.yaml` (manifest), the template mesh (`template.inp`,
//! flat Abaqus deck with one element set per component and landmark node sets) and, for people,
//! `template.vtu`.
//!
//! The manifest is YAML because users edit it next to their cohort files; it is parsed only
//! here (serde_yaml_ng, the maintained drop-in for the deprecated serde_yaml).
//!
//! # Frames
//! Template nodes are RAS millimetres relative to the crop centre: a crop of `crop.size`³ voxels
//! at `crop.spacing_mm` centred on a study's ROI sees the template at its intended place when the
//! template is translated by that ROI centre.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tavr_mesh::{ComponentKind, Mesh};

use crate::procedural::{Resolution, Template};

/// Manifest file name.
pub const MANIFEST: &str = "bundle.yaml";
/// Template mesh file name.
pub const MESH_FILE: &str = "template.inp";
/// Human-viewable copy of the template mesh.
pub const VTU_FILE: &str = "template.vtu";

/// Errors of bundle IO.
#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error("failed to read `{path}`")]
    Io {
        path: PathBuf,
        #[source]
        err: std::io::Error,
    },
    #[error("invalid bundle manifest `{path}`: {msg}")]
    Manifest { path: PathBuf, msg: String },
    #[error("failed to read template mesh `{path}`")]
    Mesh {
        path: PathBuf,
        #[source]
        err: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error("bundle `{path}`: {msg}")]
    Inconsistent { path: PathBuf, msg: String },
    #[error("failed to write bundle file `{path}`")]
    Write {
        path: PathBuf,
        #[source]
        err: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// Crop geometry the network of this bundle expects.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CropSpec {
    /// Crop edge length in voxels (cubic).
    pub size: usize,
    /// Isotropic voxel spacing (mm).
    pub spacing_mm: f64,
}

/// One component of the template.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComponentSpec {
    /// Element-set name in the mesh file.
    pub name: String,
    /// `thin` (layered hexes; base surface = bottom faces, nodes 1–4) or `bulk` (outer surface).
    pub kind: ComponentKindSpec,
}

/// Serialised component kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ComponentKindSpec {
    Thin,
    Bulk,
}

impl From<ComponentKindSpec> for ComponentKind {
    fn from(k: ComponentKindSpec) -> ComponentKind {
        match k {
            ComponentKindSpec::Thin => ComponentKind::Thin,
            ComponentKindSpec::Bulk => ComponentKind::Bulk,
        }
    }
}

/// Landmarks as external node ids (1-based, as in the mesh file).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LandmarkIds {
    pub commissures: [u64; 3],
    pub hinges: [u64; 3],
    pub tips: [u64; 3],
}

/// The `bundle.yaml` manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Bundle name.
    pub name: String,
    /// Bundle format/content version.
    pub version: u32,
    /// How the mesh was made (for provenance).
    pub generator: String,
    /// Coordinate frame of the mesh nodes (free text, for people).
    pub frame: String,
    /// Crop the network expects.
    pub crop: CropSpec,
    /// HU window mapped to [0, 1] before the network ([−158, 864] for DeepCarve: Pak et al.,
    /// IEEE TMI 2024, §V-A).
    pub hu_window: [f64; 2],
    /// Mesh file, relative to the bundle folder.
    pub mesh: String,
    /// blake3 of the mesh file.
    pub mesh_digest: String,
    /// Node and element counts (checked on load).
    pub n_nodes: usize,
    pub n_elements: usize,
    /// Components, in element-set order.
    pub components: Vec<ComponentSpec>,
    /// Landmark node ids.
    pub landmarks: LandmarkIds,
    /// The heart model folder that serves this bundle, relative to the bundle folder (e.g.
    /// `../default-coarse/model`: one model for both shipped bundles, no copy of the weights).
    /// Absent: the bundle's own `model/` folder, if it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<String>,
}

/// A loaded bundle.
#[derive(Debug, Clone)]
pub struct Bundle {
    /// Folder it was loaded from.
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// Template mesh with component kinds from the manifest.
    pub mesh: Mesh,
    /// Landmarks as node indices into `mesh.nodes`.
    pub landmark_indices: crate::Landmarks,
    /// blake3 over the manifest and every file it names: enters cache keys.
    pub digest: String,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> BundleError + '_ {
    move |err| BundleError::Io {
        path: path.to_path_buf(),
        err,
    }
}

/// Reads and checks `dir/bundle.yaml` alone (no mesh): the manifest and its raw bytes.
fn read_manifest_bytes(dir: &Path) -> Result<(Manifest, Vec<u8>), BundleError> {
    let mpath = dir.join(MANIFEST);
    let mbytes = std::fs::read(&mpath).map_err(io_err(&mpath))?;
    let text = std::str::from_utf8(&mbytes).map_err(|e| BundleError::Manifest {
        path: mpath.clone(),
        msg: format!("not UTF-8: {e}"),
    })?;
    let manifest: Manifest = serde_yaml_ng::from_str(text).map_err(|e| BundleError::Manifest {
        path: mpath.clone(),
        msg: e.to_string(),
    })?;
    if manifest.mesh.contains("..") || Path::new(&manifest.mesh).is_absolute() {
        return Err(BundleError::Manifest {
            path: mpath,
            msg: format!("mesh path `{}` must stay inside the bundle", manifest.mesh),
        });
    }
    if let Some(m) = &manifest.model
        && (m.is_empty() || Path::new(m).is_absolute())
    {
        return Err(BundleError::Manifest {
            path: mpath,
            msg: format!(
                "field `model`: `{}` must be a folder relative to the bundle (e.g. `../default-coarse/model`)",
                m.escape_debug()
            ),
        });
    }
    Ok((manifest, mbytes))
}

impl Manifest {
    /// Reads and checks the manifest of the bundle folder `dir` without loading its mesh.
    pub fn read(dir: &Path) -> Result<Manifest, BundleError> {
        read_manifest_bytes(dir).map(|(m, _)| m)
    }

    /// The folder named by `model`, resolved against the bundle folder `dir` (lexically: `..`
    /// removes the previous component), or `None` when the manifest names none.
    pub fn model_dir(&self, dir: &Path) -> Option<PathBuf> {
        use std::path::Component;
        let rel = self.model.as_deref()?;
        let mut out = PathBuf::new();
        for c in dir.join(rel).components() {
            match c {
                Component::CurDir => {}
                Component::ParentDir => {
                    out.pop();
                }
                other => out.push(other.as_os_str()),
            }
        }
        Some(out)
    }
}

impl Bundle {
    /// Loads and checks a bundle folder.
    pub fn load(dir: &Path) -> Result<Bundle, BundleError> {
        let (manifest, mbytes) = read_manifest_bytes(dir)?;
        let mesh_path = dir.join(&manifest.mesh);
        let mesh_bytes = std::fs::read(&mesh_path).map_err(io_err(&mesh_path))?;
        let mesh_digest = blake3::hash(&mesh_bytes).to_hex().to_string();
        if mesh_digest != manifest.mesh_digest {
            return Err(BundleError::Inconsistent {
                path: mesh_path,
                msg: format!(
                    "digest {mesh_digest} does not match the manifest's {} (hint: rebuild the bundle or update mesh_digest)",
                    manifest.mesh_digest
                ),
            });
        }
        let text = String::from_utf8(mesh_bytes).map_err(|e| BundleError::Mesh {
            path: mesh_path.clone(),
            err: Box::new(e),
        })?;
        let mut mesh = tavr_mesh::inp::parse_inp(&text)
            .map_err(|e| BundleError::Mesh {
                path: mesh_path.clone(),
                err: Box::new(e),
            })?
            .mesh;
        let incons = |msg: String| BundleError::Inconsistent {
            path: dir.to_path_buf(),
            msg,
        };
        if mesh.nodes.len() != manifest.n_nodes || mesh.elements.len() != manifest.n_elements {
            return Err(incons(format!(
                "mesh has {} nodes and {} elements, manifest says {} and {}",
                mesh.nodes.len(),
                mesh.elements.len(),
                manifest.n_nodes,
                manifest.n_elements
            )));
        }
        for spec in &manifest.components {
            let c = mesh.component_index(&spec.name).ok_or_else(|| {
                incons(format!(
                    "component `{}` is not an element set of the mesh",
                    spec.name
                ))
            })?;
            mesh.components[c as usize].kind = spec.kind.into();
        }
        let index_of = |id: u64| -> Result<u32, BundleError> {
            mesh.node_ids
                .iter()
                .position(|&n| n == id)
                .map(|i| i as u32)
                .ok_or_else(|| incons(format!("landmark node id {id} is not in the mesh")))
        };
        let lm = &manifest.landmarks;
        let map3 = |ids: [u64; 3]| -> Result<[u32; 3], BundleError> {
            Ok([index_of(ids[0])?, index_of(ids[1])?, index_of(ids[2])?])
        };
        let landmark_indices = crate::Landmarks {
            commissures: map3(lm.commissures)?,
            hinges: map3(lm.hinges)?,
            tips: map3(lm.tips)?,
        };
        let mut h = blake3::Hasher::new();
        h.update(&mbytes);
        h.update(mesh_digest.as_bytes());
        let digest = h.finalize().to_hex().to_string();
        Ok(Bundle {
            dir: dir.to_path_buf(),
            manifest,
            mesh,
            landmark_indices,
            digest,
        })
    }
}

/// Name of the bundle generated for a resolution.
pub fn default_bundle_name(res: Resolution) -> String {
    match res {
        Resolution::Fine => "default".to_string(),
        Resolution::Coarse => "default-coarse".to_string(),
    }
}

/// Writes a generated template as a bundle into `dir` (created if missing). Every file is
/// written atomically; the manifest is written last, so a folder with a manifest is complete.
pub fn write_bundle(dir: &Path, t: &Template) -> Result<Manifest, BundleError> {
    write_bundle_with_model(dir, t, None)
}

/// [`write_bundle`] with the manifest's `model` field: a model folder relative to `dir` that
/// serves this bundle (`fea_templates/default` names `../default-coarse/model`).
pub fn write_bundle_with_model(
    dir: &Path,
    t: &Template,
    model: Option<&str>,
) -> Result<Manifest, BundleError> {
    if let Some(m) = model
        && (m.is_empty() || Path::new(m).is_absolute())
    {
        return Err(BundleError::Manifest {
            path: dir.join(MANIFEST),
            msg: format!(
                "field `model`: `{}` must be a folder relative to the bundle",
                m.escape_debug()
            ),
        });
    }
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let werr = |path: &Path| {
        let path = path.to_path_buf();
        move |err: Box<dyn std::error::Error + Send + Sync>| BundleError::Write { path, err }
    };
    let mesh_path = dir.join(MESH_FILE);
    let heading = format!(
        "TAVR pipeline default heart template ({} resolution), RAS mm, centred on the crop centre",
        t.resolution
    );
    let text = tavr_mesh::inp::to_inp_string(&t.mesh, Some(&heading))
        .map_err(|e| werr(&mesh_path)(Box::new(e)))?;
    tavr_mesh::fsutil::atomic_write(&mesh_path, text.as_bytes())
        .map_err(|e| werr(&mesh_path)(Box::new(e)))?;
    let vtu_path = dir.join(VTU_FILE);
    tavr_mesh::vtu::write_vtu(&t.mesh, &vtu_path, &[]).map_err(|e| werr(&vtu_path)(Box::new(e)))?;
    let id = |i: u32| t.mesh.node_ids[i as usize];
    let lm = &t.landmarks;
    let manifest = Manifest {
        name: default_bundle_name(t.resolution),
        version: 1,
        generator: match model {
            None => format!("pipeline template build --resolution {}", t.resolution),
            Some(m) => format!(
                "pipeline template build --resolution {} --model {m}",
                t.resolution
            ),
        },
        frame: "RAS millimetres relative to the crop centre (bounding-box centre of the mesh at the origin)"
            .to_string(),
        crop: CropSpec { size: 128, spacing_mm: 1.25 },
        hu_window: [-158.0, 864.0],
        mesh: MESH_FILE.to_string(),
        mesh_digest: blake3::hash(text.as_bytes()).to_hex().to_string(),
        n_nodes: t.mesh.nodes.len(),
        n_elements: t.mesh.elements.len(),
        components: t
            .mesh
            .components
            .iter()
            .map(|c| ComponentSpec {
                name: c.name.clone(),
                kind: match c.kind {
                    ComponentKind::Thin => ComponentKindSpec::Thin,
                    ComponentKind::Bulk => ComponentKindSpec::Bulk,
                },
            })
            .collect(),
        landmarks: LandmarkIds {
            commissures: lm.commissures.map(id),
            hinges: lm.hinges.map(id),
            tips: lm.tips.map(id),
        },
        model: model.map(str::to_string),
    };
    let mpath = dir.join(MANIFEST);
    let yaml = serde_yaml_ng::to_string(&manifest).map_err(|e| BundleError::Manifest {
        path: mpath.clone(),
        msg: e.to_string(),
    })?;
    let yaml = format!(
        "# Template bundle manifest (see ARCHITECTURE.md, \"Template bundles\").\n# Generated by `{}`; do not edit the digests by hand.\n{yaml}",
        manifest.generator
    );
    tavr_mesh::fsutil::atomic_write(&mpath, yaml.as_bytes())
        .map_err(|e| werr(&mpath)(Box::new(e)))?;
    Ok(manifest)
}
