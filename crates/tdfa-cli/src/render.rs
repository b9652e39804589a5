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
