//! The trajectory of a window from its ego-velocities (paper eq. 4-5).

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// How a window is aligned.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlignConfig {
    /// The radar's frame rate (Hz), used for a step only when its
    /// timestamps are missing or not increasing (eq. 4's `f_r`).
    pub frame_rate_hz: f64,
    /// Beyond the paper, off by default: rotate by the yaw rate of each
    /// sample as well as translate.
    pub use_yaw_rate: bool,
    /// Beyond the paper, off by default: round each translation to whole
    /// cells of the level it moves, so that a cell moves whole instead
    /// of being resampled bilinearly over four (the paper resamples).
    /// Translations only: with `use_yaw_rate` an error. Absent in a
    /// config written before it: off.
    #[serde(default)]
    pub whole_cells: bool,
}

impl Default for AlignConfig {
    fn default() -> Self {
        Self {
            frame_rate_hz: 10.0,
            use_yaw_rate: false,
            whole_cells: false,
        }
    }
}

impl AlignConfig {
    /// Checks every value.
    pub fn validate(&self) -> Result<()> {
        if !(self.frame_rate_hz.is_finite() && self.frame_rate_hz > 0.0) {
            return Err(Error::InvalidConfig {
                key: "frame_rate_hz",
                reason: format!("{} must be positive", self.frame_rate_hz),
            });
        }
        if self.whole_cells && self.use_yaw_rate {
            return Err(Error::InvalidConfig {
                key: "whole_cells",
                reason: "rounds translations to whole cells, and `use_yaw_rate` rotates: \
                         set one of them"
                    .into(),
            });
        }
        Ok(())
    }
}

/// The BEV grid, as the alignment sees it: rows along x, columns along y,
/// cell `(i, j)` centred at `(x_min + (i + 0.5) dx, y_min + (j + 0.5) dy)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    /// Lower x edge of row 0 (m).
    pub x_min_m: f64,
    /// Lower y edge of column 0 (m).
    pub y_min_m: f64,
    /// Cell size along x and y (m): eq. 5's `h` and `w`.
    pub cell_m: [f64; 2],
    /// Rows `H`.
    pub rows: usize,
    /// Columns `W`.
    pub cols: usize,
}

impl Grid {
    /// Checks the sizes.
    pub fn validate(&self) -> Result<()> {
        let ok = self.x_min_m.is_finite()
            && self.y_min_m.is_finite()
            && self.cell_m.iter().all(|c| c.is_finite() && *c > 0.0)
            && self.rows > 0
            && self.cols > 0;
        if ok {
            Ok(())
        } else {
            Err(Error::InvalidConfig {
                key: "grid",
                reason: format!("{self:?} is not a grid of positive cells"),
            })
        }
    }

    /// The centre of cell `(i, j)` in metres.
    pub fn centre(&self, i: usize, j: usize) -> [f64; 2] {
        [
            self.x_min_m + (i as f64 + 0.5) * self.cell_m[0],
            self.y_min_m + (j as f64 + 0.5) * self.cell_m[1],
        ]
    }
}

/// What is known of the radar's motion at one scan.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MotionSample {
    /// The radar's velocity in its own frame (m/s; x forward, y left).
    pub velocity_mps: [f64; 3],
    /// The scan's timestamp (s), if it has a usable one.
    pub timestamp_secs: Option<f64>,
    /// The yaw rate (rad/s, counter-clockwise), from an IMU or estimated;
    /// used only with [`AlignConfig::use_yaw_rate`].
    pub yaw_rate_rps: Option<f64>,
}

/// Where an older frame's map must be sampled to line up with the newest.
///
/// A point at `p` in the newest frame is at `R(yaw) p + shift_m` in this
/// frame, so the aligned map is `F^a[i, j] = F(i + shift_cells[0], j +
/// shift_cells[1])` when `yaw_rad` is zero (DESIGN.md's convention).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FrameOffset {
    /// The radar's displacement from this frame to the newest, in this
    /// frame's axes (m).
    pub shift_m: [f64; 2],
    /// `shift_m` in cells (eq. 5).
    pub shift_cells: [f64; 2],
    /// The newest frame's heading relative to this one (rad).
    pub yaw_rad: f64,
}

impl FrameOffset {
    /// Whether the offset is a pure translation.
    pub fn is_translation(&self) -> bool {
        self.yaw_rad == 0.0
    }
}

/// The offsets of a window's frames to its newest frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// Per frame, oldest first; the last (the newest) is zero.
    pub offsets: Vec<FrameOffset>,
    /// Steps whose time came from the configured frame rate because the
    /// timestamps were missing or not increasing.
    pub frame_rate_steps: usize,
}

/// A planar rigid motion: `p -> R(yaw) p + t`.
#[derive(Debug, Clone, Copy)]
struct Se2 {
    yaw: f64,
    t: [f64; 2],
}

impl Se2 {
    fn rotate(yaw: f64, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = yaw.sin_cos();
        [c * p[0] - s * p[1], s * p[0] + c * p[1]]
    }

    /// `self` after `other`: `p -> self(other(p))`.
    fn compose(self, other: Se2) -> Se2 {
        let r = Self::rotate(self.yaw, other.t);
        Se2 {
            yaw: self.yaw + other.yaw,
            t: [r[0] + self.t[0], r[1] + self.t[1]],
        }
    }
}

/// The pose of the next frame in this one after `dt` seconds at a constant
/// body velocity `v` and yaw rate `w`: the exact arc.
fn step(v: [f64; 2], w: f64, dt: f64) -> Se2 {
    let theta = w * dt;
    let t = if theta.abs() < 1e-9 {
        [v[0] * dt, v[1] * dt]
    } else {
        let (s, c) = theta.sin_cos();
        [
            (s * v[0] - (1.0 - c) * v[1]) / w,
            ((1.0 - c) * v[0] + s * v[1]) / w,
        ]
    };
    Se2 { yaw: theta, t }
}

impl Trajectory {
    /// Integrates a window's motion, oldest sample first (paper eq. 4-5,
    /// with each step's real `dt`).
    ///
    /// The step from frame `k - 1` to `k` takes `dt = t_k - t_{k-1}` (or
    /// `1 / frame_rate_hz` when a timestamp is missing or time does not
    /// increase, counted) at frame `k - 1`'s velocity, as eq. 4 does. With
    /// [`AlignConfig::use_yaw_rate`] each step is an arc at that frame's
    /// yaw rate (zero where none is given); otherwise a straight line.
    pub fn from_motion(samples: &[MotionSample], cfg: &AlignConfig, grid: &Grid) -> Result<Self> {
        cfg.validate()?;
        grid.validate()?;
        for (frame, s) in samples.iter().enumerate() {
            if !s.velocity_mps.iter().all(|v| v.is_finite()) {
                return Err(Error::InvalidMotion {
                    frame,
                    reason: format!("velocity {:?} is not finite", s.velocity_mps),
                });
            }
            if cfg.use_yaw_rate
                && let Some(w) = s.yaw_rate_rps
                && !w.is_finite()
            {
                return Err(Error::InvalidMotion {
                    frame,
                    reason: format!("yaw rate {w} is not finite"),
                });
            }
        }
        let n = samples.len();
        let mut offsets = vec![FrameOffset::default(); n];
        let mut frame_rate_steps = 0;
        // Pose of the newest frame in frame k, built from the newest back.
        let mut newest_in_k = Se2 {
            yaw: 0.0,
            t: [0.0; 2],
        };
        for k in (0..n.saturating_sub(1)).rev() {
            let (a, b) = (&samples[k], &samples[k + 1]);
            let dt = match (a.timestamp_secs, b.timestamp_secs) {
                (Some(ta), Some(tb)) if (tb - ta).is_finite() && tb > ta => tb - ta,
                _ => {
                    frame_rate_steps += 1;
                    1.0 / cfg.frame_rate_hz
                }
            };
            let w = if cfg.use_yaw_rate {
                a.yaw_rate_rps.unwrap_or(0.0)
            } else {
                0.0
            };
            let v = [a.velocity_mps[0], a.velocity_mps[1]];
            newest_in_k = step(v, w, dt).compose(newest_in_k);
            offsets[k] = FrameOffset {
                shift_m: newest_in_k.t,
                shift_cells: [
                    newest_in_k.t[0] / grid.cell_m[0],
                    newest_in_k.t[1] / grid.cell_m[1],
                ],
                yaw_rad: newest_in_k.yaw,
            };
        }
        Ok(Self {
            offsets,
            frame_rate_steps,
        })
    }

    /// Where output cell `(i, j)` of the newest frame samples frame `k`'s
    /// map, in fractional cell indices (`(i, j)` itself at zero offset).
    pub fn source_cell(offset: &FrameOffset, grid: &Grid, i: usize, j: usize) -> [f64; 2] {
        let p = grid.centre(i, j);
        let r = Se2::rotate(offset.yaw_rad, p);
        let q = [r[0] + offset.shift_m[0], r[1] + offset.shift_m[1]];
        [
            (q[0] - grid.x_min_m) / grid.cell_m[0] - 0.5,
            (q[1] - grid.y_min_m) / grid.cell_m[1] - 0.5,
        ]
    }
}
