//! Sparse 3D convolution (Minkowski-style, as MinkLoc3D runs it): features
//! live on the occupied voxels only; a [`KernelMap`] lists, for each
//! offset of the kernel, the (input voxel, output voxel) pairs it joins;
//! [`sparse_conv`] is gather-GEMM-scatter over those pairs, a candle
//! custom op with its own backward (the features' and the weights'
//! gradients), checked against a dense convolution in
//! `tests/peers/sparse.rs`.
//!
//! Coordinates carry the item of the batch (`[item, x, y, z]`), so that no
//! kernel joins two items' voxels. Three maps cover MinkLoc3D:
//! [`KernelMap::submanifold`] (output voxels = input voxels, an odd cubic
//! kernel), [`SparseCoords::downsample`] (kernel 2, stride 2: each coarse
//! voxel from its up-to-8 children) and [`KernelMap::transposed`] (the
//! same pairs the other way: the stride-2 transposed convolution back onto
//! the fine voxels).

use std::collections::HashMap;
use std::sync::Arc;

use candle::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor};
use rayon::prelude::*;
use tdfa_stpdfa::kernel::{contiguous, float_slices};

use crate::error::{Error, Result};

/// Occupied voxels `[item, x, y, z]` (integer cells), each once, in the
/// order their features take.
#[derive(Debug, Clone, Default)]
pub struct SparseCoords {
    coords: Vec<[i32; 4]>,
    index: HashMap<[i32; 4], u32>,
}

impl SparseCoords {
    /// The voxels of `coords`, the first of any repeated one kept (a
    /// repeat is an error: the caller merges points into voxels first).
    pub fn new(coords: Vec<[i32; 4]>) -> Result<Self> {
        let mut index = HashMap::with_capacity(coords.len());
        for (i, c) in coords.iter().enumerate() {
            if index.insert(*c, i as u32).is_some() {
                return Err(Error::Mismatch(format!("voxel {c:?} given twice")));
            }
        }
        Ok(Self { coords, index })
    }

    /// The voxels, in feature order.
    pub fn coords(&self) -> &[[i32; 4]] {
        &self.coords
    }

    /// How many voxels.
    pub fn len(&self) -> usize {
        self.coords.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }

    /// Where voxel `c` is, appending it first if it is not there yet.
    pub fn insert(&mut self, c: [i32; 4]) -> usize {
        let next = self.coords.len() as u32;
        let at = *self.index.entry(c).or_insert(next);
        if at == next {
            self.coords.push(c);
        }
        at as usize
    }

    /// Where voxel `c` is, if occupied.
    pub fn find(&self, c: &[i32; 4]) -> Option<usize> {
        self.index.get(c).map(|&i| i as usize)
    }

    /// The coarse voxels (each coordinate halved, rounding down), in the
    /// order their first child comes, and the kernel-2 stride-2 map from
    /// these voxels to them: offset `dx + 2 dy + 4 dz` joins child
    /// `2 o + d` to parent `o`.
    pub fn downsample(&self) -> (Self, KernelMap) {
        let mut coarse = Self::default();
        let mut pairs = vec![Vec::new(); 8];
        for (i, c) in self.coords.iter().enumerate() {
            let p = [
                c[0],
                c[1].div_euclid(2),
                c[2].div_euclid(2),
                c[3].div_euclid(2),
            ];
            let o = coarse.insert(p) as u32;
            let k = (c[1] - 2 * p[1]) + 2 * (c[2] - 2 * p[2]) + 4 * (c[3] - 2 * p[3]);
            pairs[k as usize].push((i as u32, o));
        }
        let map = KernelMap::from_pairs(pairs, self.len(), coarse.len());
        (coarse, map)
    }
}

/// For each kernel offset, the (input, output) voxel pairs it joins; and
/// the same pairs by output and by input, for the forward and the
/// features' gradient.
#[derive(Debug, Clone)]
pub struct KernelMap {
    /// `pairs[k]`: (input, output) of offset k.
    pairs: Vec<Vec<(u32, u32)>>,
    /// CSR by output: `(k, input)` of output o at `by_out[out_start[o]..out_start[o + 1]]`.
    out_start: Vec<usize>,
    by_out: Vec<(u32, u32)>,
    /// CSR by input: `(k, output)`.
    in_start: Vec<usize>,
    by_in: Vec<(u32, u32)>,
    inputs: usize,
    outputs: usize,
}

impl KernelMap {
    fn from_pairs(pairs: Vec<Vec<(u32, u32)>>, inputs: usize, outputs: usize) -> Self {
        let csr = |n: usize, key: fn(&(u32, u32)) -> (u32, u32)| {
            let mut count = vec![0usize; n + 1];
            for p in pairs.iter().flatten() {
                count[key(p).0 as usize + 1] += 1;
            }
            for i in 0..n {
                count[i + 1] += count[i];
            }
            let mut fill = count.clone();
            let mut entries = vec![(0u32, 0u32); count[n]];
            for (k, list) in pairs.iter().enumerate() {
                for p in list {
                    let (row, other) = key(p);
                    entries[fill[row as usize]] = (k as u32, other);
                    fill[row as usize] += 1;
                }
            }
            (count, entries)
        };
        let (out_start, by_out) = csr(outputs, |&(i, o)| (o, i));
        let (in_start, by_in) = csr(inputs, |&(i, o)| (i, o));
        Self {
            pairs,
            out_start,
            by_out,
            in_start,
            by_in,
            inputs,
            outputs,
        }
    }

    /// The submanifold map of an odd cubic `kernel` on `coords`: every
    /// voxel is an output, and offset `k` (x fastest, then y, then z, each
    /// from `-kernel / 2`) joins input `c + d_k` to output `c`.
    pub fn submanifold(coords: &SparseCoords, kernel: usize) -> Result<Self> {
        if kernel.is_multiple_of(2) || kernel > 7 {
            return Err(Error::Mismatch(format!(
                "a submanifold kernel of {kernel}: odd, at most 7"
            )));
        }
        let r = (kernel / 2) as i32;
        let mut pairs = Vec::with_capacity(kernel.pow(3));
        for dz in -r..=r {
            for dy in -r..=r {
                for dx in -r..=r {
                    let list: Vec<(u32, u32)> = coords
                        .coords
                        .iter()
                        .enumerate()
                        .filter_map(|(o, c)| {
                            coords
                                .find(&[c[0], c[1] + dx, c[2] + dy, c[3] + dz])
                                .map(|i| (i as u32, o as u32))
                        })
                        .collect();
                    pairs.push(list);
                }
            }
        }
        Ok(Self::from_pairs(pairs, coords.len(), coords.len()))
    }

    /// The same pairs with inputs and outputs exchanged: a downsample's map
    /// transposed is the stride-2 transposed convolution back onto the
    /// fine voxels.
    pub fn transposed(&self) -> Self {
        let pairs = self
            .pairs
            .iter()
            .map(|l| l.iter().map(|&(i, o)| (o, i)).collect())
            .collect();
        Self::from_pairs(pairs, self.outputs, self.inputs)
    }

    /// Kernel offsets (the weights' first dimension).
    pub fn volume(&self) -> usize {
        self.pairs.len()
    }

    /// Input voxels.
    pub fn inputs(&self) -> usize {
        self.inputs
    }

    /// Output voxels.
    pub fn outputs(&self) -> usize {
        self.outputs
    }

    /// Pairs of offset `k`: (input, output).
    pub fn pairs(&self, k: usize) -> &[(u32, u32)] {
        &self.pairs[k]
    }
}

struct SparseConv {
    map: Arc<KernelMap>,
    cin: usize,
    cout: usize,
}

const OP: &str = "sparse-conv";

/// `acc += a * row`, the inner loop of every product here.
fn axpy(acc: &mut [f32], a: f32, row: &[f32]) {
    for (s, &w) in acc.iter_mut().zip(row) {
        *s += a * w;
    }
}

impl SparseConv {
    /// Output row o: the sum over its pairs of `f[i] W[k]`.
    fn forward(&self, f: &[f32], w: &[f32]) -> Vec<f32> {
        let (cin, cout, m) = (self.cin, self.cout, &*self.map);
        let mut out = vec![0f32; m.outputs * cout];
        out.par_chunks_mut(cout).enumerate().for_each(|(o, acc)| {
            for &(k, i) in &m.by_out[m.out_start[o]..m.out_start[o + 1]] {
                let x = &f[i as usize * cin..(i as usize + 1) * cin];
                let wk = &w[k as usize * cin * cout..(k as usize + 1) * cin * cout];
                for (ci, &a) in x.iter().enumerate() {
                    axpy(acc, a, &wk[ci * cout..(ci + 1) * cout]);
                }
            }
        });
        out
    }

    /// The features' gradient: input row i, the sum over its pairs of
    /// `g[o] W[k]^T`.
    fn grad_features(&self, g: &[f32], w: &[f32]) -> Vec<f32> {
        let (cin, cout, m) = (self.cin, self.cout, &*self.map);
        let mut gf = vec![0f32; m.inputs * cin];
        gf.par_chunks_mut(cin).enumerate().for_each(|(i, acc)| {
            for &(k, o) in &m.by_in[m.in_start[i]..m.in_start[i + 1]] {
                let go = &g[o as usize * cout..(o as usize + 1) * cout];
                let wk = &w[k as usize * cin * cout..(k as usize + 1) * cin * cout];
                for (ci, a) in acc.iter_mut().enumerate() {
                    let row = &wk[ci * cout..(ci + 1) * cout];
                    *a += row.iter().zip(go).map(|(x, y)| x * y).sum::<f32>();
                }
            }
        });
        gf
    }

    /// The weights' gradient: offset k, the sum over its pairs of
    /// `f[i]^T g[o]`.
    fn grad_weights(&self, f: &[f32], g: &[f32]) -> Vec<f32> {
        let (cin, cout, m) = (self.cin, self.cout, &*self.map);
        let mut gw = vec![0f32; m.volume() * cin * cout];
        gw.par_chunks_mut(cin * cout)
            .zip(m.pairs.par_iter())
            .for_each(|(acc, pairs)| {
                for &(i, o) in pairs {
                    let x = &f[i as usize * cin..(i as usize + 1) * cin];
                    let go = &g[o as usize * cout..(o as usize + 1) * cout];
                    for (ci, &a) in x.iter().enumerate() {
                        axpy(&mut acc[ci * cout..(ci + 1) * cout], a, go);
                    }
                }
            });
        gw
    }
}

impl CustomOp2 for SparseConv {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let out = self.forward(contiguous(s1, l1, OP)?, contiguous(s2, l2, OP)?);
        Ok((
            CpuStorage::F32(out),
            Shape::from((self.map.outputs, self.cout)),
        ))
    }

    fn bwd(
        &self,
        features: &Tensor,
        weight: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        // The inputs read in place (they were made contiguous before the
        // op); the gradient made so if it is not.
        let grad = grad.contiguous()?;
        let guards = [features, weight, &grad].map(|t| t.storage_and_layout());
        let slices = float_slices::<f32, _>(&guards, OP)?;
        let [f, w, g] = slices.as_slice() else {
            return Err(candle::Error::Msg(format!(
                "{OP}: three tensors, not three slices"
            )));
        };
        let (gf, gw) = (self.grad_features(g, w), self.grad_weights(f, g));
        let device = features.device();
        let gf = Tensor::from_vec(gf, features.shape(), device)?;
        let gw = Tensor::from_vec(gw, weight.shape(), device)?;
        Ok((Some(gf), Some(gw)))
    }
}

/// The sparse convolution of `features` `[inputs, C_in]` (f32, CPU) by
/// `weight` `[volume, C_in, C_out]` over `map`: `[outputs, C_out]`, each
/// output row the sum over its pairs of `features[i] weight[k]`. No bias
/// (the caller adds one).
pub fn sparse_conv(features: &Tensor, weight: &Tensor, map: &Arc<KernelMap>) -> Result<Tensor> {
    let (n, cin) = features.dims2()?;
    let (vol, wcin, cout) = weight.dims3()?;
    if n != map.inputs || vol != map.volume() || wcin != cin {
        return Err(Error::Mismatch(format!(
            "sparse conv of features {:?} by weights {:?} over a map of {} inputs and {} offsets",
            features.dims(),
            weight.dims(),
            map.inputs,
            map.volume()
        )));
    }
    if !features.device().is_cpu() || features.dtype() != DType::F32 || weight.dtype() != DType::F32
    {
        return Err(Error::Mismatch(format!(
            "the sparse convolution runs on the CPU in f32, not {:?} {:?}",
            features.device(),
            features.dtype()
        )));
    }
    let op = SparseConv {
        map: Arc::clone(map),
        cin,
        cout,
    };
    Ok(features
        .contiguous()?
        .apply_op2(&weight.contiguous()?, op)?)
}
