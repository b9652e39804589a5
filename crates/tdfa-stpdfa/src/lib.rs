//! Spatio-temporal pyramid deformable feature aggregation (TDFANet Sec.
//! III-C) and the descriptor head (Sec. III-D): K aligned BEV maps in, a
//! unit-norm descriptor out.
//!
//! - [`Pyramid`]: three residual stages (BasicBlock, stride 2) shared by
//!   the frames: levels 0..3 with C, 2C, 4C, 8C channels.
//! - [`deformable_sample`]: the deformable attention op, twice: a
//!   reference from candle primitives that any backend runs, and a CPU
//!   kernel (a custom op with its own backward, rayon, no allocation per
//!   sample) checked against it.
//! - [`DfaLayer`]: eq. 6-9 with Deformable DETR's post-LN block and FFN,
//!   with a LayerNorm that trains ([`LayerNorm`]) and a bilinear upsample
//!   built from matrix products ([`upsample_bilinear`]).
//! - [`GemHead`]: 1x1 MLP to 256 channels, GeM with a learnable `p`, L2.
//! - [`Stpdfa`]: all of it, with the ablation switches of Table II
//!   (`pyramid`, `deformable` in [`StpdfaConfig`]).
//!
//! ```
//! use candle::{DType, Device, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//! use tdfa_stpdfa::{Stpdfa, StpdfaConfig};
//!
//! let vars = VarMap::new();
//! let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
//! let net = Stpdfa::new(StpdfaConfig::tiny(), vb)?;
//! let frames: Vec<Tensor> = (0..3)
//!     .map(|_| Tensor::rand(0f32, 1.0, (1, 16, 24, 20), &Device::Cpu))
//!     .collect::<candle::Result<_>>()?;
//! let descriptor = net.forward(&frames, None)?;
//! assert_eq!(descriptor.dims(), &[1, 256]);
//! # Ok::<(), tdfa_stpdfa::Error>(())
//! ```

mod aggregator;
mod batch_norm;
mod config;
mod conv;
mod cpu;
mod dfa;
mod dropout;
mod elementwise;
mod error;
mod ffn;
mod gem;
mod head;
mod layer_norm;
mod linear;
mod nn;
mod op;
mod pyramid;
mod softmax;
mod transpose;
mod upsample;

pub use aggregator::Stpdfa;
pub use config::{LEVELS, MAX_LEVEL_GROWTH, MAX_LEVEL_WIDTH, StpdfaConfig};
pub use conv::Conv;
pub use dfa::{
    DeformableAttention, DfaLayer, PointDrift, initial_offsets, reference_points, sampling_drift,
};
pub use dropout::dropout;

pub use error::{Error, Result};
pub use gem::gem;
pub use head::GemHead;
pub use nn::{LayerNorm, from_tokens, linear_xavier, to_tokens, upsample_bilinear};
pub use op::{
    OpPath, deformable_sample, deformable_sample_from_cells, deformable_sample_reference,
};
pub use pyramid::{BasicBlock, Pyramid};

/// What a hand-written CPU kernel (a candle custom op) needs to read its
/// inputs in place, shared with the other model crates' ops (tdfa-peers'
/// sparse convolution).
pub mod kernel {
    pub use crate::cpu::{contiguous, float_slices};
}
/// The generator that training takes (dropout masks).
pub use rand_chacha::ChaCha8Rng;
