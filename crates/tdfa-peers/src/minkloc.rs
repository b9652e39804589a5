//! MinkLoc3D (Komorowski, WACV 2021), on a 4D radar as TDFANet's Table I
//! runs it: a single-scan method, so a window's descriptor is its newest
//! scan's (the older scans go unused, as they do for the paper's
//! MinkLoc3D row). The scan's static points (DPR by the caller) are
//! quantised into voxels; MinkLoc3D's feature pyramid runs on them with
//! [`crate::sparse`]'s convolution: a first convolution of
//! `conv0_kernel`, then per level a kernel-2 stride-2 convolution and a
//! residual block of two 3x3x3 submanifold convolutions; one top-down pass
//! (a 1x1 lateral on the last two levels, a stride-2 transposed
//! convolution between them) gives `descriptor_dim` features on the
//! second-last level's voxels, and GeM with a learnable exponent pools
//! them.
//!
//! Adapted, and said so in the config: the voxels are metric (0.5 m over
//! TDFANet's BEV range, where MinkLoc3D quantised normalised LiDAR
//! clouds), each voxel's feature is occupancy and its strongest
//! normalised RCS (MinkLoc3D's is occupancy alone), there is no BatchNorm
//! (the batch of one place's voxels is small and uneven), and the
//! descriptor is L2-normalised, as every row of the table is searched.

use std::sync::Arc;

use candle::{Device, Tensor};
use candle_nn::{Init, Linear, Module, VarBuilder};
use serde::{Deserialize, Serialize};
use tdfa_radar::RadarScan;

use crate::autoplace::{RasterReport, l2_normalise};
use crate::error::{Error, Result, check_interval, check_positive};
use crate::sparse::{KernelMap, SparseCoords, sparse_conv};

/// Features of a voxel: occupancy, then the strongest normalised RCS.
pub const VOXEL_FEATURES: usize = 2;

/// [`MinkLoc3d::voxelise`]'s voxels `[item, x, y, z]`, their features
/// (row-major, [`VOXEL_FEATURES`] a voxel) and each scan's report.
pub type Voxelised = (SparseCoords, Vec<f32>, Vec<RasterReport>);

/// MinkLoc3D's sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MinkLoc3dConfig {
    /// `[min, max)` forward range of the voxels (m, radar frame).
    pub x_range_m: [f32; 2],
    /// `[min, max)` lateral range (m).
    pub y_range_m: [f32; 2],
    /// `[min, max)` height range (m).
    pub z_range_m: [f32; 2],
    /// The voxel's edge (m).
    pub voxel_m: f32,
    /// RCS (dBsm) mapped to 0 and 1 in the RCS feature, clamped outside.
    pub rcs_range_dbsm: [f32; 2],
    /// The first convolution's cubic kernel (odd; MinkLoc3D: 5).
    pub conv0_kernel: usize,
    /// Channels of each pyramid level after the first convolution's
    /// (`planes[0]` also the first's; MinkLoc3D: 32, 64, 64).
    pub planes: Vec<usize>,
    /// The top-down features and the descriptor size (MinkLoc3D: 256).
    pub descriptor_dim: usize,
    /// GeM's initial exponent (learned).
    pub gem_p: f64,
}

impl MinkLoc3dConfig {
    /// MinkLoc3D's widths on radar voxels.
    pub fn paper() -> Self {
        Self {
            x_range_m: [0.0, 72.0],
            y_range_m: [-40.0, 40.0],
            z_range_m: [-3.0, 10.0],
            voxel_m: 0.5,
            rcs_range_dbsm: [-20.0, 40.0],
            conv0_kernel: 5,
            planes: vec![32, 64, 64],
            descriptor_dim: 256,
            gem_p: 3.0,
        }
    }

    /// Half the widths and a 3x3x3 first kernel, for the CPU budget of
    /// TDFANet's `tiny`.
    pub fn tiny() -> Self {
        Self {
            conv0_kernel: 3,
            planes: vec![16, 32, 32],
            ..Self::paper()
        }
    }

    /// A preset by name (`paper`, `tiny`).
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(Self::paper()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<()> {
        let bad = |key, reason: String| Err(Error::InvalidConfig { key, reason });
        for (key, r) in [
            ("x_range_m", self.x_range_m),
            ("y_range_m", self.y_range_m),
            ("z_range_m", self.z_range_m),
            ("rcs_range_dbsm", self.rcs_range_dbsm),
        ] {
            check_interval(key, r)?;
        }
        check_positive("voxel_m", self.voxel_m, "size")?;
        let extent = [self.x_range_m, self.y_range_m, self.z_range_m]
            .iter()
            .map(|r| (r[1] - r[0]) / self.voxel_m)
            .fold(0f32, f32::max);
        if extent > 1e6 {
            return bad("voxel_m", format!("{extent} voxels along an axis"));
        }
        if self.conv0_kernel.is_multiple_of(2) || self.conv0_kernel > 7 {
            return bad(
                "conv0_kernel",
                format!("{}: odd, at most 7", self.conv0_kernel),
            );
        }
        if self.planes.len() < 2 {
            return bad(
                "planes",
                "at least two levels (the top-down pass joins the last two)".into(),
            );
        }
        if self.planes.contains(&0) || self.descriptor_dim == 0 {
            return bad("planes", "every width must be above zero".into());
        }
        check_positive("gem_p", self.gem_p, "exponent")
    }
}

/// A weighted sparse convolution: weights `[volume, C_in, C_out]` and a
/// bias.
#[derive(Debug, Clone)]
struct SparseLayer {
    weight: Tensor,
    bias: Tensor,
}

impl SparseLayer {
    fn new(volume: usize, cin: usize, cout: usize, vb: VarBuilder<'_>) -> Result<Self> {
        // He initialisation over the kernel's full fan-in.
        let stdev = (2.0 / (volume * cin) as f64).sqrt();
        Ok(Self {
            weight: vb.get_with_hints(
                (volume, cin, cout),
                "weight",
                Init::Randn { mean: 0.0, stdev },
            )?,
            bias: vb.get_with_hints(cout, "bias", Init::Const(0.0))?,
        })
    }

    fn forward(&self, x: &Tensor, map: &Arc<KernelMap>) -> Result<Tensor> {
        Ok(sparse_conv(x, &self.weight, map)?.broadcast_add(&self.bias)?)
    }
}

/// A residual block: two 3x3x3 submanifold convolutions, a 1x1 shortcut
/// where the width changes.
#[derive(Debug, Clone)]
struct Block {
    conv1: SparseLayer,
    conv2: SparseLayer,
    shortcut: Option<Linear>,
}

impl Block {
    fn new(cin: usize, cout: usize, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self {
            conv1: SparseLayer::new(27, cin, cout, vb.pp("conv1"))?,
            conv2: SparseLayer::new(27, cout, cout, vb.pp("conv2"))?,
            shortcut: if cin == cout {
                None
            } else {
                Some(candle_nn::linear(cin, cout, vb.pp("shortcut"))?)
            },
        })
    }

    fn forward(&self, x: &Tensor, map: &Arc<KernelMap>) -> Result<Tensor> {
        let y = self.conv1.forward(x, map)?.relu()?;
        let y = self.conv2.forward(&y, map)?;
        let skip = match &self.shortcut {
            Some(s) => s.forward(x)?,
            None => x.clone(),
        };
        Ok((y + skip)?.relu()?)
    }
}

/// The voxels of a batch of scans and their maps, level by level.
struct Voxels {
    /// Per level: the voxels.
    levels: Vec<SparseCoords>,
    /// `down[l]`: level l to l + 1.
    down: Vec<Arc<KernelMap>>,
    /// `sub[l]`: level l's 3x3x3 submanifold map (level 0: conv0's).
    sub: Vec<Arc<KernelMap>>,
    /// Level 0's first-convolution map.
    conv0: Arc<KernelMap>,
    /// The input features `[n_0, 2]`.
    features: Tensor,
}

/// MinkLoc3D. Variables `conv0.*`, `down.{l}.*`, `block.{l}.conv{1,2}.*`
/// (and `.shortcut.*`), `lateral.{0,1}.*`, `up.*`, `gem_p`.
#[derive(Debug, Clone)]
pub struct MinkLoc3d {
    cfg: MinkLoc3dConfig,
    conv0: SparseLayer,
    down: Vec<SparseLayer>,
    blocks: Vec<Block>,
    lateral: [Linear; 2],
    up: SparseLayer,
    p: Tensor,
    device: Device,
}

impl MinkLoc3d {
    /// The model from `cfg`, its variables from `vb`.
    pub fn new(cfg: MinkLoc3dConfig, vb: VarBuilder<'_>) -> Result<Self> {
        cfg.validate()?;
        let p0 = cfg.planes[0];
        let conv0 = SparseLayer::new(cfg.conv0_kernel.pow(3), VOXEL_FEATURES, p0, vb.pp("conv0"))?;
        let mut down = Vec::new();
        let mut blocks = Vec::new();
        let mut c = p0;
        for (l, &p) in cfg.planes.iter().enumerate() {
            down.push(SparseLayer::new(8, c, c, vb.pp(format!("down.{l}")))?);
            blocks.push(Block::new(c, p, vb.pp(format!("block.{l}")))?);
            c = p;
        }
        let n = cfg.planes.len();
        let d = cfg.descriptor_dim;
        let lateral = [
            candle_nn::linear(cfg.planes[n - 1], d, vb.pp("lateral.0"))?,
            candle_nn::linear(cfg.planes[n - 2], d, vb.pp("lateral.1"))?,
        ];
        let up = SparseLayer::new(8, d, d, vb.pp("up"))?;
        let p = vb.get_with_hints(1, "gem_p", Init::Const(cfg.gem_p))?;
        Ok(Self {
            device: vb.device().clone(),
            cfg,
            conv0,
            down,
            blocks,
            lateral,
            up,
            p,
        })
    }

    /// Its configuration.
    pub fn config(&self) -> &MinkLoc3dConfig {
        &self.cfg
    }

    /// The voxels `[item, x, y, z]` of each scan and their features
    /// (occupancy 1, the strongest normalised RCS), with where each scan's
    /// points went. A scan with no voxel gets one empty voxel (zero
    /// features) at its origin, so that every item has a descriptor; its
    /// report says `kept: 0`.
    pub fn voxelise(&self, scans: &[&RadarScan]) -> Voxelised {
        let cfg = &self.cfg;
        let [lo, hi] = cfg.rcs_range_dbsm;
        let mut coords = SparseCoords::default();
        let mut features: Vec<f32> = Vec::new();
        let mut reports = Vec::with_capacity(scans.len());
        for (item, scan) in scans.iter().enumerate() {
            let first = coords.len();
            let mut report = RasterReport {
                points: scan.len(),
                ..Default::default()
            };
            let points = scan.x().iter().zip(scan.y()).zip(scan.z()).zip(scan.rcs());
            for (((&x, &y), &z), &r) in points {
                if !(x.is_finite() && y.is_finite() && z.is_finite() && r.is_finite()) {
                    report.non_finite += 1;
                    continue;
                }
                let inside = |v: f32, range: [f32; 2]| (range[0]..range[1]).contains(&v);
                if !(inside(x, cfg.x_range_m)
                    && inside(y, cfg.y_range_m)
                    && inside(z, cfg.z_range_m))
                {
                    report.outside += 1;
                    continue;
                }
                let cell = |v: f32, range: [f32; 2]| ((v - range[0]) / cfg.voxel_m).floor() as i32;
                let c = [
                    item as i32,
                    cell(x, cfg.x_range_m),
                    cell(y, cfg.y_range_m),
                    cell(z, cfg.z_range_m),
                ];
                let rcs = (r.clamp(lo, hi) - lo) / (hi - lo);
                let at = coords.insert(c);
                if at == features.len() / VOXEL_FEATURES {
                    features.extend([1.0, 0.0]);
                }
                features[2 * at + 1] = features[2 * at + 1].max(rcs);
                report.kept += 1;
            }
            if coords.len() == first {
                coords.insert([item as i32, 0, 0, 0]);
                features.extend([0.0, 0.0]);
            }
            reports.push(report);
        }
        (coords, features, reports)
    }

    fn voxels(&self, scans: &[&RadarScan]) -> Result<(Voxels, Vec<RasterReport>)> {
        let (level0, features, reports) = self.voxelise(scans);
        let n = level0.len();
        let conv0 = Arc::new(KernelMap::submanifold(&level0, self.cfg.conv0_kernel)?);
        let mut levels = vec![level0];
        let mut down = Vec::new();
        let mut sub = Vec::new();
        for _ in &self.cfg.planes {
            let (coarse, map) = levels[levels.len() - 1].downsample();
            sub.push(Arc::new(KernelMap::submanifold(&coarse, 3)?));
            down.push(Arc::new(map));
            levels.push(coarse);
        }
        let features = Tensor::from_vec(features, (n, VOXEL_FEATURES), &self.device)?;
        Ok((
            Voxels {
                levels,
                down,
                sub,
                conv0,
                features,
            },
            reports,
        ))
    }

    /// The descriptors `[N, descriptor_dim]` of N scans (each its own
    /// place), with where each scan's points went.
    pub fn describe_scans(&self, scans: &[&RadarScan]) -> Result<(Tensor, Vec<RasterReport>)> {
        if scans.is_empty() {
            return Err(Error::Mismatch("no scan to describe".into()));
        }
        let (v, reports) = self.voxels(scans)?;
        let mut x = self.conv0.forward(&v.features, &v.conv0)?.relu()?;
        let mut outs = Vec::with_capacity(self.blocks.len());
        for l in 0..self.blocks.len() {
            x = self.down[l].forward(&x, &v.down[l])?.relu()?;
            x = self.blocks[l].forward(&x, &v.sub[l])?;
            outs.push(x.clone());
        }
        let n = outs.len();
        // Top-down: the last level's lateral, transposed onto the level
        // before (whose voxels are the coarse map's outputs' inputs).
        let top = self.lateral[0].forward(&outs[n - 1])?;
        let up_map = Arc::new(v.down[n - 1].transposed());
        let fused = (self.up.forward(&top, &up_map)? + self.lateral[1].forward(&outs[n - 2])?)?;
        // GeM per item over the fused level's voxels (level n - 1 of the
        // coordinates: level 0 is the input).
        let coords = v.levels[n - 1].coords();
        let mut pooled = Vec::with_capacity(scans.len());
        let mut start = 0;
        for item in 0..scans.len() as i32 {
            let len = coords[start..].iter().take_while(|c| c[0] == item).count();
            if len == 0 {
                return Err(Error::Mismatch(format!("item {item} lost its voxels")));
            }
            let tokens = fused.narrow(0, start, len)?.unsqueeze(0)?;
            pooled.push(tdfa_stpdfa::gem(&tokens, &self.p, 1e-6, false)?);
            start += len;
        }
        let pooled = Tensor::cat(&pooled, 0)?;
        Ok((l2_normalise(&pooled)?, reports))
    }
}
