//! Checkpoints: the model's variables and the optimiser's moments in a
//! safetensors file, and a JSON sidecar (config, epoch, step, RNG state,
//! metrics, the weights file's name, length and hash).
//!
//! Saving writes the weights under a new name, then the sidecar, each
//! atomically (a temporary file in the same folder, fsync, rename): the
//! sidecar's rename is the commit. An interrupted save leaves the previous
//! sidecar pointing at the previous weights, so the previous checkpoint
//! stays loadable; loading checks the weights against the sidecar's length
//! and hash before reading them.
//!
//! A weights-only checkpoint ([`save_weights_only`], what a run keeps as
//! `best`, and [`export_weights_only`]) holds the variables and the
//! whitening, for inference (the shipped `tiny`'s: 2.9 MB, its full
//! checkpoint with the moments and the mining cache 12.5 MB).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle::{Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use tdfa_radar::ChaCha8Rng;

use crate::model::ModelConfig;
use crate::optim::Adam;
use crate::{Error, Result};

/// The sidecar format's version. A reader checks it before anything else
/// in the sidecar, so a checkpoint of another format is refused by its
/// version, not by the first field this build does not know. A new field
/// that an older build could ignore and still load the checkpoint rightly
/// (a metric, say) keeps the version, with `#[serde(default)]` so that
/// older sidecars read; one without which the checkpoint would be misread
/// bumps it.
pub const CHECKPOINT_VERSION: u32 = 1;

/// Prefix of the optimiser's moments in the weights file.
const OPTIM: &str = "optim.";

/// Prefix of the trainer's other state (the mining cache).
const STATE: &str = "state.";

/// The trainer's state entries of a learned whitening.
const WHITENING_MEAN: &str = "whitening.mean";
const WHITENING_PROJECTION: &str = "whitening.projection";

/// Adds `whitening` to a checkpoint's `state` (as `whitening.mean` `[d]`
/// and `whitening.projection` `[d', d]`).
pub(crate) fn insert_whitening(
    state: &mut BTreeMap<String, Tensor>,
    whitening: &tdfa_retrieval::Whitening,
) -> Result<()> {
    let d = whitening.dim();
    state.insert(
        WHITENING_MEAN.to_string(),
        Tensor::from_slice(whitening.mean(), d, &Device::Cpu)?,
    );
    state.insert(
        WHITENING_PROJECTION.to_string(),
        Tensor::from_slice(
            whitening.projection(),
            (whitening.out_dim(), d),
            &Device::Cpu,
        )?,
    );
    Ok(())
}

/// The whitening a checkpoint's `state` holds, if any.
pub(crate) fn whitening_of(
    state: &BTreeMap<String, Tensor>,
) -> Result<Option<tdfa_retrieval::Whitening>> {
    match (state.get(WHITENING_MEAN), state.get(WHITENING_PROJECTION)) {
        (None, None) => Ok(None),
        (Some(mean), Some(projection)) => {
            let mean = mean.flatten_all()?.to_vec1::<f32>()?;
            let projection = projection.flatten_all()?.to_vec1::<f32>()?;
            tdfa_retrieval::Whitening::from_parts(mean, projection)
                .map(Some)
                .map_err(|e| Error::Checkpoint(format!("{e}")))
        }
        _ => Err(Error::Checkpoint(
            "the checkpoint holds half a whitening (its mean or its projection)".into(),
        )),
    }
}

/// What a checkpoint says besides the tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointMeta {
    /// The model's configuration, as TOML.
    pub config_toml: String,
    /// Epochs finished.
    pub epoch: usize,
    /// Training steps taken.
    pub step: usize,
    /// The optimiser's step count (its bias correction).
    pub optimizer_steps: usize,
    /// The training RNG's state.
    pub rng: RngState,
    /// Named metrics (validation recall, loss, ...).
    pub metrics: BTreeMap<String, f64>,
    /// With hard-negative mining: the epoch whose start the descriptor
    /// cache (the `state.mining` tensor) was computed at.
    #[serde(default)]
    pub mining_epoch: Option<usize>,
    /// The split its `recall@1` metric was measured on (absent: not
    /// recorded, as in checkpoints written before it was), so that a run
    /// resumed on another split does not compare recalls of two splits.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation: Option<ValidationSplit>,
    /// Saved for inference ([`save_weights_only`], [`export_weights_only`]):
    /// the model's variables and its whitening, without the optimiser's
    /// moments or the mining cache, so training cannot continue from it
    /// (`crate::Trainer::resume` refuses it; a run continues from its
    /// `latest`).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub weights_only: bool,
}

/// Which queries a validation Recall@1 was measured on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValidationSplit {
    /// The validation sequences (empty: the test queries, for a dataset
    /// without a validation split).
    pub sequences: Vec<String>,
    /// Every this many-th query was scored.
    pub query_stride: usize,
    /// FNV-1a of the scored frames' points and poses, hex (absent: not
    /// recorded, as in checkpoints written before it was), so that a
    /// split of the same names over other data (a world simulated again
    /// by a changed simulator) is another split.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_fnv1a64: Option<String>,
}

/// A `ChaCha8Rng`'s position, to continue its stream exactly.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RngState {
    /// The seed, hex.
    pub seed: String,
    /// The stream.
    pub stream: u64,
    /// The word position (a u128, as decimal text).
    pub word_pos: String,
}

impl RngState {
    /// The state of `rng`.
    pub fn of(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed().iter().map(|b| format!("{b:02x}")).collect(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    /// The generator at this state.
    pub fn restore(&self) -> Result<ChaCha8Rng> {
        use rand_chacha::rand_core::SeedableRng;
        let bad = || Error::Checkpoint(format!("RNG state {self:?} is malformed"));
        if self.seed.len() != 64 {
            return Err(bad());
        }
        let mut seed = [0u8; 32];
        for (k, b) in seed.iter_mut().enumerate() {
            *b = u8::from_str_radix(&self.seed[2 * k..2 * k + 2], 16).map_err(|_| bad())?;
        }
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos.parse().map_err(|_| bad())?);
        Ok(rng)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Sidecar {
    version: u32,
    weights_file: String,
    weights_bytes: u64,
    weights_fnv1a64: String,
    meta: CheckpointMeta,
}

/// Where a save may be stopped, to test that nothing is lost.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Interrupt {
    /// After this many bytes of the weights file.
    Weights(usize),
    /// After this many bytes of the sidecar.
    Sidecar(usize),
}

/// A loaded checkpoint.
#[derive(Debug)]
pub struct Loaded {
    /// What the sidecar says.
    pub meta: CheckpointMeta,
    /// The model's variables by name.
    pub weights: HashMap<String, Tensor>,
    /// The optimiser's moments by name.
    pub optimizer: BTreeMap<String, Tensor>,
    /// The trainer's other state by name (see [`save_with_state`]).
    pub state: BTreeMap<String, Tensor>,
}

impl Loaded {
    /// The configuration it was saved with.
    pub fn config(&self) -> Result<ModelConfig> {
        ModelConfig::from_toml(&self.meta.config_toml)
    }

    /// Copies the weights into `vars` (every variable of `vars` must be in
    /// the checkpoint with its shape) and the moments into `optim`.
    pub fn restore(&self, vars: &VarMap, optim: Option<&mut Adam>) -> Result<()> {
        let data = vars
            .data()
            .lock()
            .map_err(|_| Error::Checkpoint("the variable map's lock is poisoned".into()))?;
        for (name, var) in data.iter() {
            let t = self
                .weights
                .get(name)
                .ok_or_else(|| Error::Checkpoint(format!("the checkpoint lacks `{name}`")))?;
            if t.dims() != var.dims() {
                return Err(Error::Checkpoint(format!(
                    "`{name}` is {:?} in the checkpoint, {:?} in the model",
                    t.dims(),
                    var.dims()
                )));
            }
            var.set(&t.to_dtype(var.dtype())?)?;
        }
        if let Some(optim) = optim {
            optim.load_state(self.meta.optimizer_steps, &self.optimizer)?;
        }
        Ok(())
    }
}

/// FNV-1a, 64 bits.
pub(crate) fn fnv1a64(bytes: &[u8]) -> u64 {
    fnv1a64_extend(FNV1A64_OFFSET, bytes)
}

/// FNV-1a's 64-bit offset basis: the hash of no bytes.
pub(crate) const FNV1A64_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// FNV-1a of the bytes hashed to `h` followed by `bytes`.
pub(crate) fn fnv1a64_extend(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

fn sidecar_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.json"))
}

/// Saves checkpoint `name` (e.g. `latest`, `best`) in `dir`.
pub fn save(
    dir: &Path,
    name: &str,
    vars: &VarMap,
    optim: &Adam,
    meta: &CheckpointMeta,
) -> Result<PathBuf> {
    save_interrupted(dir, name, vars, optim, meta, None)
}

/// [`save`] with more of the trainer's state (tensors by name, e.g. the
/// mining cache), which [`load`] returns in [`Loaded::state`].
pub fn save_with_state(
    dir: &Path,
    name: &str,
    vars: &VarMap,
    optim: &Adam,
    state: &BTreeMap<String, Tensor>,
    meta: &CheckpointMeta,
) -> Result<PathBuf> {
    let tensors = training_tensors(vars, Some(optim), state)?;
    write_checkpoint(dir, name, &tensors, meta, None)
}

/// [`save`], stopped at `interrupt` as a crash would stop it (for tests);
/// with `None` it is [`save`].
pub fn save_interrupted(
    dir: &Path,
    name: &str,
    vars: &VarMap,
    optim: &Adam,
    meta: &CheckpointMeta,
    interrupt: Option<Interrupt>,
) -> Result<PathBuf> {
    let tensors = training_tensors(vars, Some(optim), &BTreeMap::new())?;
    write_checkpoint(dir, name, &tensors, meta, interrupt)
}

/// Saves checkpoint `name` in `dir` for inference: the variables and the
/// whitening of `state` (its other entries, the mining cache, are left
/// out), no optimiser moments, the sidecar saying
/// [`CheckpointMeta::weights_only`].
pub fn save_weights_only(
    dir: &Path,
    name: &str,
    vars: &VarMap,
    state: &BTreeMap<String, Tensor>,
    meta: &CheckpointMeta,
) -> Result<PathBuf> {
    let tensors = training_tensors(vars, None, &inference_state(state))?;
    write_checkpoint(dir, name, &tensors, &weights_only_meta(meta), None)
}

/// Writes checkpoint `name` of `dir` again as `as_name` in `out` (which
/// may be `dir`, and `as_name` may be `name`: the sidecar's rename
/// commits it), weights only as [`save_weights_only`] writes them: the
/// same variables and whitening, so the same descriptors, without the
/// optimiser's moments and the mining cache.
pub fn export_weights_only(dir: &Path, name: &str, out: &Path, as_name: &str) -> Result<PathBuf> {
    let loaded = load(dir, name, &Device::Cpu)?;
    let mut tensors: BTreeMap<String, Tensor> = loaded.weights.into_iter().collect();
    for (k, t) in inference_state(&loaded.state) {
        tensors.insert(format!("{STATE}{k}"), t);
    }
    write_checkpoint(
        out,
        as_name,
        &tensors,
        &weights_only_meta(&loaded.meta),
        None,
    )
}

/// What of the trainer's state inference uses: the whitening.
fn inference_state(state: &BTreeMap<String, Tensor>) -> BTreeMap<String, Tensor> {
    state
        .iter()
        .filter(|(k, _)| [WHITENING_MEAN, WHITENING_PROJECTION].contains(&k.as_str()))
        .map(|(k, t)| (k.clone(), t.clone()))
        .collect()
}

/// `meta` of a weights-only checkpoint: flagged, and no mining epoch (its
/// cache is not in it).
fn weights_only_meta(meta: &CheckpointMeta) -> CheckpointMeta {
    CheckpointMeta {
        weights_only: true,
        mining_epoch: None,
        ..meta.clone()
    }
}

/// The tensors of a checkpoint file: the variables by name, the
/// optimiser's moments under `optim.`, the trainer's state under `state.`.
fn training_tensors(
    vars: &VarMap,
    optim: Option<&Adam>,
    state: &BTreeMap<String, Tensor>,
) -> Result<BTreeMap<String, Tensor>> {
    let mut tensors: BTreeMap<String, Tensor> = BTreeMap::new();
    {
        let data = vars
            .data()
            .lock()
            .map_err(|_| Error::Checkpoint("the variable map's lock is poisoned".into()))?;
        for (k, v) in data.iter() {
            tensors.insert(k.clone(), v.as_tensor().copy()?);
        }
    }
    if let Some(optim) = optim {
        for (k, t) in optim.state() {
            tensors.insert(format!("{OPTIM}{k}"), t);
        }
    }
    for (k, t) in state {
        tensors.insert(format!("{STATE}{k}"), t.clone());
    }
    Ok(tensors)
}

fn write_checkpoint(
    dir: &Path,
    name: &str,
    tensors: &BTreeMap<String, Tensor>,
    meta: &CheckpointMeta,
    interrupt: Option<Interrupt>,
) -> Result<PathBuf> {
    let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), None)
        .map_err(|e| Error::Checkpoint(format!("serialising the weights: {e}")))?;
    // A weights-only file has a name of its own, so that exporting a
    // checkpoint in place never overwrites the file its sidecar names
    // until the new sidecar commits.
    let weights_file = format!(
        "{name}-step{:09}{}.safetensors",
        meta.step,
        if meta.weights_only { "-weights" } else { "" }
    );
    let weights_path = dir.join(&weights_file);
    let write = |path: &Path, bytes: &[u8], stop: Option<usize>| -> Result<()> {
        match stop {
            None => tdfa_data::fsutil::write_atomic(path, bytes)?,
            Some(n) => tdfa_data::fsutil::write_atomic_interrupted(path, bytes, n)?,
        }
        Ok(())
    };
    write(
        &weights_path,
        &bytes,
        match interrupt {
            Some(Interrupt::Weights(n)) => Some(n),
            _ => None,
        },
    )?;
    let sidecar = Sidecar {
        version: CHECKPOINT_VERSION,
        weights_file,
        weights_bytes: bytes.len() as u64,
        weights_fnv1a64: format!("{:016x}", fnv1a64(&bytes)),
        meta: meta.clone(),
    };
    let json = serde_json::to_vec_pretty(&sidecar)
        .map_err(|e| Error::Checkpoint(format!("serialising the sidecar: {e}")))?;
    let path = sidecar_path(dir, name);
    write(
        &path,
        &json,
        match interrupt {
            Some(Interrupt::Sidecar(n)) => Some(n),
            _ => None,
        },
    )?;
    // Committed: weights files of this name that the sidecar does not
    // reference (the previous one, or one a crash left) and temporary
    // files a crash left behind can go.
    let prefix = format!("{name}-step");
    let tmp_prefix = format!(".{name}");
    if let Ok(entries) = std::fs::read_dir(dir) {
        for entry in entries.flatten() {
            let file = entry.file_name().to_string_lossy().into_owned();
            let stale_weights = file.starts_with(&prefix)
                && file.ends_with(".safetensors")
                && file != sidecar.weights_file;
            let stale_tmp = file.starts_with(&tmp_prefix) && file.contains(".tmp-");
            if stale_weights || stale_tmp {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
    Ok(path)
}

fn read_sidecar(dir: &Path, name: &str) -> Result<Sidecar> {
    let path = sidecar_path(dir, name);
    let bytes = tdfa_data::fsutil::read(&path)?;
    if bytes.len() > 16 << 20 {
        return Err(Error::Checkpoint(format!(
            "{}: {} bytes is no sidecar",
            path.display(),
            bytes.len()
        )));
    }
    let parse_error = |e: serde_json::Error| {
        Error::Checkpoint(format!(
            "{}: {e} (byte offset near column {})",
            path.display(),
            e.column()
        ))
    };
    // The version first, alone: a sidecar of another format is refused
    // by it, whatever fields it has.
    #[derive(Deserialize)]
    struct Version {
        version: u32,
    }
    let Version { version } = serde_json::from_slice(&bytes).map_err(parse_error)?;
    if version != CHECKPOINT_VERSION {
        let by = if version > CHECKPOINT_VERSION {
            "a newer"
        } else {
            "an older"
        };
        return Err(Error::Checkpoint(format!(
            "{}: sidecar version {version}, written by {by} build; this build reads version {CHECKPOINT_VERSION}",
            path.display()
        )));
    }
    let sidecar: Sidecar = serde_json::from_slice(&bytes).map_err(parse_error)?;
    if sidecar.weights_file.contains(['/', '\\']) || sidecar.weights_file.starts_with('.') {
        return Err(Error::Checkpoint(format!(
            "{}: weights file `{}` is not a plain name",
            path.display(),
            sidecar.weights_file
        )));
    }
    Ok(sidecar)
}

/// What checkpoint `name` in `dir` says, without reading its weights.
pub fn read_meta(dir: &Path, name: &str) -> Result<CheckpointMeta> {
    Ok(read_sidecar(dir, name)?.meta)
}

/// The length of checkpoint `name`'s weights file in `dir`, as its
/// sidecar records it.
pub fn weights_bytes(dir: &Path, name: &str) -> Result<u64> {
    Ok(read_sidecar(dir, name)?.weights_bytes)
}

/// Rewrites what checkpoint `name` in `dir` says (its metrics, say) and
/// keeps its weights: the sidecar is replaced atomically, still naming
/// the same weights file, length and hash.
pub fn rewrite_meta(dir: &Path, name: &str, meta: &CheckpointMeta) -> Result<()> {
    let sidecar = Sidecar {
        meta: meta.clone(),
        ..read_sidecar(dir, name)?
    };
    let json = serde_json::to_vec_pretty(&sidecar)
        .map_err(|e| Error::Checkpoint(format!("serialising the sidecar: {e}")))?;
    tdfa_data::fsutil::write_atomic(&sidecar_path(dir, name), &json)?;
    Ok(())
}

/// Loads checkpoint `name` from `dir` onto `device`.
pub fn load(dir: &Path, name: &str, device: &Device) -> Result<Loaded> {
    let sidecar = read_sidecar(dir, name)?;
    let path = dir.join(&sidecar.weights_file);
    let len = std::fs::metadata(&path)
        .map_err(|e| Error::Checkpoint(format!("{}: {e}", path.display())))?
        .len();
    if len != sidecar.weights_bytes {
        return Err(Error::Checkpoint(format!(
            "{}: {len} bytes, the sidecar says {}",
            path.display(),
            sidecar.weights_bytes
        )));
    }
    let bytes = tdfa_data::fsutil::read(&path)?;
    let hash = format!("{:016x}", fnv1a64(&bytes));
    if hash != sidecar.weights_fnv1a64 {
        return Err(Error::Checkpoint(format!(
            "{}: content hash {hash}, the sidecar says {} (corrupt)",
            path.display(),
            sidecar.weights_fnv1a64
        )));
    }
    let all = candle::safetensors::load_buffer(&bytes, device)
        .map_err(|e| Error::Checkpoint(format!("{}: {e}", path.display())))?;
    let mut weights = HashMap::new();
    let mut optimizer = BTreeMap::new();
    let mut state = BTreeMap::new();
    for (k, t) in all {
        if let Some(rest) = k.strip_prefix(OPTIM) {
            optimizer.insert(rest.to_string(), t);
        } else if let Some(rest) = k.strip_prefix(STATE) {
            state.insert(rest.to_string(), t);
        } else {
            weights.insert(k, t);
        }
    }
    Ok(Loaded {
        meta: sidecar.meta,
        weights,
        optimizer,
        state,
    })
}
