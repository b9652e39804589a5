//! Trajectory-guided feature alignment of TDFANet (paper Sec. III-B): the K
//! BEV maps of a window are aligned to the newest by the trajectory
//! integrated from the scans' ego-velocities, so that one object's features
//! land in one cell in every frame.
//!
//! - [`Trajectory::from_motion`]: each older frame's displacement to the
//!   newest in metres and in cells (eq. 4-5), with each step's real `dt`
//!   from the timestamps (the configured frame rate only where they are
//!   missing, counted); optionally (off by default, beyond the paper) a
//!   yaw rate that rotates as well.
//! - [`translate`]: the warp `F^a[i, j] = F(i + dx, j + dy)`, bilinear, zero
//!   outside, differentiable in the features; a CPU kernel (a candle custom
//!   op whose backward is the opposite shift) beside a composed path for
//!   any backend and the general sampler [`sample_bilinear`], which also
//!   serves rotations.
//! - [`Aligner`]: the two together for a window (or a batch of windows).
//!
//! Sign convention (DESIGN.md): a static point at `p` in the newest frame
//! `t` was at `p + d(k -> t)` in frame `k`, where `d(k -> t)` is the radar's
//! displacement from `k` to `t`; so a radar driving forward samples older
//! maps at larger row indices.
//!
//! ```
//! use candle::{Device, Tensor};
//! use tdfa_align::{AlignConfig, Aligner, Grid, MotionSample};
//!
//! let grid = Grid { x_min_m: 0.0, y_min_m: -4.0, cell_m: [0.5, 0.5], rows: 16, cols: 16 };
//! let aligner = Aligner::new(AlignConfig::default(), grid)?;
//! let motion: Vec<MotionSample> = (0..3)
//!     .map(|k| MotionSample {
//!         velocity_mps: [10.0, 0.0, 0.0],
//!         timestamp_secs: Some(0.1 * k as f64),
//!         yaw_rate_rps: None,
//!     })
//!     .collect();
//! let trajectory = aligner.trajectory(&motion)?;
//! // 2 m in 0.2 s: the oldest map is sampled 4 cells ahead.
//! assert!((trajectory.offsets[0].shift_cells[0] - 4.0).abs() < 1e-9);
//! let maps: Vec<Tensor> = (0..3)
//!     .map(|_| Tensor::ones((1, 8, 16, 16), candle::DType::F32, &Device::Cpu))
//!     .collect::<candle::Result<_>>()?;
//! let aligned = aligner.align(&maps, &[trajectory])?;
//! assert_eq!(aligned[0].dims(), &[1, 8, 16, 16]);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod align;
mod error;
mod trajectory;
mod warp;

pub use align::Aligner;
pub use error::{Error, Result};
pub use trajectory::{AlignConfig, FrameOffset, Grid, MotionSample, Trajectory};
pub use warp::{WarpPath, sample_bilinear, translate};
