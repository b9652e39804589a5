//! The DFA layers' feed-forward block with its residual as one CPU op:
//! `z = x + drop2(drop1(relu(x W1^T + b1)) W2^T + b2)`; without the
//! residual and the dropouts, the head's two-layer MLP.
//!
//! The hidden layer (`ffn_ratio` times the tokens' width: at the `paper`
//! preset's level 0 in training, 274 MB) is not kept for the backward: the
//! backward recomputes it from `x` with the same product and mask, so the
//! autograd graph keeps `z` alone (and `x`, which LayerNorm keeps anyway).
//! Composed, the graph kept the hidden layer, the second product and its
//! dropout, and candle's backward accumulated the hidden layer's gradient
//! through a zero tensor of its size. The recomputation adds one product
//! to the six of a training step's FFN (two forward, four backward). Each
//! layer is the linear op's product and gradients (`linear.rs`).

use candle::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor, WithDType};
use candle_nn::Linear;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::cpu::{View, contiguous, on_float, on_float_tensors};
use crate::dropout::{Mask, relu_dropout_at, relu_dropout_grad};
use crate::error::Result;
use crate::linear::{product, product_grads};
use crate::nn::apply_linear;

const OP: &str = "ffn";

/// Rows per rayon task: of the forward's blocks through both layers (the
/// products pack the weights once a block, so a block is not smaller) and
/// of the element-wise passes.
const ROWS: usize = 512;

/// The forward goes block by block from this many rows (eight blocks, so
/// that the tasks balance on the threads).
const BLOCKED_FROM: usize = 8 * ROWS;

/// `x` `[m, c]`; the layers packed with their biases as the last column:
/// `p1 = [W1 | b1]` `[hid, c + 1]`, `p2 = [W2 | b2]` `[out, hid + 1]`.
struct Ffn {
    m: usize,
    c: usize,
    hid: usize,
    out: usize,
    /// `x` added to the output (`out = c`).
    residual: bool,
    /// The hidden layer's dropout (after the ReLU) and the output's.
    masks: Option<(Mask, Mask)>,
    /// The output's shape: the input's with `out` last.
    shape: Shape,
}

/// Layer `[W | b]`'s weight view and bias, `rows x (cols + 1)` packed.
pub(crate) fn unpack<T: WithDType>(p: &[T], rows: usize, cols: usize) -> (View, Vec<T>) {
    let bias = (0..rows).map(|j| p[j * (cols + 1) + cols]).collect();
    (View::new(0, cols + 1, 1), bias)
}

/// A weight `[rows, cols]` and its bias packed as `[W | b]`.
fn pack<T: WithDType>(w: &[T], b: &[T], cols: usize) -> Vec<T> {
    w.chunks_exact(cols)
        .zip(b)
        .flat_map(|(row, &b)| row.iter().copied().chain(std::iter::once(b)))
        .collect()
}

impl Ffn {
    /// The output. On many rows, [`ROWS`] rows a rayon task go through
    /// both layers (a block's hidden layer stays in the task's cache and
    /// is never whole; in training the backward recomputes it anyway); on
    /// fewer than [`BLOCKED_FROM`] rows, both products run on all threads.
    fn forward<T: WithDType>(&self, x: &[T], p1: &[T], p2: &[T]) -> candle::Result<Vec<T>> {
        let (c, hid, out) = (self.c, self.hid, self.out);
        let (v1, b1) = unpack(p1, hid, c);
        let (v2, b2) = unpack(p2, out, hid);
        let layers = [(p1, v1, &b1[..]), (p2, v2, &b2[..])];
        let (m1, m2) = match &self.masks {
            Some((m1, m2)) => (Some(m1), Some(m2)),
            None => (None, None),
        };
        // Rows `first..` of the output from the second product's `y`.
        let finish = |z: &mut [T], y: &[T], first: usize| {
            let (at, xb) = (first * out, &x[first * c..]);
            for (i, (z, &y)) in z.iter_mut().zip(y).enumerate() {
                let f = m2.map_or(T::one(), |m2| m2.factor(at + i));
                let r = if self.residual { xb[i] } else { T::zero() };
                *z = r + y * f;
            }
        };
        let mut z = vec![T::zero(); self.m * out];
        if self.m < BLOCKED_FROM {
            let y = two_layer_rows(x, (c, hid, out), layers, 0, m1)?;
            z.par_chunks_mut(ROWS * out)
                .zip(y.par_chunks(ROWS * out))
                .enumerate()
                .for_each(|(k, (z, y))| finish(z, y, k * ROWS));
            return Ok(z);
        }
        z.par_chunks_mut(ROWS * out)
            .enumerate()
            .try_for_each(|(k, z)| -> candle::Result<()> {
                let (first, rows) = (k * ROWS, z.len() / out);
                let xb = &x[first * c..(first + rows) * c];
                let y = two_layer_rows(xb, (c, hid, out), layers, first, m1)?;
                finish(z, &y, first);
                Ok(())
            })?;
        Ok(z)
    }

    /// `[dx, dp1, dp2]` from the output's gradient `g`, by
    /// [`grads_by_blocks`] on many rows.
    fn backward<T: WithDType>(
        &self,
        x: &[T],
        p1: &[T],
        p2: &[T],
        g: &[T],
    ) -> candle::Result<[Vec<T>; 3]> {
        let (c, hid, out) = (self.c, self.hid, self.out);
        let ((v1, b1), (v2, b2)) = (unpack(p1, hid, c), unpack(p2, out, hid));
        let layers = [(p1, v1, &b1[..]), (p2, v2, &b2[..])];
        grads_by_blocks(self.m, c, |first, rows| {
            let xb = &x[first * c..(first + rows) * c];
            let gb = &g[first * out..(first + rows) * out];
            self.backward_rows(xb, layers, gb, first)
        })
    }

    /// [`Ffn::backward`] for the rows `first..` that `x` and `g` hold.
    fn backward_rows<T: WithDType>(
        &self,
        x: &[T],
        layers: [Layer<'_, T>; 2],
        g: &[T],
        first: usize,
    ) -> candle::Result<[Vec<T>; 3]> {
        let (c, hid, out) = (self.c, self.hid, self.out);
        let (m1, m2) = match &self.masks {
            Some((m1, m2)) => (Some(m1), Some(m2)),
            None => (None, None),
        };
        // Through the second dropout.
        let gu: std::borrow::Cow<'_, [T]> = match m2 {
            Some(m2) => g
                .iter()
                .enumerate()
                .map(|(i, &g)| g * m2.factor(first * out + i))
                .collect(),
            None => g.into(),
        };
        // The residual's gradient, the first layer's onto it.
        let onto = self.residual.then_some(g);
        two_layer_grads(x, (c, hid, out), layers, &gu, (first, m1), onto)
    }
}

/// The gradients of [`two_layer_rows`] for its rows `x` (the rows from
/// `first` on, where `mask`'s elements start) from `gu`, the gradient of
/// its output: the hidden layer recomputed, then the linear op's gradients
/// of each layer. `[dx (onto `onto` when given), dp1, dp2]`, the layers'
/// gradients packed as `[W | b]`.
pub(crate) fn two_layer_grads<T: WithDType>(
    x: &[T],
    (c, hid, out): (usize, usize, usize),
    [(p1, v1, b1), (p2, v2, _)]: [Layer<'_, T>; 2],
    gu: &[T],
    (first, mask): (usize, Option<&Mask>),
    onto: Option<&[T]>,
) -> candle::Result<[Vec<T>; 3]> {
    let rows = x.len() / c;
    let mut h = product(x, (rows, c, hid), (p1, v1), Some((b1, 1)))?;
    relu_dropout_at(&mut h, mask, first * hid);
    let (mut dh, dw2, db2) = product_grads(&h, (rows, hid, out), (p2, v2), gu, (1, None))?;
    // Through the ReLU and the first dropout: an element of `h` passed
    // exactly where it is positive.
    relu_dropout_grad(&h, &mut dh, mask);
    drop(h);
    let (dx, dw1, db1) = product_grads(x, (rows, c, hid), (p1, v1), &dh, (1, onto))?;
    Ok([dx, pack(&dw1, &db1, c), pack(&dw2, &db2, hid)])
}

/// The gradients of `m` rows of width `c` from `rows_grads(first, rows)`
/// (those rows' input gradient and two parameter gradients). On fewer
/// than [`BLOCKED_FROM`] rows one call; else rayon tasks of that many
/// rows, [`ROWS`] a call (a block's hidden layer and its gradient stay in
/// the task's cache and are never whole), the parameter gradients summed
/// in order, so that the result does not depend on the threads.
pub(crate) fn grads_by_blocks<T, F>(
    m: usize,
    c: usize,
    rows_grads: F,
) -> candle::Result<[Vec<T>; 3]>
where
    T: WithDType,
    F: Fn(usize, usize) -> candle::Result<[Vec<T>; 3]> + Sync,
{
    if m < BLOCKED_FROM {
        return rows_grads(0, m);
    }
    let add = |a: &mut [T], b: &[T]| a.iter_mut().zip(b).for_each(|(a, &b)| *a += b);
    let mut dx = vec![T::zero(); m * c];
    let parts = dx
        .par_chunks_mut(BLOCKED_FROM * c)
        .enumerate()
        .map(|(k, dx)| -> candle::Result<Option<[Vec<T>; 2]>> {
            let mut acc: Option<[Vec<T>; 2]> = None;
            for (j, dx) in dx.chunks_mut(ROWS * c).enumerate() {
                let [d, q1, q2] = rows_grads(k * BLOCKED_FROM + j * ROWS, dx.len() / c)?;
                dx.copy_from_slice(&d);
                match &mut acc {
                    None => acc = Some([q1, q2]),
                    Some([a1, a2]) => {
                        add(a1, &q1);
                        add(a2, &q2);
                    }
                }
            }
            Ok(acc)
        })
        .collect::<candle::Result<Vec<_>>>()?;
    let mut parts = parts.into_iter().flatten();
    let [mut dp1, mut dp2] = parts.next().unwrap_or_default();
    for [q1, q2] in parts {
        add(&mut dp1, &q1);
        add(&mut dp2, &q2);
    }
    Ok([dx, dp1, dp2])
}

impl CustomOp3 for Ffn {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let z = on_float!(xs, OP, T => self.forward::<T>(
            contiguous(xs, xl, OP)?,
            contiguous(s1, l1, OP)?,
            contiguous(s2, l2, OP)?,
        )?);
        Ok((z, self.shape.clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        p1: &Tensor,
        p2: &Tensor,
        _z: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let dev = x.device();
        let [dx, dp1, dp2] = on_float_tensors!(OP, [x, p1, p2, &grad], T, s => {
            let [dx, dp1, dp2] = self.backward::<T>(s[0], s[1], s[2], s[3])?;
            [
                Tensor::from_vec(dx, x.shape(), dev)?,
                Tensor::from_vec(dp1, p1.shape(), dev)?,
                Tensor::from_vec(dp2, p2.shape(), dev)?,
            ]
        });
        Ok((Some(dx), Some(dp1), Some(dp2)))
    }
}

/// A layer on the CPU: its weight (a view into a slice) and its bias.
pub(crate) type Layer<'a, T> = (&'a [T], View, &'a [T]);

/// `drop1(relu(x W1^T + b1)) W2^T + b2` for a block of rows `x` (`[rows,
/// c]`, the rows from `first` on of a larger input, where the mask's
/// elements start): the FFN's forward before its second dropout, and the
/// head's MLP. Inside a rayon task the products run on its thread.
pub(crate) fn two_layer_rows<T: WithDType>(
    x: &[T],
    (c, hid, out): (usize, usize, usize),
    [(w1, v1, b1), (w2, v2, b2)]: [Layer<'_, T>; 2],
    first: usize,
    mask: Option<&Mask>,
) -> candle::Result<Vec<T>> {
    let rows = x.len() / c;
    let mut h = product(x, (rows, c, hid), (w1, v1), Some((b1, 1)))?;
    relu_dropout_at(&mut h, mask, first * hid);
    product(&h, (rows, hid, out), (w2, v2), Some((b2, 1)))
}

/// `[W | b]`: a layer's weight with its bias as the last column.
pub(crate) fn packed(lin: &Linear) -> Result<Tensor> {
    let w = lin.weight();
    let b = match lin.bias() {
        Some(b) => b.unsqueeze(1)?,
        None => Tensor::zeros((w.dim(0)?, 1), w.dtype(), w.device())?,
    };
    Ok(Tensor::cat(&[w, &b], 1)?)
}

/// `x + dropout(ffn2(dropout(relu(ffn1(x)))))` on the last dimension of
/// `x` `[.., c]`: dropout with probability `p` and masks from `rng` in
/// training (the hidden layer's mask drawn first), none without an `rng`.
/// One op on the CPU (f32, f64); elsewhere candle's ops.
pub(crate) fn ffn_residual(
    x: &Tensor,
    ffn1: &Linear,
    ffn2: &Linear,
    p: f32,
    rng: Option<&mut ChaCha8Rng>,
) -> Result<Tensor> {
    two_layers(x, (ffn1, ffn2), true, p, rng)
}

/// `fc2(relu(fc1(x)))` on the last dimension of `x` (the head's MLP), one
/// op on the CPU whose hidden layer is recomputed in the backward.
pub(crate) fn mlp(x: &Tensor, fc1: &Linear, fc2: &Linear) -> Result<Tensor> {
    two_layers(x, (fc1, fc2), false, 0.0, None)
}

fn two_layers(
    x: &Tensor,
    (l1, l2): (&Linear, &Linear),
    residual: bool,
    p: f32,
    rng: Option<&mut ChaCha8Rng>,
) -> Result<Tensor> {
    let mut dims = x.dims().to_vec();
    let c = *dims.last().unwrap_or(&0);
    let (hid, inp) = l1.weight().dims2()?;
    let (out, hid2) = l2.weight().dims2()?;
    let m = x.elem_count() / c.max(1);
    let cpu = x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64);
    if hid2 != hid || inp != c || (residual && out != c) || m == 0 || hid == 0 || out == 0 {
        return Err(crate::error::Error::Mismatch(format!(
            "two layers of {:?} and {:?}{} on {dims:?}",
            l1.weight().dims(),
            l2.weight().dims(),
            if residual { " with a residual" } else { "" },
        )));
    }
    let masks = match rng {
        Some(rng) if p > 0.0 => {
            let m1 = Mask::draw(m * hid, p, rng);
            Some((m1, Mask::draw(m * out, p, rng)))
        }
        _ => None,
    };
    if !cpu {
        let pre = apply_linear(l1, x)?;
        let h = match &masks {
            Some((m1, _)) => m1.apply_composed(&pre, true)?,
            None => pre.relu()?,
        };
        let u = apply_linear(l2, &h)?;
        let u = match &masks {
            Some((_, m2)) => m2.apply_composed(&u, false)?,
            None => u,
        };
        return Ok(if residual { (x + u)? } else { u });
    }
    if let Some(last) = dims.last_mut() {
        *last = out;
    }
    let op = Ffn {
        m,
        c,
        hid,
        out,
        residual,
        masks,
        shape: Shape::from(dims),
    };
    // The input as it is (no reshape node for the backward to copy).
    Ok(x.contiguous()?.apply_op3(&packed(l1)?, &packed(l2)?, op)?)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use candle::{DType, Device, Tensor, Var};
    use candle_nn::Linear;
    use rand_chacha::ChaCha8Rng;
    use rand_chacha::rand_core::SeedableRng;

    use super::{ffn_residual, mlp};
    use crate::cpu::{max_abs_diff, max_rel_diff};
    use crate::dropout::tests::composed;

    /// Against candle's products, additions, ReLU and the masks as
    /// tensors from the same draws, in training and in evaluation, in
    /// values and in the gradients of the input and all four parameters.
    #[test]
    fn the_fused_ffn_equals_the_composed_block_in_values_and_gradients() {
        let dev = &Device::Cpu;
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-4)] {
            // 2 x 2100 rows: the block-by-block forward.
            for (m, c, hid, train) in [
                (9, 4, 16, true),
                (300, 8, 32, true),
                (5, 3, 7, false),
                (2100, 4, 8, true),
            ] {
                let rand = |d: &[usize]| {
                    let t = Tensor::rand(-1f64, 1.0, d, dev).unwrap();
                    Var::from_tensor(&t.to_dtype(dtype).unwrap()).unwrap()
                };
                let x = rand(&[2, m, c]);
                let (w1, b1, w2, b2) = (rand(&[hid, c]), rand(&[hid]), rand(&[c, hid]), rand(&[c]));
                let l1 = Linear::new(w1.as_tensor().clone(), Some(b1.as_tensor().clone()));
                let l2 = Linear::new(w2.as_tensor().clone(), Some(b2.as_tensor().clone()));
                let (mut ra, mut rb) = (ChaCha8Rng::seed_from_u64(5), ChaCha8Rng::seed_from_u64(5));
                let ours = ffn_residual(&x, &l1, &l2, 0.3, train.then_some(&mut ra)).unwrap();
                let pre = x
                    .broadcast_matmul(&w1.t().unwrap())
                    .unwrap()
                    .broadcast_add(&b1)
                    .unwrap();
                let h = if train {
                    composed(&pre, 0.3, true, &mut rb)
                } else {
                    pre.relu().unwrap()
                };
                let u = h
                    .broadcast_matmul(&w2.t().unwrap())
                    .unwrap()
                    .broadcast_add(&b2)
                    .unwrap();
                let u = if train {
                    composed(&u, 0.3, false, &mut rb)
                } else {
                    u
                };
                let theirs = (x.as_tensor() + u).unwrap();
                assert_eq!(ours.dims(), &[2, m, c]);
                assert!(max_abs_diff(&ours, &theirs) < tol, "{dtype:?} {m} {train}");
                let probe = Tensor::rand(-1f64, 1.0, (2, m, c), dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let grads = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap().backward();
                let (ga, gb) = (grads(&ours).unwrap(), grads(&theirs).unwrap());
                for (name, v) in [
                    ("x", &x),
                    ("w1", &w1),
                    ("b1", &b1),
                    ("w2", &w2),
                    ("b2", &b2),
                ] {
                    // Relative to the gradient's size: the parameters'
                    // gradients sum over all rows.
                    let d = max_rel_diff(gb.get(v).unwrap(), ga.get(v).unwrap(), 1.0);
                    assert!(d < tol, "gradient of {name}, {dtype:?} {m} {train}: {d}");
                }
            }
        }
    }

    /// The head's MLP (no residual, no dropout, another output width)
    /// against candle's ops.
    #[test]
    fn the_fused_mlp_equals_the_composed_one_in_values_and_gradients() {
        let dev = &Device::Cpu;
        // 3 x 2100 rows: block by block.
        for (m, c, hid, out) in [
            (7, 4, 16, 16),
            (50, 8, 12, 5),
            (1, 1, 1, 1),
            (2100, 4, 16, 5),
        ] {
            let rand =
                |d: &[usize]| Var::from_tensor(&Tensor::rand(-1f64, 1.0, d, dev).unwrap()).unwrap();
            let x = rand(&[3, m, c]);
            let (w1, b1, w2, b2) = (
                rand(&[hid, c]),
                rand(&[hid]),
                rand(&[out, hid]),
                rand(&[out]),
            );
            let l1 = Linear::new(w1.as_tensor().clone(), Some(b1.as_tensor().clone()));
            let l2 = Linear::new(w2.as_tensor().clone(), Some(b2.as_tensor().clone()));
            let ours = mlp(&x, &l1, &l2).unwrap();
            let h = x
                .broadcast_matmul(&w1.t().unwrap())
                .unwrap()
                .broadcast_add(&b1)
                .unwrap()
                .relu()
                .unwrap();
            let theirs = h
                .broadcast_matmul(&w2.t().unwrap())
                .unwrap()
                .broadcast_add(&b2)
                .unwrap();
            assert_eq!(ours.dims(), &[3, m, out]);
            assert!(max_abs_diff(&ours, &theirs) < 1e-12);
            let probe = Tensor::rand(-1f64, 1.0, (3, m, out), dev).unwrap();
            let grads = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap().backward();
            let (ga, gb) = (grads(&ours).unwrap(), grads(&theirs).unwrap());
            for v in [&x, &w1, &b1, &w2, &b2] {
                let d = max_abs_diff(gb.get(v).unwrap(), ga.get(v).unwrap());
                assert!(d < 1e-12, "{m} {c} {hid} {out}: {d}");
            }
        }
    }
}
