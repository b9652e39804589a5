//! `tdfa bench`: the performance issue's table. For `tiny` and `paper`
//! (and Table I's AutoPlace* at both sizes, `autoplace-tiny` and
//! `autoplace-paper`): descriptor inference per window, streaming
//! throughput through the `PlaceRecognizer`, and one training step on a
//! tuple of query + 1 positive + 2 negatives + 1 other, each in a process
//! of its own so that its peak resident memory is its own.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use tdfa::candle::{DType, Device};
use tdfa::candle_nn::VarMap;
use tdfa::data::{Sequence, TupleConfig};
use tdfa::{
    FrontEnd, ModelConfig, PlaceRecognizer, RecognizerConfig, TdfaNet, TrainConfig, Trainer,
    seeded_var_builder,
};

/// The cases, in table order: (preset, what).
const CASES: [(&str, &str); 26] = [
    ("tiny", "inference"),
    ("tiny", "streaming"),
    ("tiny", "streaming-cached"),
    ("tiny", "training"),
    ("paper", "inference"),
    ("paper", "streaming"),
    ("paper", "streaming-cached"),
    ("paper", "training"),
    ("minkloc3d-tiny", "inference"),
    ("minkloc3d-tiny", "streaming"),
    ("minkloc3d-tiny", "training"),
    ("minkloc3d-paper", "inference"),
    ("minkloc3d-paper", "streaming"),
    ("minkloc3d-paper", "training"),
    ("autoplace-tiny", "inference"),
    ("autoplace-tiny", "streaming"),
    ("autoplace-tiny", "training"),
    ("autoplace-paper", "inference"),
    ("autoplace-paper", "streaming"),
    ("autoplace-paper", "training"),
    ("seqot-tiny", "inference"),
    ("seqot-tiny", "streaming"),
    ("seqot-tiny", "training"),
    ("seqot-paper", "inference"),
    ("seqot-paper", "streaming"),
    ("seqot-paper", "training"),
];

/// A bench preset's model: `tiny`, `paper`, or a peer of Table I after
/// either's front end at its own size (`autoplace-tiny`, `seqot-paper`,
/// `minkloc3d-tiny`, ...).
fn bench_model(preset: &str) -> Option<ModelConfig> {
    match preset.split_once('-') {
        Some((peer, size)) => {
            Some(ModelConfig::preset(size)?.with_peer(tdfa::peers::PeerConfig::preset(peer, size)?))
        }
        None => ModelConfig::preset(preset),
    }
}

/// Peak resident memory of this process (`VmHWM`), bytes.
fn peak_rss() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// The upper middle of `v` (NaN when empty).
pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// The `demo` world's first two traversals of town 1 (about 400 scans
/// each, the sizes the PyTorch figures used).
fn world() -> Result<Vec<Sequence>> {
    let mut cfg = tdfa::sim::SimConfig::preset("demo").context("the demo preset")?;
    cfg.scenarios.truncate(1);
    cfg.scenarios[0].traversals.truncate(2);
    Ok(tdfa::simulate_sequences(&cfg)?)
}

/// A freshly initialised model as inference holds one (as a checkpoint
/// loads: its tensors are not variables, so no gradient graph is built).
pub(crate) fn frozen_net(model: ModelConfig) -> Result<TdfaNet> {
    let vars = VarMap::new();
    TdfaNet::new(
        model.clone(),
        seeded_var_builder(&vars, 0, DType::F32, &Device::Cpu),
    )?;
    Ok(TdfaNet::frozen(model, &vars)?)
}

/// The model's trainable parameters (BatchNorm's running statistics left
/// out), counted from a fresh variable map.
fn parameters(model: &ModelConfig) -> Result<usize> {
    let vars = VarMap::new();
    TdfaNet::new(
        model.clone(),
        seeded_var_builder(&vars, 0, DType::F32, &Device::Cpu),
    )?;
    let data = vars
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("the variable map's lock is poisoned"))?;
    Ok(data
        .iter()
        .filter(|(k, _)| !tdfa::bev::is_buffer(k))
        .map(|(_, v)| v.elem_count())
        .sum())
}

/// Runs one case in this process and prints its JSON line.
pub(crate) fn case(preset: &str, what: &str, runs: usize) -> Result<()> {
    let model = bench_model(preset).with_context(|| {
        format!(
            "no preset `{preset}` (tiny, paper, or {}, each -tiny or -paper)",
            tdfa::peers::PEERS.join(", ")
        )
    })?;
    let seqs = world()?;
    let runs = runs.max(1);
    let params = parameters(&model)?;
    let (median_ms, unit) = match what {
        "inference" => {
            let net = frozen_net(model)?;
            let fronts: Vec<FrontEnd> = tdfa::front_ends(&net, &seqs[0], 0, 0);
            let k = net.config().frames;
            let mut times = Vec::new();
            // One warm-up, then `runs` windows along the route.
            for r in 0..=runs {
                let end = (k + r * 7) % fronts.len().max(k);
                let w = &fronts[end.max(k) - k..end.max(k)];
                let t = Instant::now();
                let d = net.describe(&[w], None)?;
                std::hint::black_box(d.flatten_all()?.to_vec1::<f32>()?);
                if r > 0 {
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
            (median(times), "ms per descriptor")
        }
        "streaming" | "streaming-cached" => {
            let net = frozen_net(model)?;
            let rc = RecognizerConfig {
                cached_pyramid: what == "streaming-cached",
                ..Default::default()
            };
            let mut rec = PlaceRecognizer::new(net, rc, tdfa::radar::scan_rng(0, 0))?;
            let scans = &seqs[0].scans;
            let n = (runs * 3).clamp(6, scans.len());
            // The first K - 1 scans fill the history; time the rest.
            let k = bench_model(preset).map_or(3, |m| m.frames);
            for s in &scans[..k - 1] {
                rec.push(s, None)?;
            }
            let t = Instant::now();
            for s in &scans[k - 1..n] {
                rec.push(s, None)?;
            }
            let per = t.elapsed().as_secs_f64() * 1e3 / (n - (k - 1)) as f64;
            (per, "ms per scan (1000 / this = scans per second)")
        }
        "training" => {
            let cfg = TrainConfig {
                steps_per_epoch: 1000,
                tuple: TupleConfig {
                    positives: 1,
                    negatives: 2,
                    ..TupleConfig::default()
                },
                ..Default::default()
            };
            let mut trainer = Trainer::new(model, cfg, &seqs, &[0, 1])?;
            let mut times = Vec::new();
            for r in 0..=runs {
                let t = Instant::now();
                trainer.step()?;
                if r > 0 {
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
            (median(times), "ms per step (5 windows)")
        }
        other => bail!("unknown case `{other}` (inference, streaming, streaming-cached, training)"),
    };
    let line = serde_json::json!({
        "preset": preset, "case": what, "median_ms": median_ms, "unit": unit,
        "runs": runs, "peak_rss_bytes": peak_rss(), "parameters": params,
        "threads": rayon::current_num_threads(),
    });
    crate::emit(line)
}

/// Runs every case in a child process, prints the table and writes the
/// JSON lines to `out`.
pub(crate) fn all(presets: &[String], runs: usize, out: &Path) -> Result<()> {
    let exe = std::env::current_exe().context("finding the tdfa binary")?;
    let mut rows: Vec<serde_json::Value> = Vec::new();
    for (preset, what) in CASES {
        if !presets.is_empty() && !presets.iter().any(|p| p == preset) {
            continue;
        }
        eprintln!("bench: {preset} {what} ...");
        let o = std::process::Command::new(&exe)
            .args(["bench", "--case", what, "--preset", preset, "--runs"])
            .arg(runs.to_string())
            .output()
            .with_context(|| format!("running {}", exe.display()))?;
        if !o.status.success() {
            bail!(
                "bench case {preset} {what} failed: {}",
                String::from_utf8_lossy(&o.stderr).trim()
            );
        }
        let line: serde_json::Value = serde_json::from_slice(&o.stdout)
            .with_context(|| format!("the output of case {preset} {what}"))?;
        rows.push(line);
    }
    crate::emit(format_args!(
        "| preset | case | median | peak RSS | parameters |\n|---|---|---|---|---|"
    ))?;
    for r in &rows {
        let rss = r["peak_rss_bytes"]
            .as_f64()
            .map_or("-".to_string(), |b| format!("{:.2} GB", b / 1e9));
        crate::emit(format_args!(
            "| {} | {} | {:.1} {} | {rss} | {} |",
            r["preset"].as_str().unwrap_or("?"),
            r["case"].as_str().unwrap_or("?"),
            r["median_ms"].as_f64().unwrap_or(f64::NAN),
            r["unit"].as_str().unwrap_or(""),
            r["parameters"].as_u64().unwrap_or(0),
        ))?;
    }
    let text: String = rows.iter().map(|r| format!("{r}\n")).collect();
    tdfa::data::fsutil::write_atomic(out, text.as_bytes())
        .with_context(|| format!("writing {}", out.display()))?;
    crate::emit(format_args!("JSON lines: {}", out.display()))?;
    Ok(())
}

/// What `tdfa bench` takes.
#[derive(clap::Args)]
pub(crate) struct BenchArgs {
    /// Only these presets (repeat it; default: all of tiny, paper and each
    /// peer at both sizes: minkloc3d-tiny, ..., seqot-paper).
    #[arg(long)]
    pub(crate) preset: Vec<String>,
    /// Timed runs per case (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub(crate) runs: usize,
    /// Where the JSON lines go.
    #[arg(long, default_value = "target/bench.jsonl")]
    pub(crate) out: PathBuf,
    /// Run one case here (inference, streaming, training); used by the
    /// parent run.
    #[arg(long, hide = true)]
    pub(crate) case: Option<String>,
}

pub(crate) fn bench(a: &BenchArgs) -> Result<()> {
    match &a.case {
        Some(case_name) => {
            let [preset] = a.preset.as_slice() else {
                bail!("--case takes one --preset");
            };
            case(preset, case_name, a.runs)
        }
        None => all(&a.preset, a.runs, &a.out),
    }
}
