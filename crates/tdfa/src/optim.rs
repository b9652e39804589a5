//! [`Adam`]: Adam with its state in the open, so that a checkpoint can
//! hold the moments and a resumed run continue exactly.
//!
//! The update is candle's `AdamW` to the operation (the tests check equal
//! bits); candle keeps its moments private, which rules out a resume that
//! matches an uninterrupted run.

use std::collections::BTreeMap;

use candle::backprop::GradStore;
use candle::{Tensor, Var};

use crate::{Error, Result};

/// Adam's settings (DESIGN.md: lr 8e-4, no weight decay).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    /// Learning rate (the trainer sets it every step for its schedule).
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Added to the root of the second moment.
    pub eps: f64,
    /// Decoupled weight decay (AdamW); 0 is plain Adam.
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr: 8e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

#[derive(Debug)]
struct Slot {
    var: Var,
    m: Tensor,
    v: Tensor,
    /// This variable's learning rate over the optimiser's (1 unless
    /// [`Adam::scale_lr`] set it).
    lr_scale: f64,
}

/// Adam over named variables, visited in name order.
#[derive(Debug)]
pub struct Adam {
    slots: BTreeMap<String, Slot>,
    step: usize,
    cfg: AdamConfig,
}

impl Adam {
    /// An optimiser for `vars` (name, variable), moments zero.
    pub fn new(vars: impl IntoIterator<Item = (String, Var)>, cfg: AdamConfig) -> Result<Self> {
        let mut slots = BTreeMap::new();
        for (name, var) in vars {
            let m = var.as_tensor().zeros_like()?;
            let v = var.as_tensor().zeros_like()?;
            slots.insert(
                name,
                Slot {
                    var,
                    m,
                    v,
                    lr_scale: 1.0,
                },
            );
        }
        Ok(Self {
            slots,
            step: 0,
            cfg,
        })
    }

    /// Steps taken.
    pub fn steps(&self) -> usize {
        self.step
    }

    /// The settings.
    pub fn config(&self) -> &AdamConfig {
        &self.cfg
    }

    /// Sets the learning rate (for a schedule).
    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// Scales the learning rate (and so the decoupled weight decay) of the
    /// variables whose names `matches` by `scale`, as a PyTorch parameter
    /// group with its own `lr` (Deformable DETR's `lr_linear_proj_mult`
    /// on the sampling offsets). 0 freezes them; their moments still
    /// follow the gradients. Returns how many variables it scaled. The
    /// scales are settings, not state: a resumed run sets them again.
    pub fn scale_lr(&mut self, matches: impl Fn(&str) -> bool, scale: f64) -> usize {
        let mut n = 0;
        for (name, slot) in &mut self.slots {
            if matches(name) {
                slot.lr_scale = scale;
                n += 1;
            }
        }
        n
    }

    /// One update from `grads`; variables without a gradient are left as
    /// they are (their moments too).
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let AdamConfig {
            lr,
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.cfg;
        let scale_m = 1.0 / (1.0 - beta1.powi(self.step as i32));
        let scale_v = 1.0 / (1.0 - beta2.powi(self.step as i32));
        for slot in self.slots.values_mut() {
            let Some(g) = grads.get(slot.var.as_tensor()) else {
                continue;
            };
            let m = ((&slot.m * beta1)? + (g * (1.0 - beta1))?)?;
            let v = ((&slot.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&m * scale_m)?;
            let v_hat = (&v * scale_v)?;
            // `lr * 1.0` is `lr` exactly: unscaled variables update as
            // before.
            let lr = lr * slot.lr_scale;
            let theta = (slot.var.as_tensor() * (1.0 - lr * weight_decay))?;
            let adjusted = (m_hat / (v_hat.sqrt()? + eps)?)?;
            slot.var.set(&(theta - (adjusted * lr)?)?)?;
            slot.m = m;
            slot.v = v;
        }
        Ok(())
    }

    /// The moments by name (`m.<var>`, `v.<var>`), for a checkpoint.
    pub fn state(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        for (name, slot) in &self.slots {
            out.insert(format!("m.{name}"), slot.m.clone());
            out.insert(format!("v.{name}"), slot.v.clone());
        }
        out
    }

    /// Restores the moments and the step count saved by [`Self::state`];
    /// every variable's moments must be there, with its shape.
    pub fn load_state(&mut self, step: usize, state: &BTreeMap<String, Tensor>) -> Result<()> {
        for (name, slot) in &mut self.slots {
            for (key, dst) in [("m", &mut slot.m), ("v", &mut slot.v)] {
                let full = format!("{key}.{name}");
                let t = state
                    .get(&full)
                    .ok_or_else(|| Error::Model(format!("optimiser state lacks `{full}`")))?;
                if t.dims() != dst.dims() {
                    return Err(Error::Model(format!(
                        "optimiser state `{full}` is {:?}, the variable {:?}",
                        t.dims(),
                        dst.dims()
                    )));
                }
                *dst = t.to_dtype(dst.dtype())?.to_device(dst.device())?;
            }
        }
        self.step = step;
        Ok(())
    }
}
