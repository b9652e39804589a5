//! `tdfa describe`, `tdfa map build` and `tdfa map query`: descriptors of
//! a dataset's windows from a trained checkpoint, a map (a descriptor index
//! with the place of every entry) from some sequences, and the places of
//! another sequence looked up in it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use tdfa::Describer;
use tdfa::data::Sequence;
use tdfa::retrieval::{Backend, DescriptorIndex, Exclude};

use crate::progress::Bars;
use crate::train::RUN_FOLDER;

/// The model and the sequences to describe.
#[derive(clap::Args)]
pub(crate) struct Source {
    /// The dataset folder.
    #[arg(long)]
    pub(crate) dataset: PathBuf,
    /// The run folder with the checkpoint.
    #[arg(long)]
    pub(crate) run: PathBuf,
    /// The checkpoint: latest or best.
    #[arg(long, default_value = "latest")]
    pub(crate) checkpoint: String,
    /// A sequence to describe (repeat it; default: every sequence).
    #[arg(long = "sequence")]
    pub(crate) sequences: Vec<String>,
    /// Seed of the front end's RANSAC.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
}

/// The named sequences of a dataset (all when none are named) with their
/// positions in the manifest.
fn sequences(dataset: &Path, names: &[String]) -> Result<(Vec<Sequence>, Vec<usize>)> {
    let ds = crate::dataset::open(dataset, "--dataset")?;
    let all: Vec<String> = ds
        .manifest()
        .sequences
        .iter()
        .map(|s| s.name.clone())
        .collect();
    let wanted: Vec<String> = if names.is_empty() {
        all.clone()
    } else {
        names.to_vec()
    };
    let mut seqs = Vec::new();
    let mut indices = Vec::new();
    for name in &wanted {
        let Some(i) = all.iter().position(|n| n == name) else {
            bail!(
                "{}: no sequence `{name}` (it has {})",
                dataset.display(),
                all.join(", ")
            );
        };
        seqs.push(ds.read_sequence(name)?);
        indices.push(i);
    }
    Ok((seqs, indices))
}

/// Descriptors of every window of the source's sequences, with the model.
fn describe_source(src: &Source) -> Result<(Describer, Vec<Sequence>, Vec<f32>)> {
    crate::dataset::expect_folder(&src.run, "--run", RUN_FOLDER)?;
    let model = Describer::from_checkpoint(&src.run, &src.checkpoint).with_context(|| {
        format!(
            "loading checkpoint `{}` of {}",
            src.checkpoint,
            src.run.display()
        )
    })?;
    let (seqs, indices) = sequences(&src.dataset, &src.sequences)?;
    let refs: Vec<&Sequence> = seqs.iter().collect();
    let d = model.describe_sequences(&refs, &indices, src.seed, &mut Bars::new("tdfa"))?;
    Ok((model, seqs, d))
}

/// `tdfa describe`: writes a safetensors file with `descriptors` `[n, d]`
/// (f32, unit length), `scan` `[n]` (u32, the scan within its sequence)
/// and `position` `[n, 3]` (f64, the pose's x, y, z; NaN without one);
/// the metadata `sequences` lists `name:count` in order.
pub(crate) fn describe(src: &Source, out: &Path) -> Result<()> {
    let (model, seqs, d) = describe_source(src)?;
    let dim = model.net().config().stpdfa.descriptor_dim;
    let n = d.len() / dim;
    let mut scans = Vec::with_capacity(n);
    let mut positions = Vec::with_capacity(n * 3);
    for s in &seqs {
        for k in 0..s.scans.len() {
            scans.push(k as u32);
            let p = s.poses.get(k).map_or([f64::NAN; 3], |p| p.position);
            positions.extend_from_slice(&p);
        }
    }
    let dev = &tdfa::candle::Device::Cpu;
    let tensors = [
        (
            "descriptors",
            tdfa::candle::Tensor::from_vec(d, (n, dim), dev)?,
        ),
        ("scan", tdfa::candle::Tensor::from_vec(scans, n, dev)?),
        (
            "position",
            tdfa::candle::Tensor::from_vec(positions, (n, 3), dev)?,
        ),
    ];
    let listing: Vec<String> = seqs
        .iter()
        .map(|s| format!("{}:{}", s.info.name, s.scans.len()))
        .collect();
    let meta = HashMap::from([
        ("sequences".to_string(), listing.join(",")),
        ("checkpoint_step".to_string(), model.meta().step.to_string()),
    ]);
    let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (*k, t)), Some(meta))
        .context("serialising the descriptors")?;
    tdfa::data::fsutil::write_atomic(out, &bytes)
        .with_context(|| format!("writing {}", out.display()))?;
    println!(
        "wrote {}: {n} descriptors of {dim} from {} sequences ({})",
        out.display(),
        seqs.len(),
        listing.join(", ")
    );
    Ok(())
}

/// One entry of a map: where its window ends.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Place {
    sequence: String,
    scan: usize,
    timestamp: Option<f64>,
    x: Option<f64>,
    y: Option<f64>,
    z: Option<f64>,
}

/// `map.json`: what a map was built from, beside `index.tdfaidx`.
#[derive(Debug, Serialize, Deserialize)]
struct MapMeta {
    run: PathBuf,
    checkpoint: String,
    checkpoint_step: usize,
    seed: u64,
    places: Vec<Place>,
}

const INDEX_FILE: &str = "index.tdfaidx";
const META_FILE: &str = "map.json";

/// `tdfa map build`: the descriptor index of the source's windows and the
/// place of each entry, in the folder `out`.
pub(crate) fn build(src: &Source, out: &Path) -> Result<()> {
    crate::dataset::expect_folder(out, "--out", "the map folder to write")?;
    let (model, seqs, d) = describe_source(src)?;
    let dim = model.net().config().stpdfa.descriptor_dim;
    let mut places = Vec::new();
    for s in &seqs {
        for (k, scan) in s.scans.iter().enumerate() {
            let t = scan.timestamp_secs();
            let p = s.poses.get(k).map(|p| p.position);
            places.push(Place {
                sequence: s.info.name.clone(),
                scan: k,
                timestamp: t.is_finite().then_some(t),
                x: p.map(|p| p[0]),
                y: p.map(|p| p[1]),
                z: p.map(|p| p[2]),
            });
        }
    }
    // An entry's time is its position: the map never excludes by time.
    let index = DescriptorIndex::from_batch(dim, &d, None, Backend::default())
        .context("building the index")?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    index.save(&out.join(INDEX_FILE))?;
    let meta = MapMeta {
        run: std::fs::canonicalize(&src.run).unwrap_or_else(|_| src.run.clone()),
        checkpoint: src.checkpoint.clone(),
        checkpoint_step: model.meta().step,
        seed: src.seed,
        places,
    };
    let path = out.join(META_FILE);
    tdfa::data::fsutil::write_atomic(&path, serde_json::to_string(&meta)?.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    println!(
        "wrote the map {}: {} places from {} sequences, checkpoint `{}` (step {}) of {}",
        out.display(),
        meta.places.len(),
        seqs.len(),
        meta.checkpoint,
        meta.checkpoint_step,
        meta.run.display()
    );
    Ok(())
}

/// `tdfa map query`: for every window of the query sequences, the `top`
/// nearest places of the map, one JSON object a line (or a line of text).
pub(crate) fn query(
    map: &Path,
    dataset: &Path,
    names: &[String],
    top: usize,
    json: bool,
) -> Result<()> {
    crate::dataset::expect_folder(map, "--map", "a map folder (from tdfa map build --out)")?;
    let meta_path = map.join(META_FILE);
    let text = std::fs::read_to_string(&meta_path)
        .with_context(|| format!("reading {}", meta_path.display()))?;
    let meta: MapMeta =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", meta_path.display()))?;
    let index_path = map.join(INDEX_FILE);
    let index = DescriptorIndex::load(&index_path, Backend::default())?;
    if index.len() != meta.places.len() {
        bail!(
            "{}: {} entries, but {} lists {} places",
            index_path.display(),
            index.len(),
            meta_path.display(),
            meta.places.len()
        );
    }
    let src = Source {
        dataset: dataset.to_path_buf(),
        run: meta.run.clone(),
        checkpoint: meta.checkpoint.clone(),
        sequences: names.to_vec(),
        seed: meta.seed,
    };
    let (model, seqs, d) = describe_source(&src)?;
    let dim = model.net().config().stpdfa.descriptor_dim;
    if dim != index.dim() {
        bail!(
            "the map holds {}-d descriptors, checkpoint `{}` of {} gives {dim}",
            index.dim(),
            meta.checkpoint,
            meta.run.display()
        );
    }
    let mut row = 0;
    for s in &seqs {
        for k in 0..s.scans.len() {
            let hits = index.search(&d[row * dim..(row + 1) * dim], top.max(1), Exclude::None)?;
            row += 1;
            let pose = s.poses.get(k).map(|p| p.position);
            let matches: Vec<serde_json::Value> = hits
                .iter()
                .map(|h| {
                    let p = &meta.places[h.index];
                    serde_json::json!({
                        "sequence": p.sequence, "scan": p.scan,
                        "distance": h.distance_sq.max(0.0).sqrt(),
                        "x": p.x, "y": p.y,
                    })
                })
                .collect();
            if json {
                let line = serde_json::json!({
                    "sequence": s.info.name, "scan": k,
                    "x": pose.map(|p| p[0]), "y": pose.map(|p| p[1]),
                    "matches": matches,
                });
                crate::emit(line)?;
            } else if let Some(best) = hits.first() {
                let p = &meta.places[best.index];
                crate::emit(format_args!(
                    "{}/{k}: best {}/{} at distance {:.4}",
                    s.info.name,
                    p.sequence,
                    p.scan,
                    best.distance_sq.max(0.0).sqrt()
                ))?;
            }
        }
    }
    Ok(())
}
