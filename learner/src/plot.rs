//! The learning-curve PNG (`<run>/learning_curve.png`): episodic return and payload RMSE
//! against environment steps, read back from `metrics.csv`. A small self-contained raster
//! plotter (indexed-colour PNG, stored deflate) keeps a plotting stack out of the build.

use std::path::Path;

const W: usize = 900;
const H: usize = 600;
/// Palette: white, black, grey, blue, red.
const PALETTE: [[u8; 3]; 5] = [
    [255, 255, 255],
    [0, 0, 0],
    [200, 200, 200],
    [31, 119, 180],
    [214, 39, 40],
];

/// 3×5 glyphs for the tick labels (bit 2 is the left column).
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'k' => [4, 5, 6, 5, 5],
        'M' => [5, 7, 7, 5, 5],
        'm' => [0, 0, 7, 7, 5],
        'e' => [7, 5, 7, 4, 7],
        'R' => [6, 5, 6, 5, 5],
        'S' => [7, 4, 7, 1, 7],
        'E' => [7, 4, 7, 4, 7],
        't' => [2, 7, 2, 2, 3],
        'r' => [0, 6, 5, 4, 4],
        'n' => [0, 6, 5, 5, 5],
        'u' => [0, 5, 5, 5, 7],
        ' ' => [0; 5],
        _ => return None,
    })
}

struct Canvas {
    px: Vec<u8>,
}

impl Canvas {
    fn set(&mut self, x: i64, y: i64, c: u8) {
        if x >= 0 && y >= 0 && (x as usize) < W && (y as usize) < H {
            self.px[y as usize * W + x as usize] = c;
        }
    }

    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: u8) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let (x, y) = (x0 + t * (x1 - x0), y0 + t * (y1 - y0));
            self.set(x.round() as i64, y.round() as i64, c);
            self.set(x.round() as i64, y.round() as i64 + 1, c);
        }
    }

    fn text(&mut self, x: i64, y: i64, s: &str, c: u8) {
        let scale = 2;
        for (k, ch) in s.chars().enumerate() {
            let Some(g) = glyph(ch) else { continue };
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                self.set(
                                    x + (k as i64 * 4 + col) * scale + dx,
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
}

fn short(v: f64) -> String {
    let a = v.abs();
    if a >= 1e6 {
        format!("{:.1}M", v / 1e6)
    } else if a >= 1e4 {
        format!("{:.0}k", v / 1e3)
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.3}")
    }
}

/// Draws one panel with series `pts` in `[top, top + h)`.
fn panel(
    cv: &mut Canvas,
    top: usize,
    h: usize,
    label: &str,
    pts: &[(f64, f64)],
    color: u8,
    x_range: (f64, f64),
) {
    let (l, r) = (70.0, (W - 20) as f64);
    let (t, b) = (top as f64 + 25.0, (top + h) as f64 - 30.0);
    cv.line((l, t), (l, b), 1);
    cv.line((l, b), (r, b), 1);
    cv.text(l as i64 + 10, top as i64 + 5, label, 1);
    if pts.is_empty() {
        return;
    }
    let (mut y0, mut y1) = pts
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    if y1 - y0 < 1e-12 {
        y0 -= 0.5;
        y1 += 0.5;
    }
    let (x0, x1) = x_range;
    let sx = |x: f64| l + (x - x0) / (x1 - x0).max(1e-12) * (r - l);
    let sy = |y: f64| b - (y - y0) / (y1 - y0) * (b - t);
    for k in 1..4 {
        let y = t + (b - t) * f64::from(k) / 4.0;
        cv.line((l + 1.0, y), (r, y), 2);
    }
    cv.text(5, t as i64, &short(y1), 1);
    cv.text(5, b as i64 - 10, &short(y0), 1);
    cv.text(l as i64, b as i64 + 8, if x0 == 0.0 { "0" } else { "" }, 1);
    cv.text(r as i64 - 60, b as i64 + 8, &short(x1), 1);
    // The raw series in grey, its running mean (window n/50) in colour on top.
    for w in pts.windows(2) {
        cv.line((sx(w[0].0), sy(w[0].1)), (sx(w[1].0), sy(w[1].1)), 2);
    }
    let k = (pts.len() / 50).max(1);
    let smooth: Vec<(f64, f64)> = (0..pts.len())
        .map(|i| {
            let lo = i.saturating_sub(k - 1);
            let m = pts[lo..=i].iter().map(|p| p.1).sum::<f64>() / (i - lo + 1) as f64;
            (pts[i].0, m)
        })
        .collect();
    for w in smooth.windows(2) {
        cv.line((sx(w[0].0), sy(w[0].1)), (sx(w[1].0), sy(w[1].1)), color);
    }
}

fn crc32(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let mut c = kind.to_vec();
    c.extend_from_slice(data);
    out.extend_from_slice(&c);
    out.extend_from_slice(&crc32(&c).to_be_bytes());
}

/// An indexed-colour PNG with stored (uncompressed) deflate blocks.
fn png(px: &[u8]) -> Vec<u8> {
    let mut raw = Vec::with_capacity(H * (W + 1));
    for row in px.chunks(W) {
        raw.push(0);
        raw.extend_from_slice(row);
    }
    let mut z = vec![0x78, 0x01];
    for (i, block) in raw.chunks(65_535).enumerate() {
        let last = (i + 1) * 65_535 >= raw.len();
        z.push(u8::from(last));
        let n = block.len() as u16;
        z.extend_from_slice(&n.to_le_bytes());
        z.extend_from_slice(&(!n).to_le_bytes());
        z.extend_from_slice(block);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &x in &raw {
        a = (a + u32::from(x)) % 65_521;
        b = (b + a) % 65_521;
    }
    z.extend_from_slice(&((b << 16) | a).to_be_bytes());
    let mut out = vec![0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&(W as u32).to_be_bytes());
    ihdr.extend_from_slice(&(H as u32).to_be_bytes());
    ihdr.extend_from_slice(&[8, 3, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    let plte: Vec<u8> = PALETTE.iter().flatten().copied().collect();
    chunk(&mut out, b"PLTE", &plte);
    chunk(&mut out, b"IDAT", &z);
    chunk(&mut out, b"IEND", &[]);
    out
}

/// Reads `tag`'s (step, value) series from a metrics CSV.
pub fn series(csv: &str, tag: &str) -> Vec<(f64, f64)> {
    csv.lines()
        .skip(1)
        .filter_map(|l| {
            let mut f = l.split(',');
            let step: f64 = f.next()?.parse().ok()?;
            let _wall = f.next()?;
            let t = f.next()?;
            let v: f64 = f.next()?.parse().ok()?;
            (t == tag && v.is_finite()).then_some((step, v))
        })
        .collect()
}

/// Draws `<run>/learning_curve.png` from `<run>/metrics.csv`.
pub fn learning_curve(run_dir: &Path) -> std::io::Result<()> {
    let csv = std::fs::read_to_string(run_dir.join("metrics.csv"))?;
    let ret = series(&csv, "charts/episodic_return");
    let rmse = series(&csv, "charts/payload_rmse");
    let x1 = ret.iter().chain(&rmse).map(|p| p.0).fold(1.0, f64::max);
    let mut cv = Canvas { px: vec![0; W * H] };
    panel(&mut cv, 0, H / 2, "return", &ret, 3, (0.0, x1));
    panel(&mut cv, H / 2, H / 2, "RMSE m", &rmse, 4, (0.0, x1));
    std::fs::write(run_dir.join("learning_curve.png"), png(&cv.px))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_has_valid_framing() {
        let px = vec![1u8; W * H];
        let p = png(&px);
        assert_eq!(&p[..8], &[0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a]);
        assert_eq!(&p[12..16], b"IHDR");
        assert_eq!(crc32(b"IEND"), 0xAE42_6082);
        assert!(p.ends_with(&[0xAE, 0x42, 0x60, 0x82]));
    }
}
