//! The tdfa dataset layer: the format on disk, sequences with poses, the
//! evaluation split and ground truth by position, K-frame windows and
//! training tuples. No tensor library is involved.
//!
//! - [`Dataset`]: a folder with `manifest.toml` ([`Manifest`]) and per
//!   sequence a packed scan file ([`scanfile`]), `poses.csv` and optionally
//!   `ego_velocity.csv`; the layout is in `docs/dataset-format.md`. Reading
//!   is strict and bounded (typed errors with the file and byte offset);
//!   writing is atomic.
//! - [`check`] and [`merge`]: a dataset checked whole against the format
//!   and the protocol; datasets converted apart made into one.
//! - [`evaluation_sets`]: the per-scenario database/query sets and "All",
//!   with positives within 5 m from a kiddo tree ([`PositionIndex`]).
//! - [`windows`]: K consecutive scans, never across a time gap.
//! - [`TupleSampler`]: query, positives (near *and* facing the same way),
//!   negatives (optionally mined), other negative.
//! - [`formats`]: readers of public formats (View-of-Delft, aiMotive, TUM,
//!   KITTI and GPS poses), strict and bounded.
//!
//! ```
//! use tdfa_data::{Pose, PositionIndex, WindowConfig, windows};
//!
//! let poses: Vec<Pose> = (0..5).map(|i| Pose::planar(0.1 * i as f64, 2.0 * i as f64, 0.0, 0.0, 0.0)).collect();
//! let places = PositionIndex::new(&poses.iter().map(|p| [p.position[0], p.position[1]]).collect::<Vec<_>>());
//! assert_eq!(places.within([4.1, 0.0], 2.5), vec![2, 3, 1]); // nearest first
//! let t: Vec<f64> = poses.iter().map(|p| p.timestamp_secs).collect();
//! assert_eq!(windows(&t, WindowConfig::default()), vec![2, 3, 4]);
//! ```

mod check;
mod csv;
mod dataset;
mod error;
pub mod formats;
pub mod fsutil;
mod manifest;
mod merge;
mod places;
mod pose;
pub mod scanfile;
mod split;
mod tuples;
mod window;

pub use check::{CheckOptions, CheckReport, SequenceCheck, check};
pub use csv::{
    EGO_HEADER, POSES_HEADER, read_ego_velocities, read_poses, write_ego_velocities, write_poses,
};
pub use dataset::{Dataset, Sequence};
pub use error::{Error, Result};
pub use manifest::{MANIFEST_VERSION, Manifest, SensorInfo, SequenceInfo};
pub use merge::{MergeOptions, Merged, merge};
pub use places::PositionIndex;
pub use pose::{Pose, heading_difference};
pub use split::{
    ALL_SET, EvalSet, FrameRef, Query, REVERSE_SET, Radii, SequencePoses, Split, evaluation_sets,
    split_sets,
};
pub use tdfa_radar::PointLabel;
pub use tuples::{NegativeMiner, Tuple, TupleConfig, TupleSampler};
pub use window::{WindowConfig, window_frames, windows};
