//! The training loop: Adam, batch 1, deterministic per step, checkpointed and resumable.
//!
//! # Determinism and resuming
//! Every random choice of step `k` comes from streams keyed by `(seed, k)`: the study order
//! (a per-epoch permutation), the augmentation, and the dropout masks (the device RNG is
//! re-seeded before each forward pass). A checkpoint holds the weights, the Adam state and the
//! loss history; resuming from it replays steps `k+1…` exactly as an uninterrupted run would.
//! burn keys the Adam state by random parameter ids, so a checkpoint also records the ids in
//! module order and a resumed net takes them over.
//!
//! # Artifact folder (`out`)
//! `config.json` (net), `weights.bpk` (best validation CD so far), `train.json` (what was run,
//! on which studies, the loss history summary), `log.csv` (every step), `val.csv`, and
//! `checkpoint/` (latest checkpoint, replaced atomically). Every file is written atomically.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::store::{BurnpackStore, ModuleSnapshot};
use burn::tensor::{Bytes, Device, Tensor, TensorData};
use rand::Rng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use tavr_infer::net::HeartNet;
use tavr_infer::{BsplineGrid, NetConfig};

use crate::TrainError;
use crate::augment;
use crate::data::CropCentre;
use crate::data::{LabelledStudy, Sample};
use crate::eval::Prepared;
use crate::geometry::rng_for;
use crate::loss::LossWeights;
// Defined below this module so that eval and plot need not import it.
pub use crate::params::{StepRecord, TrainParams, ValRecord};

/// What a checkpoint holds besides tensors (`checkpoint/state.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Steps done (the next step to run).
    pub next_step: usize,
    pub params: TrainParams,
    pub train_ids: Vec<String>,
    pub val_ids: Vec<String>,
    pub history: Vec<StepRecord>,
    pub validations: Vec<ValRecord>,
    pub best_cd_mm: Option<f64>,
    pub elapsed_s: f64,
    /// Parameter ids of the net in module order (the Adam state is keyed by them).
    pub param_ids: Vec<u64>,
    /// Changes of learning rate or loss weights made on resume (fine-tuning phases), in order;
    /// `params` holds the current values.
    #[serde(default)]
    pub changes: Vec<ParamChange>,
}

/// A change of the optimisation settings from `step` on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamChange {
    pub step: usize,
    pub lr: f64,
    pub loss: LossWeights,
    /// The locator atlas from this step on, when it changed ([`TrainParams::locator`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub locator: Option<String>,
}

/// Progress events for the CLI.
pub enum Event<'a> {
    Started { next_step: usize, total: usize },
    Step(&'a StepRecord),
    Validated(&'a ValRecord),
    Checkpoint { step: usize },
}

struct IdCollector(Vec<u64>);
impl ModuleVisitor for IdCollector {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.id.val());
    }
}

struct IdSetter(std::vec::IntoIter<u64>);
impl ModuleMapper for IdSetter {
    fn map_float<const D: usize>(&mut self, mut param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if let Some(id) = self.0.next() {
            param.id = ParamId::from(id);
        }
        param
    }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn write_json(path: &Path, v: &impl Serialize) -> Result<(), TrainError> {
    let mut text = serde_json::to_vec_pretty(v).expect("serialisable");
    text.push(b'\n');
    tavr_mesh::fsutil::atomic_write(path, &text).map_err(io(path))
}

/// Weights of `net` as burnpack bytes.
pub fn weights_bytes(net: &HeartNet) -> Result<Vec<u8>, TrainError> {
    let mut store = BurnpackStore::from_bytes(None);
    net.save_into(&mut store)
        .map_err(|e| TrainError::Model(e.to_string()))?;
    Ok(store
        .get_bytes()
        .map_err(|e| TrainError::Model(e.to_string()))?
        .to_vec())
}

/// Collects every parameter's values, in module order.
struct ValueCollector(Vec<Vec<f32>>);
impl ModuleVisitor for ValueCollector {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(
            param
                .val()
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .expect("f32 parameters"),
        );
    }
}

/// Every parameter's values of `net`, one list per parameter in module order.
pub fn param_values(net: &HeartNet) -> Vec<Vec<f32>> {
    let mut c = ValueCollector(Vec::new());
    net.visit(&mut c);
    c.0
}

/// Replaces every parameter's values, in module order.
struct ValueSetter(std::vec::IntoIter<Vec<f32>>);
impl ModuleMapper for ValueSetter {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let vals = self.0.next().expect("one value list per parameter");
        param.map(|t| Tensor::from_data(TensorData::new(vals, t.shape()), &t.device()))
    }
}

/// The element-wise mean of several weight files of the net `cfg` (stochastic weight
/// averaging of points along one training run: Izmailov et al., "Averaging Weights Leads to
/// Wider Optima and Better Generalization", UAI 2018), as burnpack bytes. Every parameter of the
/// heart net is a weight (its InstanceNorm has no running statistics to recompute).
pub fn average_weights(cfg: &NetConfig, files: &[PathBuf]) -> Result<Vec<u8>, TrainError> {
    let dev = Device::flex();
    let mut sum: Option<Vec<Vec<f64>>> = None;
    for f in files {
        let mut net = cfg.init(&dev);
        load_weights(&mut net, f)?;
        let values = param_values(&net);
        match &mut sum {
            None => {
                sum = Some(
                    values
                        .iter()
                        .map(|v| v.iter().map(|&x| x as f64).collect())
                        .collect(),
                )
            }
            Some(acc) => {
                for (a, v) in acc.iter_mut().zip(&values) {
                    a.iter_mut().zip(v).for_each(|(a, &x)| *a += x as f64);
                }
            }
        }
    }
    let Some(sum) = sum else {
        return Err(TrainError::Model("no weight files to average".into()));
    };
    let k = files.len() as f64;
    let mean: Vec<Vec<f32>> = sum
        .into_iter()
        .map(|v| v.into_iter().map(|x| (x / k) as f32).collect())
        .collect();
    let net = cfg.init(&dev).map(&mut ValueSetter(mean.into_iter()));
    weights_bytes(&net)
}

/// Loads the weight file `path` (`.bpk`) into `net`.
pub fn load_weights(net: &mut HeartNet, path: &Path) -> Result<(), TrainError> {
    let bytes = std::fs::read(path).map_err(io(path))?;
    let mut store = BurnpackStore::from_bytes(Some(Bytes::from_bytes_vec(bytes)));
    // burn lists every mismatched tensor; the first one says enough.
    let r = net.load_from(&mut store).map_err(|e| {
        let e = e.to_string();
        let short: String = e.chars().take(200).collect();
        let more = if short.len() < e.len() { " …" } else { "" };
        TrainError::Model(format!(
            "{}: the weights do not fit the net ({short}{more})",
            path.display()
        ))
    })?;
    if !r.missing.is_empty() || !r.errors.is_empty() {
        return Err(TrainError::Model(format!(
            "{}: weights do not fit the net",
            path.display()
        )));
    }
    Ok(())
}

/// Deterministic train/validation split of `ids` (sorted first).
pub fn split(ids: &[String], frac: f64, seed: u64) -> (Vec<String>, Vec<String>) {
    let mut v: Vec<String> = ids.to_vec();
    v.sort();
    v.shuffle(&mut rng_for(seed, 0x73706c6974));
    let nval = if v.len() >= 2 {
        ((v.len() as f64 * frac).round() as usize).clamp(1, v.len() - 1)
    } else {
        0
    };
    let val = v[..nval].to_vec();
    let train = v[nval..].to_vec();
    (train, val)
}

/// The study index of step `k` (a fresh permutation each epoch).
pub fn study_of_step(k: usize, n: usize, seed: u64) -> usize {
    let epoch = k / n;
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng_for(seed, 1_000_000 + epoch as u64));
    order[k % n]
}

/// A trained model folder to fine-tune from (`pipeline train --init-from`).
///
/// A new run starts from its `weights.bpk` (with a fresh Adam state) instead of a random
/// initialisation, and takes over its blood-pool atlas when `out` has none, because the net
/// learned on crops placed by that atlas. Its `config.json` and `input.json` must match the run's
/// net (dropout aside, which only acts in training) and crop.
#[derive(Clone, Debug)]
pub struct InitFrom {
    pub dir: PathBuf,
}

impl InitFrom {
    /// Checks the folder against `params` and returns the weights' path and BLAKE3.
    pub fn check(&self, params: &TrainParams) -> Result<(PathBuf, String), TrainError> {
        let model = |e: tavr_infer::InferError| TrainError::Model(e.to_string());
        let files = tavr_infer::model::ModelFiles::from_dir(&self.dir).map_err(model)?;
        let cfg = &files.config;
        let cfg_path = self.dir.join("config.json");
        if (NetConfig {
            dropout: params.net.dropout,
            ..cfg.clone()
        }) != params.net
        {
            return Err(TrainError::Model(format!(
                "{}: the model to start from is a net with {} base filters ({} in, {} out), this run's has {} ({} in, {} out)",
                cfg_path.display(),
                cfg.base,
                cfg.n_in,
                cfg.n_out,
                params.net.base,
                params.net.n_in,
                params.net.n_out
            )));
        }
        let spec_path = self.dir.join(tavr_infer::model::INPUT_JSON);
        let spec = files.input_spec().map_err(model)?.ok_or_else(|| {
            TrainError::Model(format!(
                "{}: missing; a model to start from records its crop there",
                spec_path.display()
            ))
        })?;
        if spec.size != params.input_size || (spec.spacing_mm - params.spacing_mm()).abs() > 1e-9 {
            return Err(TrainError::Model(format!(
                "{}: the model to start from reads {}³ crops at {} mm, this run {}³ at {} mm (--input-size)",
                spec_path.display(),
                spec.size,
                spec.spacing_mm,
                params.input_size,
                params.spacing_mm()
            )));
        }
        let tavr_infer::model::Weights::Burnpack { path: w } = files.weights else {
            return Err(TrainError::Model(format!(
                "{}: no weights.bpk to start from",
                self.dir.display()
            )));
        };
        let bytes = std::fs::read(&w).map_err(io(&w))?;
        Ok((w, blake3::hash(&bytes).to_hex().to_string()))
    }
}

/// Trains into `out`. `resume` continues from `out/checkpoint`; without it an existing
/// checkpoint is an error (nothing is overwritten). `init` starts a new run from a trained
/// model ([`InitFrom`]); a resumed run has its weights already and ignores it. `stop_after` ends
/// the run early after that many steps of this invocation (tests use it to simulate a kill at a
/// checkpoint).
#[allow(clippy::too_many_arguments)]
pub fn train(
    studies: &[LabelledStudy],
    bundle: &tavr_template::bundle::Bundle,
    params: &TrainParams,
    out: &Path,
    resume: bool,
    init: Option<&InitFrom>,
    stop_after: Option<usize>,
    on_event: &mut dyn FnMut(Event<'_>),
) -> Result<CheckpointState, TrainError> {
    let ckpt = out.join("checkpoint");
    std::fs::create_dir_all(out).map_err(io(out))?;
    let latest = latest_checkpoint(out)?;
    let prev: Option<CheckpointState> = if let Some(dir) = &latest {
        if !resume {
            return Err(TrainError::Exists { path: ckpt });
        }
        let p = dir.join("state.json");
        let text = std::fs::read_to_string(&p).map_err(io(&p))?;
        let st: CheckpointState = serde_json::from_str(&text)
            .map_err(|e| TrainError::Model(format!("{}: {e}", p.display())))?;
        // `steps`, `lr` and the loss weights may change between invocations (extend or end a
        // run; a fine-tuning phase, recorded in `changes`); nothing else may.
        // The starting weights (`init`) matter only before the first checkpoint.
        let fixed = |p: &TrainParams| TrainParams {
            steps: 0,
            lr: 0.0,
            loss: LossWeights::default(),
            locator: None,
            init: None,
            ..p.clone()
        };
        if fixed(&st.params) != fixed(params) {
            return Err(TrainError::Model(format!(
                "{}: the checkpoint was made with other settings; resume with the same ones or use a new --out",
                p.display()
            )));
        }
        Some(st)
    } else {
        None
    };

    let ids: Vec<String> = studies.iter().map(|s| s.id.clone()).collect();
    let (train_ids, val_ids) = match &prev {
        Some(st) => (st.train_ids.clone(), st.val_ids.clone()),
        None => split(&ids, params.val_fraction, params.seed),
    };
    let pick = |want: &[String]| -> Vec<LabelledStudy> {
        want.iter()
            .filter_map(|id| studies.iter().find(|s| &s.id == id).cloned())
            .collect()
    };
    let (tr, va) = (pick(&train_ids), pick(&val_ids));
    if tr.len() != train_ids.len() || va.len() != val_ids.len() {
        return Err(TrainError::Model(
            "the cohort no longer holds every study of the checkpoint".into(),
        ));
    }
    if tr.is_empty() {
        return Err(TrainError::Model("no training studies".into()));
    }

    let start = match (&prev, init) {
        (None, Some(init)) => Some(init.check(params)?),
        _ => None,
    };
    let prep = Prepared::new(bundle, params)?;
    let mut crop = prep.crop_params();
    // The locator atlas: built once from the training studies (never the validation ones), then
    // reused by resumed runs; inference finds it in the model folder. A fine-tuned model keeps
    // the atlas of the model it starts from.
    let atlas_path = out.join(tavr_volume::locator::ATLAS_FILE);
    let init_atlas = init
        .map(|i| i.dir.join(tavr_volume::locator::ATLAS_FILE))
        .filter(|p| p.exists());
    if let (Some(src), Some(_), false) = (&init_atlas, &start, atlas_path.exists()) {
        let bytes = std::fs::read(src).map_err(io(src))?;
        tavr_mesh::fsutil::atomic_write(&atlas_path, &bytes).map_err(io(&atlas_path))?;
    }
    if !atlas_path.exists() {
        let atlas = crate::data::build_atlas(&tr, &prep.template, &crop.auto_centre)?;
        atlas
            .write(&atlas_path)
            .map_err(|e| TrainError::Model(format!("{}: {e}", atlas_path.display())))?;
    }
    let atlas = tavr_volume::locator::AtlasRef::of(&atlas_path)
        .map_err(|e| TrainError::Model(e.to_string()))?;
    let params = &TrainParams {
        locator: Some(atlas.blake3.clone()),
        init: start.as_ref().map(|(_, digest)| digest.clone()),
        ..params.clone()
    };
    crop.auto_centre.atlas = Some(atlas);
    let j = params.jitter_vox();
    let train_centre = |_: usize| {
        if j == 0 {
            CropCentre::Locator
        } else {
            CropCentre::Truth {
                margin: j,
                offset_vox: [0; 3],
            }
        }
    };
    let val_centre = |i: usize| {
        if j == 0 {
            return CropCentre::Locator;
        }
        let h = (j / 2) as i64;
        let mut rng = rng_for(params.seed ^ 0x5641, 4_000_000 + i as u64);
        CropCentre::Truth {
            margin: 0,
            offset_vox: [0; 3].map(|_: i64| rng.random_range(-h..=h)),
        }
    };
    let samples: Vec<Sample> = crate::data::prepare_all(
        &tr,
        &prep.template,
        &crop,
        &params.sampling,
        params.seed,
        &train_centre,
        &|| {},
    )?;
    let val_samples: Vec<Sample> = crate::data::prepare_all(
        &va,
        &prep.template,
        &crop,
        &params.sampling,
        params.seed ^ 0x5641,
        &val_centre,
        &|| {},
    )?;
    let start = start.as_ref().map(|(w, _)| w.as_path());
    let ids = (train_ids, val_ids);
    train_samples(
        &prep,
        &samples,
        &val_samples,
        prev,
        latest.as_deref(),
        start,
        ids,
        params,
        out,
        stop_after,
        on_event,
    )
}

/// The loop of [`train`] on prepared samples (tests call it with synthetic ones). A new run
/// (`prev` is `None`) starts from `init_weights` when given.
#[allow(clippy::too_many_arguments)]
pub fn train_samples(
    prep: &Prepared,
    samples: &[Sample],
    val_samples: &[Sample],
    prev: Option<CheckpointState>,
    latest: Option<&Path>,
    init_weights: Option<&Path>,
    (train_ids, val_ids): (Vec<String>, Vec<String>),
    params: &TrainParams,
    out: &Path,
    stop_after: Option<usize>,
    on_event: &mut dyn FnMut(Event<'_>),
) -> Result<CheckpointState, TrainError> {
    let ckpt = out.join("checkpoint");

    let dev = Device::flex().autodiff();
    dev.seed(params.seed);
    let mut net = params.net.init(&dev);
    let mut optim: ModuleOptimizer = AdamConfig::new().with_epsilon(1e-8).init();
    let mut state = match prev {
        Some(st) => {
            let (resumed_net, resumed_optim, st) =
                resume(st, latest.expect("a checkpoint"), net, optim, params)?;
            (net, optim) = (resumed_net, resumed_optim);
            st
        }
        None => {
            if let Some(w) = init_weights {
                load_weights(&mut net, w)?;
            }
            CheckpointState {
                next_step: 0,
                params: params.clone(),
                train_ids,
                val_ids,
                history: Vec::new(),
                validations: Vec::new(),
                best_cd_mm: None,
                elapsed_s: 0.0,
                param_ids: Vec::new(),
                changes: Vec::new(),
            }
        }
    };
    write_model_files(out, params)?;

    let n = params.input_size;
    let s = params.spacing_mm();
    let grid = BsplineGrid::reference(n);
    let boundary = samples
        .iter()
        .chain(val_samples)
        .any(|s| s.surface == crate::geometry::TruthSurface::Boundary);
    let consts = prep.loss_consts(&dev, boundary);
    let verts = prep.verts_tensor(&dev);
    on_event(Event::Started {
        next_step: state.next_step,
        total: params.steps,
    });
    let t_run = Instant::now();
    let elapsed0 = state.elapsed_s;
    let mut done_here = 0;
    while state.next_step < params.steps {
        let k = state.next_step;
        let t = Instant::now();
        let si = study_of_step(k, samples.len(), params.seed);
        let sample = &samples[si];
        let (input, truth) = step_input(sample, k, params);
        dev.seed(params.seed.wrapping_mul(0x9e37_79b9).wrapping_add(k as u64));
        let x = Tensor::<5>::from_data(TensorData::new(input, [1, 1, n, n, n]), &dev);
        let logits = net.forward_with(x, true, false);
        let v = crate::eval::head(logits, &grid, params.scaling_steps, verts.clone(), s);
        let (loss, terms) = consts.loss_on(v, &truth, sample.surface);
        if !terms.total.is_finite() {
            return Err(TrainError::Diverged {
                step: k,
                study: sample.id.clone(),
            });
        }
        let grads = loss.backward();
        let gp = GradientsParams::from_grads(grads, &net);
        net = optim.step(params.lr, net, gp);
        let rec = StepRecord {
            step: k,
            study: si,
            terms,
            seconds: t.elapsed().as_secs_f64(),
        };
        state.history.push(rec);
        state.next_step = k + 1;
        done_here += 1;
        on_event(Event::Step(&rec));

        let last = state.next_step == params.steps;
        let stopping = stop_after.is_some_and(|m| done_here >= m);
        if !val_samples.is_empty() && (state.next_step % params.validate_every == 0 || last) {
            validate(prep, &net, val_samples, params, out, &mut state, on_event)?;
        }
        if state.next_step % params.checkpoint_every == 0 || last || stopping {
            state.elapsed_s = elapsed0 + t_run.elapsed().as_secs_f64();
            checkpoint(&ckpt, &net, &optim, &mut state, out, on_event)?;
        }
        if stopping {
            break;
        }
    }
    write_logs(out, &state)?;
    if val_samples.is_empty() && state.next_step >= params.steps {
        // No validation set: the final weights are the model.
        let bytes = weights_bytes(&net.valid())?;
        let p = out.join("weights.bpk");
        tavr_mesh::fsutil::atomic_write(&p, &bytes).map_err(io(&p))?;
    }
    Ok(state)
}

/// Resumes from the checkpoint state `st` in `dir`: its weights and parameter ids into `net`,
/// its Adam state into `optim`, and a [`ParamChange`] recorded when the learning rate, loss or
/// locator differ from the checkpoint's (`params`, with the checkpoint's `init`, become the
/// run's parameters).
fn resume(
    st: CheckpointState,
    dir: &Path,
    mut net: HeartNet,
    mut optim: ModuleOptimizer,
    params: &TrainParams,
) -> Result<(HeartNet, ModuleOptimizer, CheckpointState), TrainError> {
    load_weights(&mut net, &dir.join("weights.bpk"))?;
    net = net.map(&mut IdSetter(st.param_ids.clone().into_iter()));
    let ob = dir.join("optim.bpk");
    let bytes = std::fs::read(&ob).map_err(io(&ob))?;
    optim = optim
        .from_bytes(Bytes::from_bytes_vec(bytes))
        .map_err(|e| TrainError::Model(format!("{}: {e:?}", ob.display())))?;
    let mut st = st;
    if st.params.lr != params.lr
        || st.params.loss != params.loss
        || st.params.locator != params.locator
    {
        let locator = (st.params.locator != params.locator)
            .then(|| params.locator.clone())
            .flatten();
        st.changes.push(ParamChange {
            step: st.next_step,
            lr: params.lr,
            loss: params.loss.clone(),
            locator,
        });
    }
    st.params = TrainParams {
        init: st.params.init.clone(),
        ..params.clone()
    };
    Ok((net, optim, st))
}

/// The model folder's `config.json` (the net) and `input.json` (the crop grid, normalisation
/// and re-centring passes it was trained with).
fn write_model_files(out: &Path, params: &TrainParams) -> Result<(), TrainError> {
    write_json(&out.join("config.json"), &params.net)?;
    let spec = tavr_infer::model::InputSpec {
        size: params.input_size,
        spacing_mm: params.spacing_mm(),
        normalise: params.normalise,
        recentre_passes: (params.centre_jitter_mm > 0.0).then_some(1),
    };
    write_json(&out.join(tavr_infer::model::INPUT_JSON), &spec)?;
    Ok(())
}

/// Step `k`'s input and truth from `sample`: an n³ window of a larger crop (centre jitter),
/// then the step's augmentation, each from its own seeded stream.
fn step_input(sample: &Sample, k: usize, params: &TrainParams) -> (Vec<f32>, Vec<Vec<[f32; 3]>>) {
    let n = params.input_size;
    let s = params.spacing_mm();
    // Centre jitter: an n³ window of the sample's larger crop, from its own stream.
    let (base_input, base_truth);
    let (input0, truth0) = if sample.margin > 0 {
        let mut wr = rng_for(params.seed, 3_000_000 + k as u64);
        let start = [0; 3].map(|_: usize| wr.random_range(0..=2 * sample.margin));
        (base_input, base_truth) = sample.window(n, start);
        (&base_input, &base_truth)
    } else {
        (&sample.input, &sample.truth)
    };
    let mut rng = rng_for(params.seed, 2_000_000 + k as u64);
    let (input, truth) = match augment::draw(n, &params.augment, &mut rng) {
        Some(d) => (
            d.warp_image(input0),
            truth0.iter().map(|p| d.warp_points(p, s)).collect(),
        ),
        None => (input0.clone(), truth0.clone()),
    };
    (input, truth)
}

/// Validation after a step: the mean Chamfer distance over `val_samples` recorded, and the
/// weights written as `weights.bpk` when it is the best so far.
fn validate(
    prep: &Prepared,
    net: &HeartNet,
    val_samples: &[Sample],
    params: &TrainParams,
    out: &Path,
    state: &mut CheckpointState,
    on_event: &mut dyn FnMut(Event<'_>),
) -> Result<(), TrainError> {
    let valid = net.valid();
    let per: Vec<f64> = val_samples
        .iter()
        .map(|vs| prep.predict_cd(&valid, vs, params.scaling_steps))
        .collect::<Result<_, _>>()?;
    let cd = per.iter().sum::<f64>() / per.len() as f64;
    let vr = ValRecord {
        step: state.next_step,
        cd_mm: cd,
        per_study: per,
    };
    on_event(Event::Validated(&vr));
    if state.best_cd_mm.is_none_or(|b| cd < b) {
        state.best_cd_mm = Some(cd);
        let bytes = weights_bytes(&valid)?;
        let p = out.join("weights.bpk");
        tavr_mesh::fsutil::atomic_write(&p, &bytes).map_err(io(&p))?;
    }
    state.validations.push(vr);
    Ok(())
}

/// A checkpoint after a step: the parameter ids recorded in `state`, the checkpoint folder
/// ([`save_checkpoint`]) and the logs written.
fn checkpoint(
    ckpt: &Path,
    net: &HeartNet,
    optim: &ModuleOptimizer,
    state: &mut CheckpointState,
    out: &Path,
    on_event: &mut dyn FnMut(Event<'_>),
) -> Result<(), TrainError> {
    let mut ids = IdCollector(Vec::new());
    net.visit(&mut ids);
    state.param_ids = ids.0;
    save_checkpoint(ckpt, net, optim, state)?;
    write_logs(out, state)?;
    on_event(Event::Checkpoint {
        step: state.next_step,
    });
    Ok(())
}

/// Writes a checkpoint as a complete folder `checkpoint/step-NNNNNNN/` (built under a
/// temporary name, then renamed), then points `checkpoint/LATEST` at it (atomic replace), then
/// removes older folders. A kill at any point leaves `LATEST` naming a complete checkpoint.
fn save_checkpoint(
    dir: &Path,
    net: &HeartNet,
    optim: &ModuleOptimizer,
    state: &CheckpointState,
) -> Result<(), TrainError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let name = format!("step-{:07}", state.next_step);
    let tmp = dir.join(format!(".{name}.tmp"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let w = weights_bytes(net)?;
    tavr_mesh::fsutil::atomic_write(&tmp.join("weights.bpk"), &w).map_err(io(&tmp))?;
    let o = optim
        .into_bytes()
        .map_err(|e| TrainError::Model(format!("optimizer state: {e:?}")))?;
    tavr_mesh::fsutil::atomic_write(&tmp.join("optim.bpk"), &o).map_err(io(&tmp))?;
    write_json(&tmp.join("state.json"), state)?;
    let fin = dir.join(&name);
    let _ = std::fs::remove_dir_all(&fin);
    std::fs::rename(&tmp, &fin).map_err(io(&fin))?;
    let latest = dir.join("LATEST");
    tavr_mesh::fsutil::atomic_write(&latest, format!("{name}\n").as_bytes())
        .map_err(io(&latest))?;
    for e in std::fs::read_dir(dir).map_err(io(dir))?.flatten() {
        let f = e.file_name();
        let f = f.to_string_lossy();
        if (f.starts_with("step-") && f != name) || (f.starts_with(".step-") && f.ends_with(".tmp"))
        {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
    Ok(())
}

/// The folder of the latest complete checkpoint under `out/checkpoint`, if any.
pub fn latest_checkpoint(out: &Path) -> Result<Option<PathBuf>, TrainError> {
    let dir = out.join("checkpoint");
    let latest = dir.join("LATEST");
    if !latest.exists() {
        return Ok(None);
    }
    let name = std::fs::read_to_string(&latest).map_err(io(&latest))?;
    let name = name.trim();
    if !name.starts_with("step-") || name.contains('/') {
        return Err(TrainError::Model(format!(
            "{}: unexpected content `{name}`",
            latest.display()
        )));
    }
    Ok(Some(dir.join(name)))
}

fn write_logs(out: &Path, st: &CheckpointState) -> Result<(), TrainError> {
    let mut csv = String::from("step,study,total,chamfer_mm2,arap_bulk,arap_thin,asqrt,seconds\n");
    for r in &st.history {
        let t = r.terms;
        csv.push_str(&format!(
            "{},{},{:.6e},{:.6e},{:.6e},{:.6e},{:.6e},{:.3}\n",
            r.step, r.study, t.total, t.chamfer, t.arap_bulk, t.arap_thin, t.asqrt, r.seconds
        ));
    }
    let p = out.join("log.csv");
    tavr_mesh::fsutil::atomic_write(&p, csv.as_bytes()).map_err(io(&p))?;
    let mut v = String::from("step,val_cd_mm\n");
    for r in &st.validations {
        v.push_str(&format!("{},{:.6}\n", r.step, r.cd_mm));
    }
    let p = out.join("val.csv");
    tavr_mesh::fsutil::atomic_write(&p, v.as_bytes()).map_err(io(&p))?;
    let svg = crate::plot::loss_svg(&st.history, &st.validations).map_err(TrainError::Model)?;
    let p = out.join("loss_curve.svg");
    tavr_mesh::fsutil::atomic_write(&p, svg.as_bytes()).map_err(io(&p))?;
    Ok(())
}

/// Reads the latest checkpoint state of a model folder.
pub fn read_state(out: &Path) -> Result<CheckpointState, TrainError> {
    let dir = latest_checkpoint(out)?
        .ok_or_else(|| TrainError::Model(format!("{}: no checkpoint", out.display())))?;
    let p = dir.join("state.json");
    let text = std::fs::read_to_string(&p).map_err(io(&p))?;
    serde_json::from_str(&text).map_err(|e| TrainError::Model(format!("{}: {e}", p.display())))
}
