//! The learned comparison models of TDFANet's Table I, on the same front
//! end as TDFANet (the caller removes the dynamic points; tdfa-radar's
//! DPR): what the paper's claim is measured against beside ScanContext.
//!
//! - [`AutoPlace`]: AutoPlace* (Cai et al., ICRA 2022): a BEV image of
//!   1 m cells per scan (occupancy and RCS), a VGG-style encoder, an LSTM
//!   over the window, the normalised last output as the descriptor;
//!   [`AutoPlaceConfig`] says where it is adapted to a 4D radar.
//! - [`rcs`]: AutoPlace's re-ranking of the top candidates by the KL
//!   divergence of the scans' RCS histograms.
//!
//! - [`SeqOt`]: SeqOT* (Ma et al., IEEE TIE 2022): a range image per
//!   scan, OverlapTransformer's encoder (convolutions over the elevation,
//!   a transformer over the azimuth), a temporal transformer over the
//!   window, GeM.
//! - [`MinkLoc3d`]: MinkLoc3D (Komorowski, WACV 2021): a sparse 3D
//!   convolutional feature pyramid on the newest scan's voxels, GeM; on
//!   [`sparse`]'s convolution (a custom op with its own backward).
//! - [`Peer`]: any of them behind one interface, as the facade runs them.
//! - [`pool`]: the max-pool AutoPlace* and SeqOT* run, with the gradient
//!   candle's `max_pool2d` gets wrong.
//!
//! ```
//! use candle::{DType, Device};
//! use candle_nn::{VarBuilder, VarMap};
//! use tdfa_peers::{AutoPlace, AutoPlaceConfig};
//! use tdfa_radar::{RadarPoint, RadarScan};
//!
//! let vars = VarMap::new();
//! let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
//! let net = AutoPlace::new(AutoPlaceConfig::tiny(), vb)?;
//! let p = RadarPoint { x: 10.0, y: 1.0, z: 0.5, v_r: -3.0, rcs: 5.0 };
//! let window: Vec<RadarScan> = (0..3).map(|k| RadarScan::from_points(&[p], 0.1 * k as f64)).collect();
//! let (descriptor, reports) = net.describe(&[&window])?;
//! assert_eq!(descriptor.dims(), &[1, 256]);
//! assert_eq!(reports[0].kept, 1);
//! # Ok::<(), tdfa_peers::Error>(())
//! ```

mod autoplace;
mod error;
mod minkloc;
mod peer;
pub mod pool;
pub mod rcs;
mod seqot;
pub mod sparse;

pub use autoplace::{AutoPlace, AutoPlaceConfig, IMAGE_CHANNELS, RasterReport};
pub use error::{Error, Result};
pub use minkloc::{MinkLoc3d, MinkLoc3dConfig, VOXEL_FEATURES, Voxelised};
pub use peer::{PEERS, Peer, PeerConfig};
pub use seqot::{RANGE_CHANNELS, SeqOt, SeqOtConfig};
