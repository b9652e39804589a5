//! `tdfa`: place recognition from sequences of 4D radar scans (TDFANet).
//! This facade wires the crates; each is also usable on its own:
//!
//! - [`radar`] (`tdfa-radar`): scans, RANSAC ego-velocity, dynamic point removal.
//! - [`sim`] (`tdfa-sim`): the built-in synthetic worlds.
//! - [`data`] (`tdfa-data`): the dataset on disk, splits, windows, tuples.
//! - [`bev`], [`align`], [`stpdfa`]: the model's stages.
//!
//! [`TdfaNet`] wires the model from a [`ModelConfig`] (presets and
//! `configs/*.toml`): [`TdfaNet::front_end`] per scan (ego-velocity, DPR),
//! [`TdfaNet::describe`] per batch of windows (BEV, alignment, aggregation,
//! head), and [`lazy_quadruplet_loss`] (the paper's) or [`in_batch_loss`]
//! to train it; [`Trainer`] runs training with checkpoints, and
//! [`PlaceRecognizer`] recognises online. The facade also turns a
//! simulation into a dataset.
//!
//! ```
//! let dir = tempfile::tempdir()?;
//! let mut cfg = tdfa::sim::SimConfig::tiny();
//! cfg.scenarios[0].traversals.truncate(1);
//! let ds = tdfa::write_simulated_dataset(&cfg, dir.path())?;
//! assert_eq!(ds.manifest().sequences[0].name, "1-1");
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::path::Path;

/// The tensor library the model runs on (its `Device`, `Tensor`).
pub use candle;
/// Its layers and variable store (`VarMap`, `VarBuilder`).
pub use candle_nn;
pub use tdfa_data as data;
pub use tdfa_radar as radar;
pub use tdfa_sim as sim;

use data::{Dataset, MANIFEST_VERSION, Manifest, Pose, SensorInfo, Sequence, SequenceInfo};

pub mod alignment;
pub mod checkpoint;
pub mod closure;
pub mod eval;
mod inference;
mod init;
mod model;
mod optim;
mod progress;
mod recognizer;
mod train;

pub use inference::{
    DescribePath, Describer, describe_frames, describe_frames_cached, front_ends, window,
};
pub use init::seeded_var_builder;
pub use model::{
    FrontEnd, ModelConfig, MotionStatus, TdfaNet, WhiteningConfig, in_batch_loss,
    lazy_quadruplet_loss,
};
pub use optim::{Adam, AdamConfig};
pub use progress::{NoProgress, Progress};
pub use recognizer::{LoopCandidate, PlaceRecognizer, Recognition, RecognizerConfig};
pub use tdfa_align as align;
pub use tdfa_baselines as baselines;
pub use tdfa_bev as bev;
pub use tdfa_peers as peers;
pub use tdfa_retrieval as retrieval;
pub use tdfa_stpdfa as stpdfa;
pub use tdfa_verify as verify;
pub use train::{Augment, FitData, Loss, LrScale, SAMPLING_OFFSETS, StepLog, TrainConfig, Trainer};

/// Errors of the facade.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A model configuration that cannot be used (the message names the key).
    #[error("model config: {0}")]
    Config(String),
    /// Inputs the model cannot take.
    #[error("model: {0}")]
    Model(String),
    /// A checkpoint that cannot be written or read (the message names the file).
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// A stream's scan time that is not finite or not after the previous
    /// scan's (the recogniser inserts nothing for it).
    #[error(
        "scan at {timestamp_secs} s: times must be finite and increasing{}",
        previous_scan(*.previous_secs)
    )]
    Timestamp {
        /// The scan's time (s).
        timestamp_secs: f64,
        /// The previous scan's time, if any (s).
        previous_secs: Option<f64>,
    },
    /// From the radar stage.
    #[error(transparent)]
    Radar(#[from] radar::Error),
    /// From the BEV encoder.
    #[error(transparent)]
    Bev(#[from] bev::Error),
    /// From the alignment.
    #[error(transparent)]
    Align(#[from] align::Error),
    /// From the aggregator.
    #[error(transparent)]
    Stpdfa(#[from] stpdfa::Error),
    /// From a peer model (AutoPlace*).
    #[error(transparent)]
    Peers(#[from] peers::Error),
    /// From a tensor operation.
    #[error(transparent)]
    Candle(#[from] candle::Error),
    /// From the simulator.
    #[error(transparent)]
    Sim(#[from] sim::Error),
    /// From the dataset layer.
    #[error(transparent)]
    Data(#[from] data::Error),
}

fn previous_scan(previous: Option<f64>) -> String {
    previous.map_or(String::new(), |p| {
        format!(" (the previous scan was at {p} s)")
    })
}

/// `Result` with the facade's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// A simulated traversal as a dataset sequence.
pub fn sequence_from_sim(s: sim::SimSequence, mount_height_m: f64) -> Sequence {
    let poses = s
        .poses
        .iter()
        .map(|p| Pose::planar(p.timestamp_secs, p.x, p.y, mount_height_m, p.yaw))
        .collect();
    Sequence {
        info: SequenceInfo {
            name: s.name,
            scenario: s.scenario,
            traversal: s.traversal,
            scans: s.scans.len(),
            ego_velocity: true,
            labels: true,
        },
        scans: s.scans,
        poses,
        ego_velocity: Some(s.ego_velocity),
        labels: Some(s.labels),
    }
}

/// The manifest of a simulation (its sequences are filled in on writing).
pub fn manifest_for(cfg: &sim::SimConfig) -> Manifest {
    Manifest {
        format_version: MANIFEST_VERSION,
        name: cfg.name.clone(),
        frame_rate_hz: cfg.sensor.frame_rate_hz,
        train: cfg.train.clone(),
        train_only_scenarios: cfg
            .scenarios
            .iter()
            .filter(|s| s.train_only)
            .map(|s| s.scenario)
            .collect(),
        validation: cfg.validation.clone(),
        reverse: cfg.reverse(),
        sensor: SensorInfo {
            name: "tdfa-sim 4D radar".into(),
            azimuth_fov_deg: 2.0 * cfg.sensor.azimuth_half_fov_rad.to_degrees(),
            elevation_fov_deg: 2.0 * cfg.sensor.elevation_half_fov_rad.to_degrees(),
            max_range_m: cfg.sensor.max_range_m,
        },
        sequences: Vec::new(),
    }
}

/// Simulates `cfg`: its traversals as dataset sequences, in memory.
pub fn simulate_sequences(cfg: &sim::SimConfig) -> Result<Vec<Sequence>> {
    Ok(sim::simulate(cfg)?
        .into_iter()
        .map(|s| sequence_from_sim(s, cfg.sensor.mount_height_m))
        .collect())
}

/// Simulates `cfg` and writes it as a dataset at `out`.
pub fn write_simulated_dataset(cfg: &sim::SimConfig, out: &Path) -> Result<Dataset> {
    let seqs = simulate_sequences(cfg)?;
    Ok(Dataset::write(out, manifest_for(cfg), &seqs)?)
}
