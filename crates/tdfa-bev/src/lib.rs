//! The BEV encoder of TDFANet (paper Sec. III-A.2): a radar scan with its
//! moving points removed becomes a pseudo-image `F in R^{C x H x W}` through
//! PointPillars.
//!
//! - [`Pillarizer`]: points to pillars of decorated points on the CPU, with
//!   no tensors; out-of-range and overflowing points are counted in a
//!   [`PillarReport`], never silently lost.
//! - [`PillarFeatureNet`]: Linear (no bias), a BatchNorm over the real
//!   points ([`MaskedBatchNorm`]), ReLU, a max over each pillar, then the
//!   scatter to `[B, C, H, W]` ([`scatter_pillars`]: a CPU custom op with
//!   its adjoint as backward, checked against `index_add`). One call
//!   encodes a batch of scans of different sizes.
//! - [`BevConfig`]: the grid and the sizes; presets `paper` (216 x 248,
//!   C = 64) and `tiny` (108 x 124, C = 16).
//!
//! The grid's rows run along x (forward), its columns along y (left):
//! `F[c, i, j]` covers the cell whose centre is
//! `(x_min + (i + 0.5) dx, y_min + (j + 0.5) dy)`.
//!
//! ```
//! use candle::{DType, Device};
//! use candle_nn::{VarBuilder, VarMap};
//! use tdfa_bev::{BevConfig, PillarFeatureNet};
//! use tdfa_radar::{RadarPoint, RadarScan};
//!
//! let vars = VarMap::new();
//! let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
//! let net = PillarFeatureNet::new(BevConfig::tiny(), vb)?;
//! let p = RadarPoint { x: 10.0, y: 1.0, z: 0.5, v_r: -3.0, rcs: 5.0 };
//! let scan = RadarScan::from_points(&[p], 0.0);
//! let (map, reports) = net.encode(&[scan], false)?;
//! assert_eq!(map.dims(), &[1, 16, 108, 124]);
//! assert_eq!(reports[0].kept, 1);
//! # Ok::<(), tdfa_bev::Error>(())
//! ```

mod config;
mod error;
mod pfn;
mod pillars;
mod scatter;

pub use config::{BevConfig, POINT_FEATURES};
pub use error::{Error, Result};
pub use pfn::{BUFFER_NAMES, MaskedBatchNorm, PillarFeatureNet, is_buffer};
pub use pillars::{PillarBatch, PillarReport, Pillarizer};
pub use scatter::{ScatterPath, scatter_pillars};
