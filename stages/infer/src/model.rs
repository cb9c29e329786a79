//! Model artifacts: loading weights (burnpack `.bpk` or a reference PyTorch checkpoint),
//! PyTorch import, and running the net plus the geometric head on plain arrays.
//!
//! # Artifact folder
//! `<dir>/config.json` ([`NetConfig`]), `<dir>/weights.bpk`, `<dir>/MODEL.md` (provenance).
//! The trained default ships in `fea_templates/default-coarse/model`; tests build seeded random
//! weights in the test, and [`Weights::Seeded`] names such an untrained model explicitly.
//!
//! # PyTorch checkpoints
//! The reference saves `{"model": state_dict, …}` (`load_model`, `dcvm/io/torch_exp_io.py`). Its
//! keys carry the `nn.Sequential` index of the convolution inside a block
//! (`norm_lrelu_conv_c2.2.weight`); one remapping, `^(.+)\.\d+\.weight$ → $1.weight`, gives our
//! field names. burn-store's contiguous index renumbering is turned off (it would rewrite `.2.` to
//! `.0.`). burn-store's PyTorch adapter renames `weight`/`bias` to `gamma`/`beta` for BatchNorm,
//! LayerNorm, GroupNorm and RmsNorm but not InstanceNorm (burn-store 0.22 `adapter.rs`); that does
//! not matter here: the reference's InstanceNorms are non-affine and have no tensors.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::store::{BurnpackStore, ModuleSnapshot, PytorchStore};
use burn::tensor::{Bytes, Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::InferError;
use crate::backend::{self, BackendKind};
use crate::field::{self, BsplineGrid};
use crate::net::{HeartNet, NetConfig};

/// Where a model's weights come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Weights {
    /// A burnpack file written by [`import_torch`] or by training.
    Burnpack { path: PathBuf },
    /// A reference PyTorch checkpoint (state dict under `model`), imported on load.
    Torch { path: PathBuf },
    /// Freshly initialised, **untrained** weights from a seed (the reference's initialisation, see
    /// [`crate::net`]). For tests and benchmarks only; the displacement is ≈ 0.
    Seeded { seed: u64 },
}

/// A model: architecture plus weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelFiles {
    pub config: NetConfig,
    pub weights: Weights,
}

impl ModelFiles {
    /// Reads an artifact folder: `config.json` (defaults when absent) and `weights.bpk`, else
    /// `weights.pt`.
    pub fn from_dir(dir: &Path) -> Result<ModelFiles, InferError> {
        let cfg_path = dir.join(CONFIG_JSON);
        let config = if cfg_path.exists() {
            let text = std::fs::read_to_string(&cfg_path).map_err(|source| InferError::Io {
                path: cfg_path.clone(),
                source,
            })?;
            serde_json::from_str(&text).map_err(|e| InferError::Model {
                path: cfg_path.clone(),
                reason: format!("bad config.json: {e}"),
            })?
        } else {
            NetConfig::default()
        };
        let bpk = dir.join(WEIGHTS_BPK);
        let pt = dir.join(WEIGHTS_PT);
        let weights = if bpk.exists() {
            Weights::Burnpack { path: bpk }
        } else if pt.exists() {
            Weights::Torch { path: pt }
        } else {
            return Err(InferError::Model {
                path: dir.to_path_buf(),
                reason: "no weights.bpk or weights.pt (hint: run `pipeline import-torch`)".into(),
            });
        };
        Ok(ModelFiles { config, weights })
    }

    /// The crop the model was trained on, from `input.json` beside the weight file
    /// (`{"size": 64, "spacing_mm": 2.5}`, written by `pipeline train`); `None` when absent
    /// (reference checkpoints: the bundle's crop, 128³ at 1.25 mm).
    pub fn input_spec(&self) -> Result<Option<InputSpec>, InferError> {
        let (Weights::Burnpack { path } | Weights::Torch { path }) = &self.weights else {
            return Ok(None);
        };
        let p = path.with_file_name(INPUT_JSON);
        if !p.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&p).map_err(|source| InferError::Io {
            path: p.clone(),
            source,
        })?;
        let spec: InputSpec = serde_json::from_str(&text).map_err(|e| InferError::Model {
            path: p.clone(),
            reason: format!("bad {INPUT_JSON}: {e}"),
        })?;
        if spec.size < 16
            || !spec.size.is_multiple_of(16)
            || !(spec.spacing_mm > 0.0 && spec.spacing_mm.is_finite())
        {
            return Err(InferError::Model {
                path: p,
                reason: format!("implausible input {spec:?}"),
            });
        }
        Ok(Some(spec))
    }

    /// BLAKE3 over the config (canonical JSON), the input spec if any, and the weight file
    /// bytes, or the seed.
    pub fn digest(&self) -> Result<String, InferError> {
        let mut h = blake3::Hasher::new();
        h.update(
            serde_json::to_string(&self.config)
                .unwrap_or_default()
                .as_bytes(),
        );
        if let Some(spec) = self.input_spec()? {
            h.update(serde_json::to_string(&spec).unwrap_or_default().as_bytes());
        }
        match &self.weights {
            Weights::Burnpack { path } | Weights::Torch { path } => {
                let bytes = std::fs::read(path).map_err(|source| InferError::Io {
                    path: path.clone(),
                    source,
                })?;
                h.update(&bytes);
            }
            Weights::Seeded { seed } => {
                h.update(format!("seeded:{seed}").as_bytes());
            }
        }
        Ok(h.finalize().to_hex().to_string())
    }
}

/// File beside the weights that records the model's input crop.
pub const INPUT_JSON: &str = "input.json";

/// The net's configuration in a model folder ([`ModelFiles::from_dir`]).
pub const CONFIG_JSON: &str = "config.json";
/// Weights in burn's burnpack format (read first).
pub const WEIGHTS_BPK: &str = "weights.bpk";
/// Weights as a PyTorch state dict (read when there is no burnpack).
pub const WEIGHTS_PT: &str = "weights.pt";

/// The crop grid a model expects.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSpec {
    pub size: usize,
    pub spacing_mm: f64,
    /// The intensity normalisation the model was trained with ([`tavr_volume::intensity`]);
    /// absent (off) in models trained on unscaled crops.
    #[serde(default, skip_serializing_if = "tavr_volume::Normalise::is_off")]
    pub normalise: tavr_volume::Normalise,
    /// The heart stage's re-centring passes the model is meant to be run with
    /// (`HeartParams::recentre_passes`): a model trained on crops placed around the heart
    /// (`pipeline train --centre-jitter-mm`) records 1; absent (0) for a model trained on the
    /// locator's crops, which has learnt the locator's bias.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recentre_passes: Option<u32>,
}

/// A loaded heart net on a device.
#[derive(Debug)]
pub struct HeartModel {
    net: HeartNet,
    device: Device,
    config: NetConfig,
    backend: BackendKind,
}

/// Output of [`HeartModel::predict`].
#[derive(Clone, Debug)]
pub struct Prediction {
    /// Grid size `N`.
    pub n: usize,
    /// Logits `[3, N³]` (C order D, H, W).
    pub logits: Vec<f32>,
    /// Control points `[3, M³]`.
    pub control_points: Vec<f32>,
    /// Final displacement `[3, N³]`, normalised units, channel 0 = W.
    pub field: Vec<f32>,
    /// Seconds spent in the U-Net and in the geometric head.
    pub net_s: f64,
    pub field_s: f64,
}

impl HeartModel {
    /// Loads `files` onto `backend`'s device.
    pub fn load(files: &ModelFiles, backend: BackendKind) -> Result<HeartModel, InferError> {
        let device = backend::device_for(backend)?;
        let net = match &files.weights {
            Weights::Seeded { seed } => {
                device.seed(*seed);
                files.config.init(&device)
            }
            Weights::Burnpack { path } => {
                let bytes = std::fs::read(path).map_err(|source| InferError::Io {
                    path: path.clone(),
                    source,
                })?;
                let mut net = files.config.init(&device);
                let mut store = BurnpackStore::from_bytes(Some(Bytes::from_bytes_vec(bytes)));
                let res = net.load_from(&mut store).map_err(|e| InferError::Model {
                    path: path.clone(),
                    reason: e.to_string(),
                })?;
                check_apply(
                    path,
                    &res.missing.iter().map(|m| m.0.clone()).collect::<Vec<_>>(),
                    &res.unused,
                    &res.errors,
                )?;
                net
            }
            Weights::Torch { path } => load_torch(path, &files.config, &device)?,
        };
        Ok(HeartModel {
            net,
            device,
            config: files.config.clone(),
            backend,
        })
    }

    pub fn config(&self) -> &NetConfig {
        &self.config
    }

    pub fn backend(&self) -> BackendKind {
        self.backend
    }

    /// Writes the weights as burnpack bytes.
    pub fn to_burnpack(&self) -> Result<Vec<u8>, InferError> {
        let mut store = BurnpackStore::from_bytes(None);
        self.net
            .save_into(&mut store)
            .map_err(|e| InferError::Model {
                path: PathBuf::from("<memory>"),
                reason: e.to_string(),
            })?;
        let bytes = store.get_bytes().map_err(|e| InferError::Model {
            path: PathBuf::from("<memory>"),
            reason: e.to_string(),
        })?;
        Ok(bytes.to_vec())
    }

    /// U-Net logits for an `N³` input in C order (D, H, W) = crop axes (R, A, S).
    pub fn logits(&self, input: &[f32], n: usize) -> Result<Vec<f32>, InferError> {
        check_input(input, n)?;
        if self.backend == BackendKind::Flex {
            // The fused host forward (crate::host_forward); burn ops elsewhere.
            return Ok(crate::host_forward::forward(
                &self.net,
                input,
                n,
                &self.device,
            ));
        }
        let x = Tensor::<5>::from_data(
            TensorData::new(input.to_vec(), [1, 1, n, n, n]),
            &self.device,
        );
        let y = self.net.forward_with(x, false, false);
        y.into_data()
            .try_to_vec::<f32>()
            .map_err(|e| InferError::Backend {
                reason: format!("{e:?}"),
            })
    }

    /// Net, control points, B-spline velocity and scaling and squaring.
    pub fn predict(&self, input: &[f32], n: usize, steps: u32) -> Result<Prediction, InferError> {
        let t0 = Instant::now();
        let logits = self.logits(input, n)?;
        let net_s = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let grid = BsplineGrid::reference(n);
        let (control_points, field) = field::logits_to_field(&logits, &grid, steps);
        Ok(Prediction {
            n,
            logits,
            control_points,
            field,
            net_s,
            field_s: t1.elapsed().as_secs_f64(),
        })
    }

    /// The burn net, for training code in this workspace (stages/train).
    pub fn net(&self) -> &HeartNet {
        &self.net
    }
}

fn check_input(input: &[f32], n: usize) -> Result<(), InferError> {
    if n < 16 || !n.is_multiple_of(16) {
        return Err(InferError::InputSize {
            n,
            reason: "must be a positive multiple of 16".into(),
        });
    }
    if input.len() != n * n * n {
        return Err(InferError::InputSize {
            n,
            reason: format!("got {} values, expected {}", input.len(), n * n * n),
        });
    }
    Ok(())
}

fn check_apply(
    path: &Path,
    missing: &[String],
    unused: &[String],
    errors: &[impl std::fmt::Display],
) -> Result<(), InferError> {
    if missing.is_empty() && unused.is_empty() && errors.is_empty() {
        return Ok(());
    }
    let errs: Vec<String> = errors.iter().map(|e| e.to_string()).collect();
    Err(InferError::Model {
        path: path.to_path_buf(),
        reason: format!(
            "weights do not match the architecture: missing {missing:?}, unused {unused:?}, errors {errs:?} \
             (hint: check base width / n_out in config.json)"
        ),
    })
}

fn load_torch(path: &Path, config: &NetConfig, device: &Device) -> Result<HeartNet, InferError> {
    let mut net = config.init(device);
    let mut store = PytorchStore::from_file(path)
        .with_top_level_key("model")
        .map_indices_contiguous(false)
        .with_key_remapping(r"^(.+)\.\d+\.weight$", "$1.weight");
    let res = net.load_from(&mut store).map_err(|e| InferError::Model {
        path: path.to_path_buf(),
        reason: format!("{e} (hint: the state dict must be under the key `model`, and the base width / n_out must match the checkpoint)"),
    })?;
    check_apply(
        path,
        &res.missing.iter().map(|m| m.0.clone()).collect::<Vec<_>>(),
        &res.unused,
        &res.errors,
    )?;
    Ok(net)
}

/// What [`import_torch`] did.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ImportReport {
    pub tensors: usize,
    pub params: usize,
    pub out: PathBuf,
    pub bytes: usize,
}

/// Converts a reference checkpoint (`{"model": state_dict}`) to a burnpack file, atomically.
/// All 26 tensors must map and none may be left over.
pub fn import_torch(
    checkpoint: &Path,
    config: &NetConfig,
    out: &Path,
) -> Result<ImportReport, InferError> {
    let device = backend::device();
    let net = load_torch(checkpoint, config, &device)?;
    let model = HeartModel {
        net,
        device,
        config: config.clone(),
        backend: BackendKind::Flex,
    };
    let bytes = model.to_burnpack()?;
    tavr_mesh::fsutil::atomic_write(out, &bytes).map_err(|source| InferError::Io {
        path: out.to_path_buf(),
        source,
    })?;
    Ok(ImportReport {
        tensors: count_tensors(&model.net),
        params: model.net.num_params(),
        out: out.to_path_buf(),
        bytes: bytes.len(),
    })
}

fn count_tensors(net: &HeartNet) -> usize {
    net.collect(None, None, false).len()
}
