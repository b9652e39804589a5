//! A top view of a sequence: every scan's (static) points in the world frame
//! as a grey map, the route, and one scan coloured by Doppler (blue closing,
//! green still, red opening), with the radar's field of view.

use std::io::BufWriter;
use std::path::Path;

use anyhow::{Context, Result};
use tdfa::data::{PointLabel, Sequence};

/// An RGB picture, row-major, `size x size`.
pub(crate) struct Image {
    size: u32,
    rgb: Vec<u8>,
}

impl Image {
    fn new(size: u32) -> Self {
        Self {
            size,
            rgb: vec![255; (size * size * 3) as usize],
        }
    }

    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        let s = i64::from(self.size);
        if (0..s).contains(&x) && (0..s).contains(&y) {
            let i = ((y * s + x) * 3) as usize;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    fn darken(&mut self, x: i64, y: i64, by: u8) {
        let s = i64::from(self.size);
        if (0..s).contains(&x) && (0..s).contains(&y) {
            let i = ((y * s + x) * 3) as usize;
            for v in &mut self.rgb[i..i + 3] {
                *v = v.saturating_sub(by);
            }
        }
    }

    fn dot(&mut self, x: i64, y: i64, r: i64, c: [u8; 3]) {
        for dy in -r..=r {
            for dx in -r..=r {
                self.put(x + dx, y + dy, c);
            }
        }
    }

    fn line(&mut self, a: (i64, i64), b: (i64, i64), c: [u8; 3]) {
        let n = (b.0 - a.0).abs().max((b.1 - a.1).abs()).max(1);
        for k in 0..=n {
            let x = a.0 + (b.0 - a.0) * k / n;
            let y = a.1 + (b.1 - a.1) * k / n;
            self.put(x, y, c);
        }
    }
}

fn doppler_colour(v: f32, vmax: f32) -> [u8; 3] {
    let t = ((v / vmax).clamp(-1.0, 1.0) + 1.0) / 2.0;
    if t < 0.5 {
        let u = t / 0.5;
        [0, (200.0 * u) as u8, (255.0 * (1.0 - u)) as u8]
    } else {
        let u = (t - 0.5) / 0.5;
        [(255.0 * u) as u8, (200.0 * (1.0 - u)) as u8, 0]
    }
}

/// Renders scan `k` of `seq` over the map of the whole sequence.
pub(crate) fn top_view(seq: &Sequence, k: usize, size: u32) -> Image {
    let to_world = |i: usize, x: f32, y: f32| {
        let p = &seq.poses[i];
        let (s, c) = p.yaw().sin_cos();
        let (x, y) = (f64::from(x), f64::from(y));
        [p.position[0] + c * x - s * y, p.position[1] + s * x + c * y]
    };
    // The map: every other scan's static points in the world frame.
    let mut map = Vec::new();
    for (i, scan) in seq.scans.iter().enumerate().step_by(2) {
        let labels = seq.labels.as_ref().map(|l| &l[i]);
        for j in 0..scan.len() {
            let keep = labels.is_none_or(|l| l.get(j).copied() == Some(PointLabel::Static as u8));
            if keep {
                map.push(to_world(i, scan.x()[j], scan.y()[j]));
            }
        }
    }
    // Bounds: the route and the map, 5 m of margin, centred in a square.
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    let route = seq.poses.iter().map(|p| [p.position[0], p.position[1]]);
    for w in route.chain(map.iter().copied()) {
        for a in 0..2 {
            lo[a] = lo[a].min(w[a] - 5.0);
            hi[a] = hi[a].max(w[a] + 5.0);
        }
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1.0);
    for a in 0..2 {
        let pad = (span - (hi[a] - lo[a])) / 2.0;
        lo[a] -= pad;
    }
    let scale = f64::from(size) / span;
    let px = |w: [f64; 2]| {
        (
            ((w[0] - lo[0]) * scale) as i64,
            (f64::from(size) - (w[1] - lo[1]) * scale) as i64,
        )
    };

    let mut img = Image::new(size);
    // Darker where the map's points pile up.
    for &w in &map {
        let (x, y) = px(w);
        img.darken(x, y, 70);
    }
    // The route.
    for w in seq.poses.windows(2) {
        let a = px([w[0].position[0], w[0].position[1]]);
        let b = px([w[1].position[0], w[1].position[1]]);
        img.line(a, b, [40, 40, 160]);
    }
    // The field of view of scan k.
    let pose = &seq.poses[k];
    let here = px([pose.position[0], pose.position[1]]);
    for az in [-56f64.to_radians(), 56f64.to_radians()] {
        let (s, c) = (pose.yaw() + az).sin_cos();
        let far = px([pose.position[0] + 70.0 * c, pose.position[1] + 70.0 * s]);
        img.line(here, far, [150, 150, 150]);
    }
    // Scan k by Doppler.
    let scan = &seq.scans[k];
    let vmax = scan.v_r().iter().fold(1.0f32, |m, v| m.max(v.abs()));
    for j in 0..scan.len() {
        let (x, y) = px(to_world(k, scan.x()[j], scan.y()[j]));
        img.dot(x, y, 2, doppler_colour(scan.v_r()[j], vmax));
    }
    img.dot(here.0, here.1, 4, [0, 0, 0]);
    img
}

/// Writes an image as an 8-bit RGB PNG.
pub(crate) fn write_png(path: &Path, img: &Image, size: u32) -> Result<()> {
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), size, size);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().context("PNG header")?;
    w.write_image_data(&img.rgb).context("PNG data")?;
    w.finish().context("PNG end")?;
    Ok(())
}

/// One query of `tdfa map query --verify --json`: where it was and its
/// best verified candidate.
pub(crate) struct QueryClosure {
    /// The query's true position, when known.
    query: Option<[f64; 2]>,
    /// The best candidate's place pose (x, y, yaw), its relative pose
    /// (x, y, yaw) and whether it was accepted.
    best: Option<([f64; 3], [f64; 3], bool)>,
}

/// How a closure fares against the poses: where the closure puts the
/// query (the place's pose composed with the relative pose) within
/// [`tdfa::closure::CORRECT_TRANSLATION_M`] of where it was.
fn closure_is_right(query: [f64; 2], place: [f64; 3], rel: [f64; 3]) -> bool {
    let place = tdfa::verify::Se2 {
        x: place[0],
        y: place[1],
        yaw: place[2],
    };
    let at = place.apply([rel[0], rel[1]]);
    (at[0] - query[0]).hypot(at[1] - query[1]) <= tdfa::closure::CORRECT_TRANSLATION_M
}

/// Reads the JSON lines of `tdfa map query --verify --json`; a line that
/// is not one is an error naming the file and the line.
pub(crate) fn read_closures(path: &Path) -> Result<Vec<QueryClosure>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (n, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{} line {}: not JSON", path.display(), n + 1))?;
        let Some(closures) = v["closures"].as_array() else {
            anyhow::bail!(
                "{} line {}: no `closures` (the output of tdfa map query --verify --json?)",
                path.display(),
                n + 1
            );
        };
        let xy = |o: &serde_json::Value| Some([o["x"].as_f64()?, o["y"].as_f64()?]);
        let best = closures.first().and_then(|c| {
            let p = &c["place"];
            let r = &c["relative_pose"];
            Some((
                [p["x"].as_f64()?, p["y"].as_f64()?, p["yaw"].as_f64()?],
                [r["x"].as_f64()?, r["y"].as_f64()?, r["yaw"].as_f64()?],
                c["accepted"].as_bool()?,
            ))
        });
        out.push(QueryClosure {
            query: xy(&v),
            best,
        });
    }
    Ok(out)
}

/// The counts a closures picture shows in its legend.
#[derive(Debug, Default, PartialEq, Eq)]
pub(crate) struct ClosureCounts {
    pub(crate) right: usize,
    pub(crate) wrong: usize,
    pub(crate) rejected: usize,
}

/// A top view of a query traversal's closures over the map of `seq` (its
/// static points and route): for each query, its best candidate's closure
/// as a line from the query to the place, green when accepted and right
/// by the poses, red with a cross when accepted and wrong, and an orange
/// dot where the best candidate was rejected; a 20 m scale bar and a
/// legend.
pub(crate) fn closures_view(
    seq: &Sequence,
    closures: &[QueryClosure],
    path: &Path,
    size: u32,
) -> Result<ClosureCounts> {
    use plotters::prelude::*;
    tdfa::retrieval::register_embedded_font();
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("drawing {}: {e}", path.display());
    let mut map: Vec<(f64, f64)> = Vec::new();
    for (i, scan) in seq.scans.iter().enumerate().step_by(3) {
        let p = &seq.poses[i];
        let (s, c) = p.yaw().sin_cos();
        let labels = seq.labels.as_ref().map(|l| &l[i]);
        for j in 0..scan.len() {
            let keep = labels.is_none_or(|l| l.get(j).copied() == Some(PointLabel::Static as u8));
            if keep {
                let (x, y) = (f64::from(scan.x()[j]), f64::from(scan.y()[j]));
                map.push((p.position[0] + c * x - s * y, p.position[1] + s * x + c * y));
            }
        }
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    let route: Vec<(f64, f64)> = seq
        .poses
        .iter()
        .map(|p| (p.position[0], p.position[1]))
        .collect();
    for &(x, y) in route.iter().chain(&map) {
        lo = [lo[0].min(x - 5.0), lo[1].min(y - 5.0)];
        hi = [hi[0].max(x + 5.0), hi[1].max(y + 5.0)];
    }
    if !lo[0].is_finite() {
        anyhow::bail!("sequence {} has no poses to draw", seq.info.name);
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(10.0);
    let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let size = size.max(300);
    let root = BitMapBackend::new(path, (size, size)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("loop closures over {}", seq.info.name),
            ("sans-serif", 18),
        )
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(40)
        .build_cartesian_2d(
            c[0] - span / 2.0..c[0] + span / 2.0,
            c[1] - span / 2.0..c[1] + span / 2.0,
        )
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .draw()
        .map_err(|e| err(&e))?;
    let grey = RGBColor(190, 190, 190);
    chart
        .draw_series(map.iter().map(|&p| Pixel::new(p, grey)))
        .map_err(|e| err(&e))?;
    let mut counts = ClosureCounts::default();
    let (mut right, mut wrong, mut rejected) = (Vec::new(), Vec::new(), Vec::new());
    for q in closures {
        let (Some(at), Some((place, rel, accepted))) = (q.query, q.best) else {
            continue;
        };
        if !accepted {
            counts.rejected += 1;
            rejected.push((at[0], at[1]));
        } else if closure_is_right(at, place, rel) {
            counts.right += 1;
            right.push(((at[0], at[1]), (place[0], place[1])));
        } else {
            counts.wrong += 1;
            wrong.push(((at[0], at[1]), (place[0], place[1])));
        }
    }
    let green = RGBColor(0, 150, 60);
    let orange = RGBColor(235, 150, 40);
    chart
        .draw_series(rejected.iter().map(|&p| Circle::new(p, 3, orange.filled())))
        .map_err(|e| err(&e))?
        .label(format!("best candidate rejected ({})", counts.rejected))
        .legend(move |(x, y)| Circle::new((x + 9, y), 3, orange.filled()));
    let blue = RGBColor(40, 40, 160);
    chart
        .draw_series(LineSeries::new(route, blue.stroke_width(1)))
        .map_err(|e| err(&e))?
        .label("route")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], blue.stroke_width(2)));
    chart
        .draw_series(
            right
                .iter()
                .map(|&(a, b)| PathElement::new(vec![a, b], green.stroke_width(2))),
        )
        .map_err(|e| err(&e))?
        .label(format!("accepted, right by the poses ({})", counts.right))
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], green.stroke_width(2)));
    chart
        .draw_series(
            wrong
                .iter()
                .map(|&(a, b)| PathElement::new(vec![a, b], RED.stroke_width(2))),
        )
        .map_err(|e| err(&e))?
        .label(format!("accepted, false by the poses ({})", counts.wrong))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], RED.stroke_width(2)));
    chart
        .draw_series(
            wrong
                .iter()
                .map(|&(a, _)| Cross::new(a, 6, RED.stroke_width(2))),
        )
        .map_err(|e| err(&e))?;
    // The scale bar: 20 m in the lower left.
    let (x0, y0) = (
        c[0] - span / 2.0 + span * 0.05,
        c[1] - span / 2.0 + span * 0.05,
    );
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(x0, y0), (x0 + 20.0, y0)],
            BLACK.stroke_width(3),
        )))
        .map_err(|e| err(&e))?;
    chart
        .draw_series(std::iter::once(Text::new(
            "20 m",
            (x0, y0 + span * 0.015),
            ("sans-serif", 14),
        )))
        .map_err(|e| err(&e))?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(counts)
}
