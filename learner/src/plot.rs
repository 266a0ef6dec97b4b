//! The learning-curve PNG (`<run>/learning_curve.png`): episodic return and payload RMSE
//! against environment steps, read back from `metrics.csv` and drawn with
//! [`roverfly_common::plot`].

use std::path::Path;

use roverfly_common::plot::{self, Panel, Series, COLORS};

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

/// The running mean of `pts` over a window of `pts.len() / 50` points.
fn smoothed(pts: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let k = (pts.len() / 50).max(1);
    (0..pts.len())
        .map(|i| {
            let lo = i.saturating_sub(k - 1);
            let m = pts[lo..=i].iter().map(|p| p.1).sum::<f64>() / (i - lo + 1) as f64;
            (pts[i].0, m)
        })
        .collect()
}

/// The raw series in grey with its running mean in colour on top.
fn raw_and_mean(label: &str, pts: Vec<(f64, f64)>, color: [u8; 3]) -> Vec<Series> {
    let mean = smoothed(&pts);
    vec![
        Series::line(format!("{label} (per update)"), pts, [200, 200, 200]),
        Series::line(format!("{label} (running mean)"), mean, color),
    ]
}

/// Draws `<run>/learning_curve.png` from `<run>/metrics.csv`: the episodic return, and the
/// payload RMSE of the training episodes with the deterministic evaluation's on top.
pub fn learning_curve(run_dir: &Path) -> std::io::Result<()> {
    let csv = std::fs::read_to_string(run_dir.join("metrics.csv"))?;
    let ret = series(&csv, "charts/episodic_return");
    let mut rmse = raw_and_mean("training", series(&csv, "charts/payload_rmse"), COLORS[1]);
    let eval = series(&csv, "eval/payload_rmse");
    if !eval.is_empty() {
        let mut e = Series::line("evaluation (deterministic)", eval, COLORS[2]);
        e.markers = true;
        rmse.push(e);
    }
    let panels = [
        Panel {
            title: "episodic return".into(),
            x_label: "env steps".into(),
            y_label: "return".into(),
            series: raw_and_mean("return", ret, COLORS[0]),
            ..Panel::default()
        },
        Panel {
            title: "payload RMSE [m]".into(),
            x_label: "env steps".into(),
            y_label: "RMSE [m]".into(),
            series: rmse,
            ..Panel::default()
        },
    ];
    let name = run_dir
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    plot::line_chart(
        &format!("{name}: learning curve"),
        &panels,
        &run_dir.join("learning_curve.png"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_series_and_draws_a_png() {
        let dir = std::env::temp_dir().join(format!("rvf-curve-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let mut csv = String::from("step,wall_time,tag,value\n");
        for k in 0..100 {
            csv += &format!("{},0,charts/episodic_return,{}\n", k * 1000, k as f64);
            csv += &format!(
                "{},0,charts/payload_rmse,{}\n",
                k * 1000,
                0.3 / (1.0 + k as f64)
            );
        }
        csv += "50000,0,eval/payload_rmse,0.05\n";
        std::fs::write(dir.join("metrics.csv"), &csv).expect("write");
        assert_eq!(series(&csv, "eval/payload_rmse"), vec![(50000.0, 0.05)]);
        assert_eq!(series(&csv, "charts/episodic_return").len(), 100);
        let s = smoothed(&[(0.0, 1.0), (1.0, 3.0)]);
        assert_eq!(s, vec![(0.0, 1.0), (1.0, 3.0)]);
        learning_curve(&dir).expect("draws");
        let png = std::fs::read(dir.join("learning_curve.png")).expect("png");
        assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));
        std::fs::remove_dir_all(&dir).ok();
    }
}
