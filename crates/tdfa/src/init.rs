//! Seeded initialisation: candle draws initial weights from its CPU
//! generator, which cannot be seeded, so two runs would start apart. This
//! backend for a `VarBuilder` creates each variable of a `VarMap` from a
//! ChaCha8 stream seeded by the run's seed and the variable's name, with
//! the distribution the layer asked for.

use candle::{DType, Device, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use tdfa_radar::random::{gaussian, scan_rng, uniform};

use crate::checkpoint::fnv1a64;

struct Seeded {
    vars: VarMap,
    seed: u64,
}

fn values(init: Init, shape: &Shape, seed: u64, name: &str) -> Vec<f64> {
    let n = shape.elem_count();
    let mut rng = scan_rng(seed ^ fnv1a64(name.as_bytes()), 0);
    match init {
        Init::Const(v) => vec![v; n],
        Init::Randn { mean, stdev } => (0..n).map(|_| mean + stdev * gaussian(&mut rng)).collect(),
        Init::Uniform { lo, up } => (0..n).map(|_| uniform(&mut rng, lo, up)).collect(),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Uniform => {
                    let bound = 3f64.sqrt() * std;
                    (0..n).map(|_| uniform(&mut rng, -bound, bound)).collect()
                }
                candle_nn::init::NormalOrUniform::Normal => {
                    (0..n).map(|_| std * gaussian(&mut rng)).collect()
                }
            }
        }
    }
}

impl SimpleBackend for Seeded {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle::Result<Tensor> {
        let mut data = self
            .vars
            .data()
            .lock()
            .map_err(|_| candle::Error::Msg("the variable map's lock is poisoned".into()))?;
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle::bail!("variable `{name}` is {:?}, asked for {s:?}", v.shape());
            }
            return Ok(v.as_tensor().clone());
        }
        let t = Tensor::from_vec(values(h, &s, self.seed, name), s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle::Result<Tensor> {
        candle::bail!("`{name}`: a seeded VarMap creates variables, use `get`")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.vars.data().lock().is_ok_and(|d| d.contains_key(name))
    }
}

/// A builder whose new variables land in `vars`, drawn from `seed`: the
/// same seed gives the same initial weights, in any order of creation.
pub fn seeded_var_builder(
    vars: &VarMap,
    seed: u64,
    dtype: DType,
    device: &Device,
) -> VarBuilder<'static> {
    let backend: Box<dyn SimpleBackend> = Box::new(Seeded {
        vars: vars.clone(),
        seed,
    });
    VarBuilder::from_backend(backend, dtype, device.clone())
}
