//! Inference on recorded sequences: a trained model from a checkpoint,
//! the front end of every scan, and the descriptor of the window ending at
//! each scan, in batches. The trainer describes through the same
//! functions.

use std::path::Path;

use candle::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;
use tdfa_data::{FrameRef, Sequence};
use tdfa_radar::random::scan_rng;

use tdfa_retrieval::Report;

use crate::checkpoint::{self, CheckpointMeta};
use crate::eval::{EvalPlan, SetClosures, descriptor_report, verified_report};
use crate::model::{FrontEnd, TdfaNet};
use crate::progress::Progress;
use crate::{Error, Result};

/// The front end of every scan of `seq`, the `index`-th sequence of a
/// dataset, in parallel; each scan's RANSAC is seeded by (`seed`, `index`,
/// its position), so the result does not depend on the thread count.
pub fn front_ends(net: &TdfaNet, seq: &Sequence, index: usize, seed: u64) -> Vec<FrontEnd> {
    let seed = seed ^ 0x7464_6661_u64.wrapping_mul(index as u64 + 1);
    seq.scans
        .par_iter()
        .enumerate()
        .map(|(k, scan)| net.front_end(scan, &mut scan_rng(seed, k)))
        .collect()
}

/// The window of `k` front ends ending at frame `f`; a frame too early for
/// a whole window uses the first whole one.
pub fn window(fronts: &[Vec<FrontEnd>], k: usize, f: FrameRef) -> Result<&[FrontEnd]> {
    let seq = fronts
        .get(f.sequence)
        .ok_or_else(|| Error::Model(format!("no sequence {}", f.sequence)))?;
    let newest = f.scan.max(k.max(1) - 1).min(seq.len().saturating_sub(1));
    seq.get((newest + 1).saturating_sub(k)..=newest)
        .filter(|w| w.len() == k)
        .ok_or_else(|| Error::Model(format!("sequence {} is shorter than a window", f.sequence)))
}

/// The windows of `k` front ends ending at each of `frames` ([`window`]).
pub(crate) fn windows<'a>(
    fronts: &'a [Vec<FrontEnd>],
    k: usize,
    frames: &[FrameRef],
) -> Result<Vec<&'a [FrontEnd]>> {
    frames.iter().map(|f| window(fronts, k, *f)).collect()
}

/// The descriptors `[n, d]` (row-major) of the windows ending at
/// `frames`, `batch` windows at a time, in evaluation mode; each batch is
/// reported to `progress` (phase `"describing"`, in frames).
pub fn describe_frames(
    net: &TdfaNet,
    fronts: &[Vec<FrontEnd>],
    frames: &[FrameRef],
    batch: usize,
    progress: &mut dyn Progress,
) -> Result<Vec<f32>> {
    let k = net.config().frames;
    let batch = batch.max(1);
    let mut out = Vec::with_capacity(frames.len() * net.config().descriptor_dim());
    progress.start("describing", 0, frames.len());
    for (i, chunk) in frames.chunks(batch).enumerate() {
        let d = net.describe(&windows(fronts, k, chunk)?, None)?;
        out.extend(d.flatten_all()?.to_vec1::<f32>()?);
        progress.advance(i * batch + chunk.len(), "");
    }
    progress.finish();
    Ok(out)
}

/// [`describe_frames`] the way the cached streaming path computes them
/// ([`TdfaNet::describe_cached`]): each sequence is walked in order, each
/// scan's pyramid levels computed once and kept for the next K - 1
/// windows. `frames` must be sorted (as [`crate::eval::EvalPlan`] keeps
/// them).
pub fn describe_frames_cached(
    net: &TdfaNet,
    fronts: &[Vec<FrontEnd>],
    frames: &[FrameRef],
    progress: &mut dyn Progress,
) -> Result<Vec<f32>> {
    if frames.windows(2).any(|w| w[0] > w[1]) {
        return Err(Error::Model("frames to describe must be sorted".into()));
    }
    let k = net.config().frames.max(1);
    let mut out = Vec::with_capacity(frames.len() * net.config().descriptor_dim());
    progress.start("describing", 0, frames.len());
    let mut done = 0;
    let mut start = 0;
    while start < frames.len() {
        let seq = frames[start].sequence;
        let end = start + frames[start..].partition_point(|f| f.sequence == seq);
        let fs = fronts
            .get(seq)
            .ok_or_else(|| Error::Model(format!("no sequence {seq}")))?;
        // (scan, its levels) of the last K scans walked.
        let mut kept: std::collections::VecDeque<(usize, Vec<Tensor>)> =
            std::collections::VecDeque::with_capacity(k);
        for f in &frames[start..end] {
            let w = window(fronts, k, *f)?;
            let newest = f.scan.max(k - 1).min(fs.len() - 1);
            let first = newest + 1 - w.len();
            // Walk forward to `newest`, encoding each scan once.
            let mut next = kept.back().map_or(first, |(s, _)| s + 1).max(first);
            while next <= newest {
                if kept.len() == k {
                    kept.pop_front();
                }
                kept.push_back((next, net.encode_levels(&fs[next])?));
                next += 1;
            }
            while kept.front().is_some_and(|(s, _)| *s < first) {
                kept.pop_front();
            }
            let levels: Vec<Vec<Tensor>> = kept.iter().map(|(_, l)| l.clone()).collect();
            let motions: Vec<_> = w.iter().map(|f| f.motion).collect();
            let d = net.describe_cached(&levels, &motions)?;
            out.extend(d.flatten_all()?.to_vec1::<f32>()?);
            done += 1;
            progress.advance(done, "");
        }
        start = end;
    }
    progress.finish();
    Ok(out)
}

/// Every frame of every sequence, in order.
fn all_frames(fronts: &[Vec<FrontEnd>]) -> Vec<FrameRef> {
    fronts
        .iter()
        .enumerate()
        .flat_map(|(s, f)| (0..f.len()).map(move |scan| FrameRef { sequence: s, scan }))
        .collect()
}

/// A trained model for inference: the network with a checkpoint's
/// weights as plain tensors (no optimiser state, no variables: no forward
/// pass records a gradient graph that would keep its intermediate maps
/// alive until the descriptor is dropped).
pub struct Describer {
    net: TdfaNet,
    meta: CheckpointMeta,
}

impl std::fmt::Debug for Describer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Describer")
            .field("config", self.net.config())
            .field("step", &self.meta.step)
            .finish()
    }
}

/// How to describe the windows of a plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DescribePath {
    /// Each window's maps aligned, then the pyramid and the DFA layers
    /// ([`describe_frames`]).
    #[default]
    Exact,
    /// Each scan's pyramid levels once, translated per level
    /// ([`describe_frames_cached`]).
    CachedPyramid,
}

impl Describer {
    /// The model of checkpoint `name` in `dir`, on the CPU.
    pub fn from_checkpoint(dir: &Path, name: &str) -> Result<Self> {
        let loaded = checkpoint::load(dir, name, &Device::Cpu)?;
        let cfg = loaded.config()?;
        let vb = VarBuilder::from_tensors(loaded.weights, DType::F32, &Device::Cpu);
        let mut net = TdfaNet::new(cfg, vb)?;
        net.set_whitening(checkpoint::whitening_of(&loaded.state)?)?;
        Ok(Self {
            net,
            meta: loaded.meta,
        })
    }

    /// The network.
    pub fn net(&self) -> &TdfaNet {
        &self.net
    }

    /// Sets or clears the whitening its descriptors get (the checkpoint's,
    /// when it has one); `None` gives the model's own descriptors.
    pub fn set_whitening(&mut self, whitening: Option<tdfa_retrieval::Whitening>) -> Result<()> {
        self.net.set_whitening(whitening)
    }

    /// What the checkpoint's sidecar says (step, epoch, metrics).
    pub fn meta(&self) -> &CheckpointMeta {
        &self.meta
    }

    /// The descriptor of the window ending at every scan of every sequence
    /// in `sequences` (the `indices` of a dataset, for seeding), `[n, d]`
    /// row-major in sequence then scan order.
    pub fn describe_sequences(
        &self,
        sequences: &[&Sequence],
        indices: &[usize],
        seed: u64,
        progress: &mut dyn Progress,
    ) -> Result<Vec<f32>> {
        Ok(self
            .describe_sequences_fronts(sequences, indices, seed, progress)?
            .1)
    }

    /// [`Describer::describe_sequences`] with the window points of every
    /// scan in the same order ([`crate::closure::window_points`]), for
    /// verifying closures against them.
    pub fn describe_sequences_with_points(
        &self,
        sequences: &[&Sequence],
        indices: &[usize],
        seed: u64,
        progress: &mut dyn Progress,
    ) -> Result<(Vec<f32>, Vec<tdfa_verify::Points>)> {
        let (fronts, d) = self.describe_sequences_fronts(sequences, indices, seed, progress)?;
        let k = self.net.config().frames;
        let frames = all_frames(&fronts);
        let points = frames
            .par_iter()
            .map(|f| Ok(crate::closure::window_points(window(&fronts, k, *f)?)))
            .collect::<Result<Vec<_>>>()?;
        Ok((d, points))
    }

    fn describe_sequences_fronts(
        &self,
        sequences: &[&Sequence],
        indices: &[usize],
        seed: u64,
        progress: &mut dyn Progress,
    ) -> Result<(Vec<Vec<FrontEnd>>, Vec<f32>)> {
        if sequences.len() != indices.len() {
            return Err(Error::Model(format!(
                "{} sequences with {} indices",
                sequences.len(),
                indices.len()
            )));
        }
        let fronts: Vec<Vec<FrontEnd>> = sequences
            .iter()
            .zip(indices)
            .map(|(s, &i)| front_ends(&self.net, s, i, seed))
            .collect();
        let frames = all_frames(&fronts);
        let d = describe_frames(&self.net, &fronts, &frames, 8, progress)?;
        Ok((fronts, d))
    }

    /// The model scored by `plan`, built on `sequences` (a dataset's, in
    /// order): the front ends of the sequences the plan uses, seeded by
    /// `seed` as the trainer seeds them, every frame described once by
    /// `path`.
    pub fn evaluate(
        &self,
        sequences: &[Sequence],
        plan: &EvalPlan,
        title: &str,
        seed: u64,
        path: DescribePath,
        progress: &mut dyn Progress,
    ) -> Result<Report> {
        let (_, d) = self.describe_plan(sequences, plan, seed, path, progress)?;
        descriptor_report(title, plan, &d, self.net.config().descriptor_dim())
    }

    /// [`Describer::evaluate`] with and without verification, from the
    /// same descriptors: the plain report, the verified one
    /// ([`crate::eval::verified_report`], each frame's window of front-end
    /// points against its candidates') and what verification did per set.
    #[allow(clippy::too_many_arguments)]
    pub fn evaluate_verified(
        &self,
        sequences: &[Sequence],
        plan: &EvalPlan,
        title: &str,
        seed: u64,
        path: DescribePath,
        verify: &tdfa_verify::VerifyConfig,
        closures: &crate::closure::ClosureConfig,
        progress: &mut dyn Progress,
    ) -> Result<(Report, Report, Vec<SetClosures>)> {
        let (fronts, d) = self.describe_plan(sequences, plan, seed, path, progress)?;
        let dim = self.net.config().descriptor_dim();
        let plain = descriptor_report(title, plan, &d, dim)?;
        let k = self.net.config().frames;
        let points = plan
            .frames
            .par_iter()
            .map(|f| Ok(crate::closure::window_points(window(&fronts, k, *f)?)))
            .collect::<Result<Vec<_>>>()?;
        let poses: Vec<&[tdfa_data::Pose]> = sequences.iter().map(|s| s.poses.as_slice()).collect();
        let verified_title = format!("{title}, verified");
        let (verified, sets) = verified_report(
            &verified_title,
            plan,
            &d,
            dim,
            &points,
            k,
            &poses,
            verify,
            closures,
        )?;
        Ok((plain, verified, sets))
    }

    /// The front ends of the sequences `plan` uses (empty for the others)
    /// and the descriptors of its frames (`[n, d]` row-major, in
    /// [`EvalPlan::frames`]' order, as [`crate::eval::descriptor_report`]
    /// and [`crate::eval::descriptor_report_with_misses`] take them), seeded as
    /// [`Describer::evaluate`] seeds them.
    pub fn describe_plan(
        &self,
        sequences: &[Sequence],
        plan: &EvalPlan,
        seed: u64,
        path: DescribePath,
        progress: &mut dyn Progress,
    ) -> Result<(Vec<Vec<FrontEnd>>, Vec<f32>)> {
        let fronts: Vec<Vec<FrontEnd>> = sequences
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let used = plan.frames.iter().any(|f| f.sequence == i);
                if used {
                    front_ends(&self.net, s, i, seed)
                } else {
                    Vec::new()
                }
            })
            .collect();
        let d = match path {
            DescribePath::Exact => describe_frames(&self.net, &fronts, &plan.frames, 8, progress)?,
            DescribePath::CachedPyramid => {
                describe_frames_cached(&self.net, &fronts, &plan.frames, progress)?
            }
        };
        Ok((fronts, d))
    }
}
