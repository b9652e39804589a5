//! The aggregator's live heap through one training step at a preset's
//! training shapes (a tuple of 5 windows of K = 3 maps, as `tdfa bench`'s
//! training case), counted by the allocator: what the autograd graph holds
//! after the pyramid and after the DFA layers and the head, what is left
//! after the backward (the gradients), and the peak during the backward,
//! all above the weights and the input maps.
//! `tdfa bench` reports the process's resident peak; this attributes it.
//!
//! ```sh
//! cargo run --release -p tdfa-stpdfa --example training_memory -- paper
//! ```

// A `GlobalAlloc` is unsafe by definition; this one only forwards to the
// system allocator and keeps a count.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, bail};
use candle::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use tdfa_stpdfa::{Stpdfa, StpdfaConfig};

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

fn add(n: usize) {
    let now = LIVE.fetch_add(n, Ordering::Relaxed) + n;
    PEAK.fetch_max(now, Ordering::Relaxed);
}

// SAFETY: every call is forwarded unchanged to `System`.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        add(layout.size());
        // SAFETY: the caller upholds `alloc`'s contract, passed on as is.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        add(new_size);
        // SAFETY: as for `alloc`; `ptr` came from this allocator.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

fn gb(bytes: usize) -> f64 {
    bytes as f64 / 1e9
}

fn live() -> usize {
    LIVE.load(Ordering::Relaxed)
}

fn main() -> anyhow::Result<()> {
    let preset = std::env::args().nth(1).unwrap_or_else(|| "paper".into());
    let cfg = StpdfaConfig::preset(&preset).context("presets: tiny, paper")?;
    // The BEV grids of the presets (tdfa's configs).
    let (h, w) = match preset.as_str() {
        "paper" => (216, 248),
        "tiny" => (108, 124),
        other => bail!("no grid for preset `{other}`"),
    };
    let (windows, k) = (5, 3);
    let dev = &Device::Cpu;
    let vars = VarMap::new();
    let net = Stpdfa::new(cfg.clone(), VarBuilder::from_varmap(&vars, DType::F32, dev))?;
    // The maps as variables, as the BEV encoder's outputs are tracked.
    let frames: Vec<Tensor> = (0..k)
        .map(|_| {
            let t = Tensor::rand(0f32, 1.0, (windows, cfg.channels, h, w), dev)?;
            Ok(Var::from_tensor(&t)?.as_tensor().clone())
        })
        .collect::<anyhow::Result<_>>()?;
    let base = live();
    println!(
        "{preset}: {windows} windows of {k} maps [{windows}, {}, {h}, {w}]; weights and maps {:.3} GB",
        cfg.channels,
        gb(base)
    );
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let batch = Tensor::cat(&frames, 0)?;
    let levels = net.levels(&batch, true)?;
    println!(
        "graph after the pyramid:           {:.3} GB",
        gb(live() - base)
    );
    let d = net.forward_levels(&levels, k, Some(&mut rng))?;
    drop((levels, batch));
    let loss = d.sqr()?.sum_all()?;
    let graph = live() - base;
    println!("graph after the DFA layers, head:  {:.3} GB", gb(graph));
    PEAK.store(live(), Ordering::Relaxed);
    let grads = loss.backward()?;
    let peak = PEAK.load(Ordering::Relaxed) - base;
    println!(
        "gradients after the backward:      {:.3} GB",
        gb(live() - base - graph)
    );
    println!("peak during the backward:          {:.3} GB", gb(peak));
    drop((grads, loss, d));
    println!(
        "left after dropping the graph:     {:.3} GB",
        gb(live().saturating_sub(base))
    );
    Ok(())
}
