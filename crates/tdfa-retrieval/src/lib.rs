//! Descriptor retrieval for place recognition: an exact index over global
//! descriptors and the evaluation of what it retrieves. No tensor library.
//!
//! - [`DescriptorIndex`]: build from a batch or insert one at a time, exact
//!   top-k and radius search, [`Exclude`] recent entries, save and load. Two
//!   backends with the same answers: [`Backend::Flat`], the exact scan that
//!   is the reference, and [`Backend::ProjectedKdTree`], a kiddo KD-tree
//!   over a PCA projection with exact re-ranking (kiddo is built for low
//!   dimensions; in 256-d a plain tree is slower than a scan).
//! - [`evaluate`]: Recall@N (split by same/opposite direction), the
//!   precision/recall curve over the top-1 distance and its max F1;
//!   [`Report`] writes them as markdown, JSON and a PNG of the curves.
//!
//! ```
//! use tdfa_retrieval::{Backend, DescriptorIndex, Exclude};
//!
//! let db: Vec<f32> = (0..100 * 8).map(|i| ((i * 37) % 101) as f32).collect();
//! let index = DescriptorIndex::from_batch(8, &db, None, Backend::Flat)?;
//! let hits = index.search(&db[40..48], 3, Exclude::None)?;
//! assert_eq!(hits[0].index, 5);
//! assert_eq!(hits[0].distance_sq, 0.0);
//! # Ok::<(), tdfa_retrieval::Error>(())
//! ```

mod error;
mod eval;
mod index;
mod plot;
pub use plot::register_embedded_font;
mod store;
mod whiten;

pub use error::{Error, Result};
pub use eval::{Evaluation, QueryResult, Report, SetReport, evaluate};
pub use index::{Backend, DescriptorIndex, Exclude, MIN_EXPLAINED_VARIANCE, Neighbour};
pub use whiten::Whitening;
