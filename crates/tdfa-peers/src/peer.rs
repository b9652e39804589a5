//! [`Peer`]: any of the crate's models behind one interface, the way the
//! facade's trainer, evaluation and streaming paths run them.

use candle::Tensor;
use candle_nn::VarBuilder;
use tdfa_radar::RadarScan;

use crate::error::{Error, Result};
use crate::{AutoPlace, AutoPlaceConfig, MinkLoc3d, MinkLoc3dConfig, SeqOt, SeqOtConfig};

/// Which peer, with its sizes.
#[derive(Debug, Clone, PartialEq)]
pub enum PeerConfig {
    /// AutoPlace*.
    AutoPlace(AutoPlaceConfig),
    /// SeqOT*.
    SeqOt(SeqOtConfig),
    /// MinkLoc3D.
    MinkLoc3d(MinkLoc3dConfig),
}

/// The names `tdfa train --model` takes, in Table I's order.
pub const PEERS: [&str; 3] = ["minkloc3d", "autoplace", "seqot"];

impl PeerConfig {
    /// Peer `name` (one of [`PEERS`]) at preset `size` (`paper`, `tiny`).
    pub fn preset(name: &str, size: &str) -> Option<Self> {
        match name {
            "autoplace" => AutoPlaceConfig::preset(size).map(Self::AutoPlace),
            "seqot" => SeqOtConfig::preset(size).map(Self::SeqOt),
            "minkloc3d" => MinkLoc3dConfig::preset(size).map(Self::MinkLoc3d),
            _ => None,
        }
    }

    /// Peer `name` at preset `size`, or at `tiny` where `size` is no
    /// preset (a config file's path); `None` only for an unknown name.
    pub fn preset_or_tiny(name: &str, size: &str) -> Option<Self> {
        Self::preset(name, size).or_else(|| Self::preset(name, "tiny"))
    }

    /// Its name in [`PEERS`] (and its variables' prefix).
    pub fn name(&self) -> &'static str {
        match self {
            Self::AutoPlace(_) => "autoplace",
            Self::SeqOt(_) => "seqot",
            Self::MinkLoc3d(_) => "minkloc3d",
        }
    }

    /// Its name in reports (starred where the paper adapted it).
    pub fn method(&self) -> &'static str {
        match self {
            Self::AutoPlace(_) => "AutoPlace*",
            Self::SeqOt(_) => "SeqOT*",
            Self::MinkLoc3d(_) => "MinkLoc3D",
        }
    }

    /// The descriptor's size.
    pub fn descriptor_dim(&self) -> usize {
        match self {
            Self::AutoPlace(c) => c.descriptor_dim,
            Self::SeqOt(c) => c.descriptor_dim,
            Self::MinkLoc3d(c) => c.descriptor_dim,
        }
    }

    /// The window it is built for (`None`: MinkLoc3D takes any window and
    /// describes its newest scan).
    pub fn frames(&self) -> Option<usize> {
        match self {
            Self::AutoPlace(c) => Some(c.frames),
            Self::SeqOt(c) => Some(c.frames),
            Self::MinkLoc3d(_) => None,
        }
    }

    /// The same peer for windows of `frames` scans.
    pub fn with_frames(self, frames: usize) -> Self {
        match self {
            Self::AutoPlace(c) => Self::AutoPlace(AutoPlaceConfig { frames, ..c }),
            Self::SeqOt(c) => Self::SeqOt(SeqOtConfig { frames, ..c }),
            m @ Self::MinkLoc3d(_) => m,
        }
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<()> {
        match self {
            Self::AutoPlace(c) => c.validate(),
            Self::SeqOt(c) => c.validate(),
            Self::MinkLoc3d(c) => c.validate(),
        }
    }
}

/// One of the crate's models.
#[derive(Debug, Clone)]
pub enum Peer {
    /// AutoPlace*.
    AutoPlace(AutoPlace),
    /// SeqOT* (boxed: its layers are many times the others' size).
    SeqOt(Box<SeqOt>),
    /// MinkLoc3D.
    MinkLoc3d(MinkLoc3d),
}

impl Peer {
    /// The model of `cfg`, its variables from `vb` (the caller adds the
    /// name's prefix).
    pub fn new(cfg: &PeerConfig, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(match cfg {
            PeerConfig::AutoPlace(c) => Self::AutoPlace(AutoPlace::new(c.clone(), vb)?),
            PeerConfig::SeqOt(c) => Self::SeqOt(Box::new(SeqOt::new(c.clone(), vb)?)),
            PeerConfig::MinkLoc3d(c) => Self::MinkLoc3d(MinkLoc3d::new(c.clone(), vb)?),
        })
    }

    /// The descriptors `[B, d]` of B windows of K scans given frame-major
    /// (`scans[f B + b]`: window b's frame f, oldest first).
    pub fn describe_scans(&self, scans: &[&RadarScan], windows: usize) -> Result<Tensor> {
        if windows == 0 || !scans.len().is_multiple_of(windows) {
            return Err(Error::Mismatch(format!(
                "{} scans for {windows} windows",
                scans.len()
            )));
        }
        match self {
            Self::AutoPlace(net) => net.describe_images(&net.images(scans)?.0, windows),
            Self::SeqOt(net) => net.describe_images(&net.images(scans)?.0, windows),
            // The newest frame's scans only.
            Self::MinkLoc3d(net) => Ok(net.describe_scans(&scans[scans.len() - windows..])?.0),
        }
    }

    /// One scan's feature, what a streaming caller keeps per scan for the
    /// next K - 1 windows: AutoPlace*'s flattened map `[1, F]`, SeqOT*'s
    /// column features `[1, cols, C]`, MinkLoc3D's descriptor `[1, d]`.
    pub fn encode(&self, scan: &RadarScan) -> Result<Tensor> {
        match self {
            Self::AutoPlace(net) => net.encode(&net.images(&[scan])?.0),
            Self::SeqOt(net) => net.encode(&net.images(&[scan])?.0),
            Self::MinkLoc3d(net) => Ok(net.describe_scans(&[scan])?.0),
        }
    }

    /// The descriptors `[B, d]` from each frame's features (oldest first,
    /// `[B, ..]` each, from [`Self::encode`] or the batch's encoder).
    pub fn describe_features(&self, frames: &[Tensor]) -> Result<Tensor> {
        match self {
            Self::AutoPlace(net) => net.describe_features(frames),
            Self::SeqOt(net) => net.describe_features(frames),
            Self::MinkLoc3d(_) => frames
                .last()
                .cloned()
                .ok_or_else(|| Error::Mismatch("no frame to describe".into())),
        }
    }
}
