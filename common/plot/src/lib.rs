//! PNG charts for the evaluation report and the learning curve: stacked line panels
//! (trajectories, error traces, learning curves) and annotated heatmaps. A small raster plotter (RGB canvas, 8×8 bitmap font, the
//! `png` encoder) keeps a plotting stack with system fonts out of the build.

use std::io::BufWriter;
use std::path::Path;

use font8x8::UnicodeFonts;

/// Colours of the series, in order (matplotlib's tab10).
pub const COLORS: [[u8; 3]; 6] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [255, 127, 14],
    [148, 103, 189],
    [127, 127, 127],
];
const BLACK: [u8; 3] = [0, 0, 0];
const GREY: [u8; 3] = [215, 215, 215];
const WHITE: [u8; 3] = [255, 255, 255];

struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Self {
        Self {
            w,
            h,
            px: vec![255; w * h * 3],
        }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let i = (y as usize * self.w + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: [u8; 3]) {
        for y in y0.min(y1)..y0.max(y1) {
            for x in x0.min(x1)..x0.max(x1) {
                self.set(x, y, c);
            }
        }
    }

    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3], thick: bool) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (
                (x0 + t * (x1 - x0)).round() as i64,
                (y0 + t * (y1 - y0)).round() as i64,
            );
            self.set(x, y, c);
            if thick {
                self.set(x, y + 1, c);
                self.set(x + 1, y, c);
            }
        }
    }

    /// Text with its top-left corner at (x, y), 8 px per character times `scale`.
    fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3], scale: i64) {
        for (k, ch) in s.chars().enumerate() {
            let Some(g) = font8x8::BASIC_FONTS.get(ch) else {
                continue;
            };
            for (row, bits) in g.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                self.set(
                                    x + (k as i64 * 8 + col) * scale + dx,
                                    y + row as i64 * scale + dy,
                                    c,
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// A title at the top: large when it fits, small otherwise.
    fn title(&mut self, s: &str) {
        let scale = if Self::text_width(s, 2) <= self.w as i64 - 40 {
            2
        } else {
            1
        };
        self.text(20, 14, s, BLACK, scale);
    }

    fn text_width(s: &str, scale: i64) -> i64 {
        s.chars().count() as i64 * 8 * scale
    }

    fn save(&self, path: &Path) -> std::io::Result<()> {
        let f = std::fs::File::create(path)?;
        let mut enc = png::Encoder::new(BufWriter::new(f), self.w as u32, self.h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Best);
        let mut w = enc.write_header().map_err(std::io::Error::other)?;
        w.write_image_data(&self.px)
            .map_err(std::io::Error::other)?;
        w.finish().map_err(std::io::Error::other)
    }
}

/// A compact tick label.
pub fn fmt_tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".to_owned()
    } else if a >= 1e6 {
        format!("{:.1}M", v / 1e6)
    } else if a >= 1e4 {
        format!("{:.0}k", v / 1e3)
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.1}")
    } else if a >= 0.01 {
        format!("{v:.2}")
    } else {
        format!("{v:.1e}")
    }
}

/// A tick label with as many decimals as the tick step needs.
fn fmt_step(v: f64, step: f64) -> String {
    if v.abs() >= 1e4 || step >= 1.0 {
        return fmt_tick(v);
    }
    let mut d = (-step.log10()).ceil().max(0.0) as usize;
    if ((step * 10f64.powi(d as i32)).round() - step * 10f64.powi(d as i32)).abs() > 1e-6 {
        d += 1;
    }
    format!("{v:.d$}", d = d.min(6))
}

/// "Nice" ticks covering [lo, hi], and their step.
fn ticks_step(lo: f64, hi: f64) -> (Vec<f64>, f64) {
    let t = ticks(lo, hi);
    let step = if t.len() > 1 {
        t[1] - t[0]
    } else {
        (hi - lo).max(1e-12)
    };
    (t, step)
}

/// "Nice" ticks covering [lo, hi].
fn ticks(lo: f64, hi: f64) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = span / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| span / s <= 6.0)
        .unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut v = Vec::new();
    while t <= hi + 1e-9 * span {
        v.push(if t.abs() < 1e-12 * span { 0.0 } else { t });
        t += step;
    }
    v
}

/// One line of a panel.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Points (x, y); non-finite values break the line.
    pub points: Vec<(f64, f64)>,
    /// Colour.
    pub color: [u8; 3],
    /// Drawn dashed (references).
    pub dashed: bool,
    /// Drawn as dots with no line (sparse measurements).
    pub markers: bool,
}

impl Series {
    /// A solid line.
    pub fn line(label: impl Into<String>, points: Vec<(f64, f64)>, color: [u8; 3]) -> Self {
        Self {
            label: label.into(),
            points,
            color,
            dashed: false,
            markers: false,
        }
    }

    /// A dashed line.
    pub fn dashed(label: impl Into<String>, points: Vec<(f64, f64)>, color: [u8; 3]) -> Self {
        Self {
            dashed: true,
            ..Self::line(label, points, color)
        }
    }
}

/// A horizontal reference line in a panel.
#[derive(Debug, Clone)]
pub struct HLine {
    /// Value.
    pub y: f64,
    /// Label at its right end.
    pub label: String,
}

/// One panel of a stacked chart.
#[derive(Debug, Clone, Default)]
pub struct Panel {
    /// Panel title (top left).
    pub title: String,
    /// x-axis label.
    pub x_label: String,
    /// y-axis label.
    pub y_label: String,
    /// Lines.
    pub series: Vec<Series>,
    /// Horizontal reference lines.
    pub hlines: Vec<HLine>,
    /// Fixed y range.
    pub y_range: Option<(f64, f64)>,
}

/// Panels stacked vertically under a title, one shared width.
pub fn line_chart(title: &str, panels: &[Panel], path: &Path) -> std::io::Result<()> {
    let (w, ph) = (1000usize, 300usize);
    let h = 50 + ph * panels.len().max(1);
    let mut c = Canvas::new(w, h);
    c.title(title);
    for (k, p) in panels.iter().enumerate() {
        let top = 50 + (k * ph) as i64;
        draw_panel(
            &mut c,
            p,
            (90, top + 28),
            (w as i64 - 30, top + ph as i64 - 48),
        );
    }
    c.save(path)
}

fn draw_panel(c: &mut Canvas, p: &Panel, (x0, y0): (i64, i64), (x1, y1): (i64, i64)) {
    c.text(x0, y0 - 22, &p.title, BLACK, 1);
    let pts = || {
        p.series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|q| q.0.is_finite() && q.1.is_finite())
    };
    let (mut xl, mut xh, mut yl, mut yh) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts() {
        xl = xl.min(x);
        xh = xh.max(x);
        yl = yl.min(y);
        yh = yh.max(y);
    }
    for l in &p.hlines {
        yl = yl.min(l.y);
        yh = yh.max(l.y);
    }
    if xl > xh {
        (xl, xh, yl, yh) = (0.0, 1.0, 0.0, 1.0);
    }
    if let Some((a, b)) = p.y_range {
        (yl, yh) = (a, b);
    }
    if xh - xl < 1e-12 {
        xh = xl + 1.0;
    }
    if yh - yl < 1e-12 {
        yl -= 0.5;
        yh += 0.5;
    }
    let pad = 0.05 * (yh - yl);
    let (yl, yh) = (yl - pad, yh + pad);
    let sx = |x: f64| x0 as f64 + (x - xl) / (xh - xl) * (x1 - x0) as f64;
    let sy = |y: f64| y1 as f64 - (y - yl) / (yh - yl) * (y1 - y0) as f64;
    let (xt, xs) = ticks_step(xl, xh);
    for t in xt {
        let x = sx(t);
        c.line((x, y0 as f64), (x, y1 as f64), GREY, false);
        let s = fmt_step(t, xs);
        c.text(
            x as i64 - Canvas::text_width(&s, 1) / 2,
            y1 + 6,
            &s,
            BLACK,
            1,
        );
    }
    let (yt, ys) = ticks_step(yl, yh);
    for t in yt {
        let y = sy(t);
        c.line((x0 as f64, y), (x1 as f64, y), GREY, false);
        let s = fmt_step(t, ys);
        c.text(
            x0 - 8 - Canvas::text_width(&s, 1),
            y as i64 - 4,
            &s,
            BLACK,
            1,
        );
    }
    c.line((x0 as f64, y0 as f64), (x0 as f64, y1 as f64), BLACK, false);
    c.line((x0 as f64, y1 as f64), (x1 as f64, y1 as f64), BLACK, false);
    c.text(
        (x0 + x1) / 2 - Canvas::text_width(&p.x_label, 1) / 2,
        y1 + 20,
        &p.x_label,
        BLACK,
        1,
    );
    c.text(4, y0 - 12, &p.y_label, BLACK, 1);
    for l in &p.hlines {
        let y = sy(l.y);
        let mut x = x0 as f64;
        while x < x1 as f64 {
            c.line((x, y), ((x + 4.0).min(x1 as f64), y), BLACK, false);
            x += 10.0;
        }
        c.text(
            x1 - Canvas::text_width(&l.label, 1) - 4,
            y as i64 - 12,
            &l.label,
            BLACK,
            1,
        );
    }
    for s in &p.series {
        let mut prev: Option<(f64, f64)> = None;
        let mut travelled = 0.0;
        for &(x, y) in &s.points {
            if !(x.is_finite() && y.is_finite()) {
                prev = None;
                continue;
            }
            let q = (sx(x), sy(y.clamp(yl, yh)));
            if s.markers {
                c.rect(
                    q.0 as i64 - 2,
                    q.1 as i64 - 2,
                    q.0 as i64 + 3,
                    q.1 as i64 + 3,
                    s.color,
                );
            }
            if let (Some(a), false) = (prev, s.markers) {
                let seg = ((q.0 - a.0).powi(2) + (q.1 - a.1).powi(2)).sqrt();
                if !s.dashed || (travelled % 12.0) < 7.0 {
                    c.line(a, q, s.color, true);
                }
                travelled += seg;
            }
            prev = Some(q);
        }
    }
    // Legend, top right.
    let mut ly = y0 + 4;
    for s in &p.series {
        let lw = Canvas::text_width(&s.label, 1);
        let lx = x1 - lw - 40;
        c.rect(lx - 4, ly - 2, x1 - 2, ly + 10, WHITE);
        if s.dashed {
            c.line(
                (lx as f64, ly as f64 + 4.0),
                (lx as f64 + 8.0, ly as f64 + 4.0),
                s.color,
                true,
            );
            c.line(
                (lx as f64 + 14.0, ly as f64 + 4.0),
                (lx as f64 + 22.0, ly as f64 + 4.0),
                s.color,
                true,
            );
        } else {
            c.rect(lx, ly + 2, lx + 22, ly + 6, s.color);
        }
        c.text(lx + 28, ly, &s.label, BLACK, 1);
        ly += 14;
    }
}

/// Viridis at `t` ∈ [0, 1] (five-stop linear interpolation).
fn viridis(t: f64) -> [u8; 3] {
    const STOPS: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = t.clamp(0.0, 1.0) * 4.0;
    let i = (t.floor() as usize).min(3);
    let f = t - i as f64;
    let mut c = [0u8; 3];
    for k in 0..3 {
        c[k] = (STOPS[i][k] + f * (STOPS[i + 1][k] - STOPS[i][k])).round() as u8;
    }
    c
}

/// A heatmap: `values[row][col]` for rows `y_ticks` (bottom to top) and columns `x_ticks`;
/// `None` cells are hatched grey and labelled `n/a`. Cells carry their value as text.
#[allow(clippy::too_many_arguments)]
pub fn heatmap(
    title: &str,
    x_label: &str,
    y_label: &str,
    x_ticks: &[f64],
    y_ticks: &[f64],
    values: &[Vec<Option<f64>>],
    fmt: &dyn Fn(f64) -> String,
    path: &Path,
) -> std::io::Result<()> {
    let (w, h) = (900usize, 700usize);
    let mut c = Canvas::new(w, h);
    c.title(title);
    let (x0, y0, x1, y1) = (110i64, 60i64, 760i64, 620i64);
    let (nx, ny) = (x_ticks.len().max(1), y_ticks.len().max(1));
    let finite: Vec<f64> = values
        .iter()
        .flatten()
        .flatten()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    let lo = finite.iter().copied().fold(f64::MAX, f64::min);
    let hi = finite.iter().copied().fold(f64::MIN, f64::max);
    let (lo, hi) = if finite.is_empty() {
        (0.0, 1.0)
    } else if hi - lo < 1e-12 {
        (lo - 0.5, hi + 0.5)
    } else {
        (lo, hi)
    };
    let cw = (x1 - x0) / nx as i64;
    let ch = (y1 - y0) / ny as i64;
    for (r, row) in values.iter().enumerate() {
        for (k, v) in row.iter().enumerate() {
            let cx = x0 + k as i64 * cw;
            let cy = y1 - (r as i64 + 1) * ch;
            match v.filter(|v| v.is_finite()) {
                Some(v) => {
                    let t = (v - lo) / (hi - lo);
                    let col = viridis(t);
                    c.rect(cx, cy, cx + cw, cy + ch, col);
                    let s = fmt(v);
                    let ink = if t > 0.6 { BLACK } else { WHITE };
                    c.text(
                        cx + cw / 2 - Canvas::text_width(&s, 2) / 2,
                        cy + ch / 2 - 8,
                        &s,
                        ink,
                        2,
                    );
                }
                None => {
                    c.rect(cx, cy, cx + cw, cy + ch, GREY);
                    // Diagonal hatching, clipped to the cell.
                    for y in cy..cy + ch {
                        for x in cx..cx + cw {
                            if (x - cx + y - cy) % 12 == 0 {
                                c.set(x, y, WHITE);
                            }
                        }
                    }
                    c.rect(cx, cy, cx + cw, cy, GREY);
                    let s = "n/a";
                    c.text(
                        cx + cw / 2 - Canvas::text_width(s, 2) / 2,
                        cy + ch / 2 - 8,
                        s,
                        BLACK,
                        2,
                    );
                }
            }
        }
    }
    for (k, t) in x_ticks.iter().enumerate() {
        let s = fmt_tick(*t);
        c.text(
            x0 + k as i64 * cw + cw / 2 - Canvas::text_width(&s, 1) / 2,
            y1 + 8,
            &s,
            BLACK,
            1,
        );
    }
    for (r, t) in y_ticks.iter().enumerate() {
        let s = fmt_tick(*t);
        c.text(
            x0 - 10 - Canvas::text_width(&s, 1),
            y1 - r as i64 * ch - ch / 2 - 4,
            &s,
            BLACK,
            1,
        );
    }
    c.text(
        (x0 + x1) / 2 - Canvas::text_width(x_label, 1) / 2,
        y1 + 28,
        x_label,
        BLACK,
        1,
    );
    c.text(10, y0 - 16, y_label, BLACK, 1);
    // Colour bar.
    let (bx0, bx1) = (790i64, 815i64);
    for y in y0..y1 {
        let t = (y1 - y) as f64 / (y1 - y0) as f64;
        c.rect(bx0, y, bx1, y + 1, viridis(t));
    }
    for (t, v) in [(0.0, lo), (0.5, 0.5 * (lo + hi)), (1.0, hi)] {
        let y = y1 - (t * (y1 - y0) as f64) as i64;
        c.text(bx1 + 6, y - 4, &fmt(v), BLACK, 1);
    }
    c.save(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_cover_the_range_with_round_steps() {
        let t = ticks(0.0, 1.0);
        assert_eq!(t.first().copied(), Some(0.0));
        assert!(t.len() >= 4 && t.len() <= 7, "{t:?}");
        let t = ticks(-0.013, 0.021);
        assert!(t.iter().all(|v| (-0.013..=0.021).contains(v)), "{t:?}");
        // Labels as precise as the step: 5.00, 5.05, 5.10 and not 5.0, 5.1, 5.1.
        let (t, s) = ticks_step(4.99, 5.12);
        let labels: Vec<String> = t.iter().map(|v| fmt_step(*v, s)).collect();
        assert_eq!(
            labels.len(),
            labels
                .iter()
                .collect::<std::collections::BTreeSet<_>>()
                .len(),
            "{labels:?}"
        );
        assert_eq!(fmt_step(0.25, 0.25), "0.25");
    }

    #[test]
    fn charts_are_valid_pngs() {
        let dir = std::env::temp_dir().join(format!("rvf-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let p = Panel {
            title: "x".into(),
            x_label: "t [s]".into(),
            y_label: "m".into(),
            series: vec![
                Series::line(
                    "a",
                    (0..100)
                        .map(|k| (k as f64, (k as f64 / 9.0).sin()))
                        .collect(),
                    COLORS[0],
                ),
                Series::dashed("b", vec![(0.0, 0.0), (99.0, 1.0)], COLORS[1]),
            ],
            hlines: vec![HLine {
                y: 0.5,
                label: "paper".into(),
            }],
            y_range: None,
        };
        let f = dir.join("l.png");
        line_chart("test", &[p.clone(), p], &f).expect("line chart");
        let h = dir.join("h.png");
        heatmap(
            "heat",
            "l [m]",
            "m_P [kg]",
            &[0.0, 0.5, 1.0],
            &[0.0, 0.2],
            &[
                vec![Some(0.01), Some(0.02), None],
                vec![Some(0.03), Some(f64::NAN), Some(0.05)],
            ],
            &|v| format!("{v:.3}"),
            &h,
        )
        .expect("heatmap");
        for f in [f, h] {
            let d = png::Decoder::new(std::fs::File::open(&f).expect("open"));
            let r = d.read_info().expect("a PNG");
            assert!(r.info().width >= 900);
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
