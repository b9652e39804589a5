//! `tdfa describe`, `tdfa map build` and `tdfa map query`: descriptors of
//! a dataset's windows from a trained checkpoint, a map (a descriptor index
//! with the place of every entry) from some sequences, and the places of
//! another sequence looked up in it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use tdfa::Describer;
use tdfa::closure::{Consistency, LoopClosure, verify_candidates};
use tdfa::data::Sequence;
use tdfa::retrieval::{Backend, DescriptorIndex, Exclude};
use tdfa::verify::{Points, Se2};

use crate::closures::{Edge, ODOMETRY_INFORMATION, Settings, VerifyArgs, Vertex, write_g2o};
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

/// The model, its sequences, their windows' descriptors and (when asked)
/// points.
type Described = (Describer, Vec<Sequence>, Vec<f32>, Vec<Points>);

/// Descriptors of every window of the source's sequences, with the model
/// (and with `points`, each window's points for verification).
fn describe_source_with(src: &Source, points: bool) -> Result<Described> {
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
    let bars = &mut Bars::new("tdfa");
    let (d, p) = if points {
        model.describe_sequences_with_points(&refs, &indices, src.seed, bars)?
    } else {
        (
            model.describe_sequences(&refs, &indices, src.seed, bars)?,
            Vec::new(),
        )
    };
    Ok((model, seqs, d, p))
}

/// [`describe_source_with`] without points.
fn describe_source(src: &Source) -> Result<(Describer, Vec<Sequence>, Vec<f32>)> {
    let (model, seqs, d, _) = describe_source_with(src, false)?;
    Ok((model, seqs, d))
}

/// `tdfa describe`: writes a safetensors file with `descriptors` `[n, d]`
/// (f32, unit length), `scan` `[n]` (u32, the scan within its sequence)
/// and `position` `[n, 3]` (f64, the pose's x, y, z; NaN without one);
/// the metadata `sequences` lists `name:count` in order.
pub(crate) fn describe(src: &Source, out: &Path) -> Result<()> {
    let (model, seqs, d) = describe_source(src)?;
    let dim = model.net().config().descriptor_dim();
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
    crate::emit(format_args!(
        "wrote {}: {n} descriptors of {dim} from {} sequences ({})",
        out.display(),
        seqs.len(),
        listing.join(", ")
    ))?;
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
    /// Heading (rad); maps built before it have none.
    #[serde(default)]
    yaw: Option<f64>,
}

impl Place {
    /// Its pose on the ground plane, when it has one.
    fn pose(&self) -> Option<Se2> {
        Some(Se2 {
            x: self.x?,
            y: self.y?,
            yaw: self.yaw?,
        })
    }
}

/// `map.json`: what a map was built from, beside `index.tdfaidx`.
#[derive(Debug, Serialize, Deserialize)]
struct MapMeta {
    run: PathBuf,
    checkpoint: String,
    checkpoint_step: usize,
    seed: u64,
    places: Vec<Place>,
    /// With `--verify`: the settings its queries verify by (the points
    /// are in `points.safetensors`).
    #[serde(default)]
    verification: Option<Settings>,
}

const INDEX_FILE: &str = "index.tdfaidx";
const META_FILE: &str = "map.json";
const POINTS_FILE: &str = "points.safetensors";

/// `tdfa map build`: the descriptor index of the source's windows and the
/// place of each entry, in the folder `out`.
pub(crate) fn build(src: &Source, verify: &VerifyArgs, out: &Path) -> Result<()> {
    crate::dataset::expect_folder(out, "--out", "the map folder to write")?;
    let (model, seqs, d, points) = describe_source_with(src, verify.verify)?;
    let dim = model.net().config().descriptor_dim();
    // A scan earlier than the K-th has no window of its own (its
    // descriptor is the first whole window's): no place.
    let k0 = model.net().config().frames.max(1) - 1;
    let mut places = Vec::new();
    let mut rows = Vec::new();
    let mut row = 0;
    for s in &seqs {
        for (k, scan) in s.scans.iter().enumerate() {
            row += 1;
            if k < k0 {
                continue;
            }
            rows.push(row - 1);
            let t = scan.timestamp_secs();
            let pose = s.poses.get(k);
            let p = pose.map(|p| p.position);
            places.push(Place {
                sequence: s.info.name.clone(),
                scan: k,
                timestamp: t.is_finite().then_some(t),
                x: p.map(|p| p[0]),
                y: p.map(|p| p[1]),
                z: p.map(|p| p[2]),
                yaw: pose.map(tdfa::data::Pose::yaw),
            });
        }
    }
    let d: Vec<f32> = rows
        .iter()
        .flat_map(|&r| d[r * dim..(r + 1) * dim].iter().copied())
        .collect();
    let points: Vec<Points> = if verify.verify {
        rows.iter().map(|&r| points[r].clone()).collect()
    } else {
        Vec::new()
    };
    // An entry's time is its position: the map never excludes by time.
    let index = DescriptorIndex::from_batch(dim, &d, None, Backend::default())
        .context("building the index")?;
    let verification = if verify.verify {
        // The threshold from the dataset's calibration split, read whole.
        let (ds, all) = crate::train::load(&src.dataset)?;
        Some(verify.settings(
            &model,
            &ds,
            &all,
            1,
            src.seed,
            tdfa::DescribePath::Exact,
            &mut Bars::new("tdfa calibration"),
        )?)
    } else {
        None
    };
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    index.save(&out.join(INDEX_FILE))?;
    if verification.is_some() {
        save_points(&out.join(POINTS_FILE), &points)?;
    }
    let meta = MapMeta {
        run: std::fs::canonicalize(&src.run).unwrap_or_else(|_| src.run.clone()),
        checkpoint: src.checkpoint.clone(),
        checkpoint_step: model.meta().step,
        seed: src.seed,
        places,
        verification,
    };
    let path = out.join(META_FILE);
    tdfa::data::fsutil::write_atomic(&path, serde_json::to_string(&meta)?.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    crate::emit(format_args!(
        "wrote the map {}: {} places from {} sequences, checkpoint `{}` (step {}) of {}",
        out.display(),
        meta.places.len(),
        seqs.len(),
        meta.checkpoint,
        meta.checkpoint_step,
        meta.run.display()
    ))?;
    if let Some(v) = &meta.verification {
        crate::emit(format_args!(
            "  with verification: top {}, threshold {:.4} ({})",
            v.top_k, v.min_score, v.calibration
        ))?;
    }
    Ok(())
}

/// Each place's window points: `xy` `[total, 2]` (f32) and `offsets`
/// `[places + 1]` (u32; place i's points are rows offsets[i]..offsets[i+1]).
fn save_points(path: &Path, points: &[Points]) -> Result<()> {
    let mut xy: Vec<f32> = Vec::new();
    let mut offsets: Vec<u32> = Vec::with_capacity(points.len() + 1);
    offsets.push(0);
    for p in points {
        xy.extend(p.xy().iter().flat_map(|q| [q[0] as f32, q[1] as f32]));
        let n = u32::try_from(xy.len() / 2).context("more than 4 G points in a map")?;
        offsets.push(n);
    }
    let dev = &tdfa::candle::Device::Cpu;
    let rows = xy.len() / 2;
    let tensors = [
        ("xy", tdfa::candle::Tensor::from_vec(xy, (rows, 2), dev)?),
        (
            "offsets",
            tdfa::candle::Tensor::from_vec(offsets, points.len() + 1, dev)?,
        ),
    ];
    let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (*k, t)), None)
        .context("serialising the map's points")?;
    tdfa::data::fsutil::write_atomic(path, &bytes)
        .with_context(|| format!("writing {}", path.display()))
}

/// [`save_points`]'s file back, checked against the map's `places`: every
/// length and offset is bounded by the file itself.
fn load_points(path: &Path, places: usize) -> Result<Vec<Points>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let view = |name: &str, dtype: safetensors::Dtype| -> Result<Vec<u8>> {
        let t = st
            .tensor(name)
            .with_context(|| format!("{}: no tensor `{name}`", path.display()))?;
        if t.dtype() != dtype {
            bail!(
                "{}: `{name}` is {:?}, not {dtype:?}",
                path.display(),
                t.dtype()
            );
        }
        Ok(t.data().to_vec())
    };
    let words = |b: Vec<u8>| -> Vec<[u8; 4]> {
        b.chunks_exact(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect()
    };
    let xy: Vec<f32> = words(view("xy", safetensors::Dtype::F32)?)
        .into_iter()
        .map(f32::from_le_bytes)
        .collect();
    let offsets: Vec<usize> = words(view("offsets", safetensors::Dtype::U32)?)
        .into_iter()
        .map(|w| u32::from_le_bytes(w) as usize)
        .collect();
    let rows = xy.len() / 2;
    let ok = offsets.len() == places + 1
        && offsets.first() == Some(&0)
        && offsets.last() == Some(&rows)
        && offsets.windows(2).all(|w| w[0] <= w[1]);
    if !ok {
        bail!(
            "{}: {} offsets over {rows} points do not describe {places} places",
            path.display(),
            offsets.len()
        );
    }
    Ok(offsets
        .windows(2)
        .map(|w| {
            Points::new(
                (w[0]..w[1])
                    .map(|r| [f64::from(xy[2 * r]), f64::from(xy[2 * r + 1])])
                    .collect(),
            )
        })
        .collect())
}

/// What `tdfa map query` prints and writes.
#[derive(clap::Args)]
pub(crate) struct QueryOptions {
    /// Places per query.
    #[arg(long, default_value_t = 5)]
    pub(crate) top: usize,
    /// One JSON object a line: sequence, scan, x, y, matches [{entry,
    /// sequence, scan, distance, x, y}], and with --verify closures
    /// [{entry, sequence, scan, place {x, y, yaw}, accepted, rejection,
    /// score, distance, relative_pose {x, y, z, yaw, roll, pitch},
    /// information, ...}] (the query's newest scan in the place's frame).
    #[arg(long)]
    pub(crate) json: bool,
    /// Verify each query's candidates against the map's points (a map
    /// built with --verify), with its calibrated threshold.
    #[arg(long)]
    pub(crate) verify: bool,
    /// Sequence consistency: a closure stands only when the last M
    /// queries' best closures move along the map one way.
    #[arg(long, value_name = "M", requires = "verify")]
    pub(crate) consistency: Option<usize>,
    /// Write the accepted closures as a g2o pose graph (VERTEX_SE2,
    /// EDGE_SE2 from the place to the query scan).
    #[arg(long, value_name = "FILE", requires = "verify")]
    pub(crate) g2o: Option<PathBuf>,
    /// With --g2o: every place and query scan as a vertex, and odometry
    /// edges between consecutive scans from the poses (10 cm, 1 deg).
    #[arg(long, requires = "g2o")]
    pub(crate) odometry: bool,
}

/// `tdfa map query`: for every window of the query sequences, the `top`
/// nearest places of the map, one JSON object a line (or a line of text);
/// with verification, each candidate's closure, and the accepted ones as
/// g2o edges.
pub(crate) fn query(map: &Path, dataset: &Path, names: &[String], o: &QueryOptions) -> Result<()> {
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
    let settings = match (o.verify, &meta.verification) {
        (false, _) => None,
        (true, Some(v)) => Some(v.clone()),
        (true, None) => bail!(
            "{}: the map was built without --verify (no points to verify against); rebuild it with tdfa map build --verify",
            map.display()
        ),
    };
    if settings.is_none() && (o.g2o.is_some() || o.consistency.is_some()) {
        bail!("--g2o and --consistency need --verify");
    }
    let map_points = match &settings {
        Some(_) => load_points(&map.join(POINTS_FILE), meta.places.len())?,
        None => Vec::new(),
    };
    let src = Source {
        dataset: dataset.to_path_buf(),
        run: meta.run.clone(),
        checkpoint: meta.checkpoint.clone(),
        sequences: names.to_vec(),
        seed: meta.seed,
    };
    let (model, seqs, d, points) = describe_source_with(&src, settings.is_some())?;
    let dim = model.net().config().descriptor_dim();
    if dim != index.dim() {
        bail!(
            "the map holds {}-d descriptors, checkpoint `{}` of {} gives {dim}",
            index.dim(),
            meta.checkpoint,
            meta.run.display()
        );
    }
    let top = o.top.max(1).max(settings.as_ref().map_or(0, |s| s.top_k));
    let mut graph = Graph::default();
    let (mut accepted, mut row) = (0usize, 0usize);
    for s in &seqs {
        let mut consistency = o.consistency.map(Consistency::new).transpose()?;
        for k in 0..s.scans.len() {
            let hits = index.search(&d[row * dim..(row + 1) * dim], top, Exclude::None)?;
            let whole = k + 1 >= model.net().config().frames;
            let closures: Vec<LoopClosure> = match &settings {
                // A scan before the K-th has no window of its own.
                Some(v) if whole => {
                    let mut c = verify_candidates(
                        &points[row],
                        hits.iter()
                            .map(|h| (h.index, h.distance_sq, &map_points[h.index])),
                        &v.verify(),
                        &v.closures(),
                    )?;
                    if let Some(con) = &mut consistency {
                        // Without a time, a place's index and a scan's
                        // position order them.
                        let now = s.scans[k].timestamp_secs();
                        let now = if now.is_finite() { now } else { k as f64 };
                        con.hold(now, &mut c, |e| {
                            meta.places[e].timestamp.unwrap_or(e as f64)
                        });
                    }
                    c
                }
                _ => Vec::new(),
            };
            let pose = s.poses.get(k);
            let vertex = graph.query_vertex(meta.places.len(), row, pose);
            for c in closures.iter().filter(|c| c.accepted) {
                accepted += 1;
                graph.closure(c, &meta.places[c.entry], vertex);
            }
            row += 1;
            let position = pose.map(|p| p.position);
            if o.json {
                let matches: Vec<serde_json::Value> = hits
                    .iter()
                    .take(o.top.max(1))
                    .map(|h| {
                        let p = &meta.places[h.index];
                        serde_json::json!({
                            "entry": h.index,
                            "sequence": p.sequence, "scan": p.scan,
                            "distance": h.distance_sq.max(0.0).sqrt(),
                            "x": p.x, "y": p.y,
                        })
                    })
                    .collect();
                let mut line = serde_json::json!({
                    "sequence": s.info.name, "scan": k,
                    "x": position.map(|p| p[0]), "y": position.map(|p| p[1]),
                    "matches": matches,
                });
                if settings.is_some() {
                    line["closures"] = closures
                        .iter()
                        .map(|c| closure_json(c, &meta.places[c.entry]))
                        .collect();
                }
                crate::emit(line)?;
            } else if let Some(best) = hits.first() {
                let p = &meta.places[best.index];
                let verdict = closures.first().map_or(String::new(), |c| {
                    let m = &meta.places[c.entry];
                    if c.accepted {
                        let r = c.relative_pose;
                        format!(
                            "; closure {}/{} accepted (score {:.3}) at x {:.2} y {:.2} yaw {:.2} deg",
                            m.sequence,
                            m.scan,
                            c.score,
                            r.x,
                            r.y,
                            r.yaw.to_degrees()
                        )
                    } else {
                        "; no closure accepted".to_string()
                    }
                });
                crate::emit(format_args!(
                    "{}/{k}: best {}/{} at distance {:.4}{verdict}",
                    s.info.name,
                    p.sequence,
                    p.scan,
                    best.distance_sq.max(0.0).sqrt()
                ))?;
            }
        }
    }
    if let Some(path) = &o.g2o {
        if o.odometry {
            graph.odometry(&meta.places, &seqs)?;
        }
        write_g2o(path, &graph.vertices(), &graph.edges)?;
        eprintln!(
            "wrote {}: {} vertices, {} closure edges{}",
            path.display(),
            graph.vertices().len(),
            accepted,
            if o.odometry {
                format!(", {} odometry edges", graph.edges.len() - accepted)
            } else {
                String::new()
            }
        );
    }
    Ok(())
}

/// A closure as `tdfa map query --json` prints it: the query's pose in the
/// candidate's frame (metres, radians; z, roll and pitch zero).
fn closure_json(c: &LoopClosure, p: &Place) -> serde_json::Value {
    let r = c.relative_pose;
    serde_json::json!({
        "entry": c.entry, "sequence": p.sequence, "scan": p.scan,
        "place": {"x": p.x, "y": p.y, "yaw": p.yaw},
        "accepted": c.accepted,
        "rejection": c.rejection,
        "score": c.score,
        "distance": c.distance_sq.max(0.0).sqrt(),
        "inlier_ratio": c.inlier_ratio,
        "candidate_inlier_ratio": c.candidate_inlier_ratio,
        "rmse_m": c.rmse_m,
        "relative_pose": {"x": r.x, "y": r.y, "z": 0.0, "yaw": r.yaw, "roll": 0.0, "pitch": 0.0},
        "information": c.information,
    })
}

/// The pose graph of a query run: map places are vertices `0..N`, query
/// scans `N + row`.
#[derive(Default)]
struct Graph {
    vertices: std::collections::BTreeMap<usize, Se2>,
    edges: Vec<Edge>,
    /// Each query sequence's vertices with their poses, in order.
    query_rows: Vec<(usize, Option<Se2>)>,
}

impl Graph {
    fn query_vertex(
        &mut self,
        places: usize,
        row: usize,
        pose: Option<&tdfa::data::Pose>,
    ) -> usize {
        let id = places + row;
        let p = pose.map(tdfa::closure::planar_pose);
        self.query_rows.push((id, p));
        id
    }

    fn closure(&mut self, c: &LoopClosure, place: &Place, query: usize) {
        self.vertices
            .insert(c.entry, place.pose().unwrap_or_default());
        let at = self
            .query_rows
            .last()
            .and_then(|(_, p)| *p)
            .unwrap_or_default();
        self.vertices.insert(query, at);
        self.edges.push(Edge {
            from: c.entry,
            to: query,
            measurement: c.relative_pose,
            information: c.information,
        });
    }

    /// Every map place and query scan as a vertex, and an edge between
    /// consecutive scans of each sequence from their poses.
    fn odometry(&mut self, places: &[Place], seqs: &[Sequence]) -> Result<()> {
        let mut map_ids: Vec<(usize, &str, Se2)> = Vec::with_capacity(places.len());
        for (i, p) in places.iter().enumerate() {
            let Some(pose) = p.pose() else {
                bail!(
                    "--odometry needs every map place's pose; place {i} ({}/{}) has none (a map built before headings were kept: rebuild it)",
                    p.sequence,
                    p.scan
                );
            };
            map_ids.push((i, p.sequence.as_str(), pose));
        }
        let mut query_ids: Vec<(usize, &str, Se2)> = Vec::with_capacity(self.query_rows.len());
        let mut rows = self.query_rows.iter();
        for s in seqs {
            for k in 0..s.scans.len() {
                let Some(&(id, pose)) = rows.next() else {
                    bail!("the query rows do not cover the sequences");
                };
                let Some(pose) = pose else {
                    bail!(
                        "--odometry needs the query's poses; {}/{k} has none",
                        s.info.name
                    );
                };
                query_ids.push((id, s.info.name.as_str(), pose));
            }
        }
        for chain in [&map_ids, &query_ids] {
            for (id, _, pose) in chain.iter() {
                self.vertices.insert(*id, *pose);
            }
            for w in chain.windows(2) {
                let ((a, sa, pa), (b, sb, pb)) = (w[0], w[1]);
                if sa == sb {
                    self.edges.push(Edge {
                        from: a,
                        to: b,
                        measurement: pa.inverse().compose(&pb),
                        information: ODOMETRY_INFORMATION,
                    });
                }
            }
        }
        Ok(())
    }

    fn vertices(&self) -> Vec<Vertex> {
        self.vertices
            .iter()
            .map(|(&id, &pose)| Vertex { id, pose })
            .collect()
    }
}
