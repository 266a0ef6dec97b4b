//! The evaluation's outputs: `results.json` (every figure), CSV tables, PNG plots and a
//! Markdown report that sets the figures beside the paper's.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use serde::Serialize;

use crate::metrics;
use crate::policy::Provenance;
use crate::protocol::{Evaluation, Summary, CONDITIONS, SETTLING_EPS, SETTLING_TAU};
use roverfly_common::plot::{self, HLine, Panel, Series, COLORS};

/// The paper's headline tracking RMSE (x, y, z, total), m: no payload, then l = 1 m,
/// m_P = 0.2 kg ("Results", tracking).
pub const PAPER_TRACKING: [(&str, [f64; 3], f64); 2] = [
    ("no_payload", [0.008, 0.010, 0.008], 0.016),
    ("payload", [0.024, 0.010, 0.006], 0.034),
];
/// The paper's T_s / T_n range over the grid.
pub const PAPER_SETTLING_RATIO: (f64, f64) = (1.0, 1.3);
/// The paper's history ablation (Table "Effect of I/O history length"): (configuration, H,
/// x, y, z, total), m.
pub const PAPER_ABLATION: [(&str, usize, [f64; 3], f64); 8] = [
    ("no_payload", 0, [0.011, 0.014, 0.010], 0.021),
    ("no_payload", 1, [0.010, 0.012, 0.009], 0.018),
    ("no_payload", 5, [0.008, 0.010, 0.008], 0.016),
    ("no_payload", 10, [0.007, 0.006, 0.003], 0.010),
    ("payload", 0, [0.051, 0.047, 0.031], 0.075),
    ("payload", 1, [0.049, 0.043, 0.029], 0.072),
    ("payload", 5, [0.045, 0.041, 0.025], 0.066),
    ("payload", 10, [0.038, 0.032, 0.020], 0.054),
];

fn cm(v: f64) -> String {
    if v.is_finite() {
        format!("{:.2}", v * 100.0)
    } else {
        "n/a".to_owned()
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.filter(|x| x.is_finite())
        .map_or_else(|| "n/a".to_owned(), |x| format!("{x:.digits$}"))
}

fn failures_text(s: &Summary) -> String {
    if s.failures.is_empty() {
        "none".to_owned()
    } else {
        s.failures
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// Everything `results.json` holds.
#[derive(Debug, Serialize)]
struct Results<'a> {
    format: &'static str,
    generated: String,
    command: &'a str,
    policy: &'a Provenance,
    evaluation: &'a Evaluation,
}

fn write(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("cannot write `{}`", path.display()))
}

/// The current UTC time, RFC 3339 (from the system clock, no time-zone database).
pub fn now_utc() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

fn csv_opt(v: Option<f64>) -> String {
    v.map_or_else(String::new, |x| format!("{x}"))
}

fn summaries_csv(rows: &[&Summary]) -> String {
    let mut s = String::from(
        "suite,mass,length,seed,first_stream,episodes,completed,failures,rmse_x,rmse_y,rmse_z,rmse,rmse_std,rmse_completed,rmse_max,settled,settling_time,natural_period,settling_ratio,settling_ratio_median,steady_state_error,rmse_after_start,steady_state_bias,body_rate_rms,action_change\n",
    );
    for r in rows {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.suite,
            r.mass,
            r.length,
            r.seed,
            r.first_stream,
            r.episodes,
            r.completed,
            r.failures.values().sum::<usize>(),
            r.rmse_axes[0],
            r.rmse_axes[1],
            r.rmse_axes[2],
            r.rmse,
            r.rmse_std,
            csv_opt(r.rmse_completed),
            r.rmse_max,
            r.settled.map_or_else(String::new, |v| v.to_string()),
            csv_opt(r.settling_time),
            csv_opt(r.natural_period),
            csv_opt(r.settling_ratio),
            csv_opt(r.settling_ratio_median),
            csv_opt(r.steady_state_error),
            csv_opt(r.rmse_after_start),
            csv_opt(r.steady_state_bias),
            csv_opt(r.body_rate_rms),
            csv_opt(r.action_change),
        );
    }
    s
}

fn episodes_csv(ev: &Evaluation) -> String {
    let mut s = String::from(
        "suite,seed,stream,mass,length,steps,end,return,rmse_x,rmse_y,rmse_z,rmse,settling_time,natural_period,settling_ratio,steady_state_error,end_time,rmse_after_start,offset_x,offset_y,offset_z,body_rate_rms,action_change\n",
    );
    for e in &ev.episodes {
        let offset = |i: usize| csv_opt(e.steady_state_offset.map(|o| o[i]));
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            e.suite,
            e.seed,
            e.stream,
            e.mass,
            e.length,
            e.steps,
            e.end,
            e.episode_return,
            e.rmse_axes[0],
            e.rmse_axes[1],
            e.rmse_axes[2],
            e.rmse,
            csv_opt(e.settling_time),
            csv_opt(e.natural_period),
            csv_opt(e.settling_ratio),
            csv_opt(e.steady_state_error),
            e.end_time,
            csv_opt(e.rmse_after_start),
            offset(0),
            offset(1),
            offset(2),
            csv_opt(e.body_rate_rms),
            csv_opt(e.action_change),
        );
    }
    s
}

/// Grid values `[mass][length]` of `f` over `cells`.
fn grid_values(
    ev: &Evaluation,
    cells: &[Summary],
    f: impl Fn(&Summary) -> Option<f64>,
) -> Vec<Vec<Option<f64>>> {
    let p = &ev.protocol;
    p.grid_mass
        .iter()
        .map(|&m| {
            p.grid_length
                .iter()
                .map(|&l| {
                    cells
                        .iter()
                        .find(|c| (c.mass - m).abs() < 1e-12 && (c.length - l).abs() < 1e-12)
                        .and_then(&f)
                })
                .collect()
        })
        .collect()
}

fn file_name(f: &Path) -> String {
    f.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn plots(dir: &Path, ev: &Evaluation, label: &str) -> Result<Vec<String>> {
    let mut files = Vec::new();
    let io = |f: &Path| format!("cannot write the plot `{}`", f.display());
    // Tracking: payload x/y/z against the reference, one chart per condition (first trace).
    for suite in ["tracking", "impulses"] {
        for c in CONDITIONS {
            let name = format!("{suite}/{}", c.name);
            let Some(t) = ev.traces.iter().find(|t| t.suite == name) else {
                continue;
            };
            let dt = t.trace.dt;
            let panels: Vec<Panel> = ["x", "y", "z"]
                .iter()
                .enumerate()
                .map(|(i, ax)| Panel {
                    title: format!("payload {ax}"),
                    x_label: "t [s]".into(),
                    y_label: format!("{ax}_P [m]"),
                    series: vec![
                        Series::line(
                            "payload",
                            t.trace
                                .payload
                                .iter()
                                .enumerate()
                                .map(|(k, p)| (k as f64 * dt, p[i]))
                                .collect(),
                            COLORS[0],
                        ),
                        Series::dashed(
                            "reference",
                            t.trace
                                .reference
                                .iter()
                                .enumerate()
                                .map(|(k, p)| (k as f64 * dt, p[i]))
                                .collect(),
                            COLORS[1],
                        ),
                    ],
                    ..Panel::default()
                })
                .collect();
            let f = dir.join(format!("{suite}_{}.png", c.name));
            plot::line_chart(
                &format!(
                    "{label}: {suite}, m_P {} kg, l {} m (stream {})",
                    t.mass, t.length, t.stream
                ),
                &panels,
                &f,
            )
            .with_context(|| io(&f))?;
            files.push(file_name(&f));
        }
    }
    // Hover: e_x, e_y, e_z of the traced episodes, one chart per condition.
    for c in CONDITIONS {
        let name = format!("hover/{}", c.name);
        let traced: Vec<_> = ev.traces.iter().filter(|t| t.suite == name).collect();
        if traced.is_empty() {
            continue;
        }
        let panels: Vec<Panel> = ["x", "y", "z"]
            .iter()
            .enumerate()
            .map(|(i, ax)| Panel {
                title: format!("payload error e_{ax}"),
                x_label: "t [s]".into(),
                y_label: format!("e_{ax} [m]"),
                series: traced
                    .iter()
                    .enumerate()
                    .map(|(k, t)| {
                        Series::line(
                            format!("stream {}", t.stream),
                            t.error_axes
                                .iter()
                                .enumerate()
                                .map(|(j, e)| (j as f64 * t.trace.dt, e[i]))
                                .collect(),
                            COLORS[k % COLORS.len()],
                        )
                    })
                    .collect(),
                hlines: vec![
                    HLine {
                        y: ev.protocol.settling_eps,
                        label: "+eps".into(),
                    },
                    HLine {
                        y: -ev.protocol.settling_eps,
                        label: "-eps".into(),
                    },
                ],
                y_range: None,
            })
            .collect();
        let f = dir.join(format!("hover_{}.png", c.name));
        plot::line_chart(
            &format!(
                "{label}: hover from the initial perturbation, m_P {} kg, l {} m",
                c.mass, c.length
            ),
            &panels,
            &f,
        )
        .with_context(|| io(&f))?;
        files.push(file_name(&f));
    }
    if !ev.grid_tracking.is_empty() {
        let p = &ev.protocol;
        let f = dir.join("heatmap_rmse.png");
        plot::heatmap(
            &format!("{label}: payload RMSE [cm], tracking"),
            "cable length l [m]",
            "payload mass m_P [kg]",
            &p.grid_length,
            &p.grid_mass,
            &grid_values(ev, &ev.grid_tracking, |s| Some(s.rmse)),
            &|v| format!("{:.1}", v * 100.0),
            &f,
        )
        .with_context(|| io(&f))?;
        files.push(file_name(&f));
        let f = dir.join("heatmap_settling.png");
        plot::heatmap(
            &format!("{label}: T_s / T_n, hover"),
            "cable length l [m]",
            "payload mass m_P [kg]",
            &p.grid_length,
            &p.grid_mass,
            &grid_values(ev, &ev.grid_hover, |s| s.settling_ratio),
            &|v| format!("{v:.2}"),
            &f,
        )
        .with_context(|| io(&f))?;
        files.push(file_name(&f));
    }
    Ok(files)
}

fn ratio_text(ours: f64, paper: f64) -> String {
    if !ours.is_finite() {
        return "no figure".to_owned();
    }
    let r = ours / paper;
    if (0.8..=1.25).contains(&r) {
        format!("matches the paper ({r:.2}x)")
    } else if r < 1.0 {
        format!("better than the paper ({r:.2}x)")
    } else {
        format!("{r:.1}x the paper's")
    }
}

/// One sentence per comparison with the paper.
fn verdicts(ev: &Evaluation) -> Vec<String> {
    let mut v = Vec::new();
    for t in ev
        .tracking
        .iter()
        .filter(|t| t.suite.starts_with("tracking/"))
    {
        let cond = t.suite.trim_start_matches("tracking/");
        if let Some(p) = PAPER_TRACKING.iter().find(|p| p.0 == cond) {
            v.push(format!(
                "Tracking, {cond} (m_P {} kg, l {} m): total RMSE {} cm against the paper's {} cm: {}; {} of {} episodes completed.",
                t.mass,
                t.length,
                cm(t.rmse),
                cm(p.2),
                ratio_text(t.rmse, p.2),
                t.completed,
                t.episodes
            ));
        }
    }
    for t in ev
        .tracking
        .iter()
        .filter(|t| t.suite.starts_with("impulses/"))
    {
        let clean = ev
            .tracking
            .iter()
            .find(|c| c.suite == t.suite.replace("impulses/", "tracking/"));
        v.push(format!(
            "Under impulses, {}: {} cm{}, {} of {} completed (the paper shows recovery, without a figure).",
            t.suite.trim_start_matches("impulses/"),
            cm(t.rmse),
            clean.map_or_else(String::new, |c| format!(" (clean: {} cm)", cm(c.rmse))),
            t.completed,
            t.episodes
        ));
    }
    for h in &ev.hover {
        let settled = h.settled.unwrap_or(0);
        let ratio = h.settling_ratio.map_or_else(
            || "no T_s/T_n (no cable, or nothing settled)".to_owned(),
            |r| {
                let (lo, hi) = PAPER_SETTLING_RATIO;
                let where_ = if r < lo {
                    "faster than"
                } else if r <= hi {
                    "inside"
                } else {
                    "slower than"
                };
                format!("T_s/T_n {r:.2}, {where_} the paper's {lo}-{hi}")
            },
        );
        v.push(format!(
            "Hover, {}: {settled} of {} episodes settle within {} m; {ratio}; e_ss {} cm (the paper: close to 0), of which a steady bias of {} cm.",
            h.suite.trim_start_matches("hover/"),
            h.episodes,
            ev.protocol.settling_eps,
            h.steady_state_error.map_or_else(|| "n/a".to_owned(), cm),
            h.steady_state_bias.map_or_else(|| "n/a".to_owned(), cm)
        ));
    }
    let n_fail: usize = ev.failures.values().sum();
    v.push(format!(
        "{n_fail} of {} episodes ended early (the paper reports no failures).",
        ev.episodes.len()
    ));
    v
}

fn markdown(prov: &Provenance, ev: &Evaluation, command: &str, files: &[String]) -> String {
    let p = &ev.protocol;
    let mut s = String::new();
    let _ = writeln!(s, "# RoVerFly evaluation: `{}`\n", prov.source);
    let _ = writeln!(
        s,
        "- Policy: {} ({}), version {}, {} env steps, H = {}, {} observation entries, config hash {}.",
        prov.source,
        prov.kind,
        prov.version.map_or_else(|| "n/a".to_owned(), |v| v.to_string()),
        prov.env_steps.map_or_else(|| "n/a".to_owned(), |v| v.to_string()),
        prov.history,
        prov.obs_dim,
        prov.config_hash.as_deref().unwrap_or("n/a"),
    );
    let _ = writeln!(
        s,
        "- Deterministic policy (the Gaussian mean) with the snapshot's frozen normaliser."
    );
    let _ = writeln!(s, "- Generated {} by `{command}`.", now_utc());
    let _ = writeln!(
        s,
        "- Episodes: seed {} (disjoint from the training seeds {:?}). Each suite has its own fixed block of streams \
         (listed below; impulses fly the clean tracking suite's references), so the same suite with the same seed and \
         episode count gives the same episodes bitwise, whatever else runs. Tracking episodes are {}, hover episodes {} s; \
         hover figures count completed episodes only.",
        p.seed,
        prov.training_seeds,
        p.tracking_seconds.map_or_else(|| "the environment's length".to_owned(), |t| format!("{t} s")),
        p.hover_seconds
    );
    let _ = writeln!(s, "- Every figure is in `results.json` and the CSV files; `episodes.csv` has every episode.\n");
    let _ = writeln!(s, "## Against the paper\n");
    for line in verdicts(ev) {
        let _ = writeln!(s, "- {line}");
    }
    let _ = writeln!(s);

    if !ev.tracking.is_empty() {
        let _ = writeln!(s, "## Tracking unseen references\n");
        let _ = writeln!(
            s,
            "Payload RMSE in cm, mean over episodes (total = sqrt(mean ||e||^2), the paper's time-averaged norm).\n"
        );
        let _ = writeln!(s, "| suite | m_P [kg] | l [m] | streams (first + count) | completed | x | y | z | total | completed only | completed, after the initial hover | paper total | |");
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|---|");
        for t in &ev.tracking {
            let cond = t.suite.split('/').nth(1).unwrap_or("");
            let paper = PAPER_TRACKING.iter().find(|p| p.0 == cond);
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} + {} | {}/{} | {} | {} | {} | **{}** ± {} | {} | {} | {} | {} |",
                t.suite,
                t.mass,
                t.length,
                t.first_stream,
                t.episodes,
                t.completed,
                t.episodes,
                cm(t.rmse_axes[0]),
                cm(t.rmse_axes[1]),
                cm(t.rmse_axes[2]),
                cm(t.rmse),
                cm(t.rmse_std),
                t.rmse_completed.map_or_else(|| "n/a".to_owned(), cm),
                t.rmse_after_start.map_or_else(|| "n/a".to_owned(), cm),
                paper.map_or_else(|| "n/a".to_owned(), |p| cm(p.2)),
                paper.map_or_else(String::new, |p| ratio_text(t.rmse, p.2)),
            );
        }
        let _ = writeln!(
            s,
            "\nThe paper (clean tracking): no payload x 0.8, y 1.0, z 0.8, total 1.6 cm; l = 1 m, m_P = 0.2 kg: \
             x 2.4, y 1.0, z 0.6, total 3.4 cm. Its payload total is not the norm of its own axes (that is 2.7 cm), \
             and its no-payload axes give 1.5 cm; it does not say how episodes that fail are counted. Here a failed \
             episode's RMSE is over the steps it flew and the failures are listed.\n"
        );
    }
    if !ev.hover.is_empty() {
        let _ = writeln!(s, "## Hover stabilisation\n");
        let _ = writeln!(
            s,
            "From the initial perturbation; T_s = first t with |e| <= {} m over [t, t + {} s]{}; e_ss = mean |e| over the last 0.5 s; \
             T_n = 2 pi sqrt(l/g) with the episode's effective cable (none without a payload, so T_s/T_n is n/a there).\n",
            p.settling_eps,
            p.settling_tau,
            if (p.settling_eps, p.settling_tau) == (SETTLING_EPS, SETTLING_TAU) { " (the paper's)" } else { " (the paper uses 0.01 m, 0.5 s)" }
        );
        let _ = writeln!(s, "| suite | streams (first + count) | settled (of completed) | T_s [s] | T_n [s] | T_s/T_n mean | median | e_ss [cm] | failures |");
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
        for h in &ev.hover {
            let _ = writeln!(
                s,
                "| {} | {} + {} | {}/{} | {} | {} | {} | {} | {} | {} |",
                h.suite,
                h.first_stream,
                h.episodes,
                h.settled.unwrap_or(0),
                h.episodes,
                opt(h.settling_time, 2),
                opt(h.natural_period, 2),
                opt(h.settling_ratio, 2),
                opt(h.settling_ratio_median, 2),
                h.steady_state_error.map_or_else(|| "n/a".to_owned(), cm),
                failures_text(h),
            );
        }
        let _ = writeln!(
            s,
            "\nThe paper: T_s/T_n of {}-{} over most of the grid, T_s about one natural period (2.0 s) at l = 1 m, e_ss close to 0.\n",
            PAPER_SETTLING_RATIO.0, PAPER_SETTLING_RATIO.1
        );
    }
    if !ev.tracking.is_empty() || !ev.hover.is_empty() {
        let _ = writeln!(s, "## Smoothness\n");
        let _ = writeln!(
            s,
            "How hard the airframe works while it holds or tracks the payload: the RMS body-rate norm ||Omega|| and the \
             mean change of the raw action from one policy step to the next (actions in [-1, 1] per entry), over completed \
             episodes after the start segment (the environment's `task.hover_start`, 5 s by default). The paper reports \
             neither; a policy that chatters here can hold the payload well in simulation and still shake a real airframe.\n"
        );
        let _ = writeln!(
            s,
            "| suite | completed | body-rate RMS [rad/s] | mean action change |"
        );
        let _ = writeln!(s, "|---|---|---|---|");
        for g in ev.tracking.iter().chain(&ev.hover) {
            let _ = writeln!(
                s,
                "| {} | {}/{} | {} | {} |",
                g.suite,
                g.completed,
                g.episodes,
                opt(g.body_rate_rms, 2),
                opt(g.action_change, 3),
            );
        }
        let _ = writeln!(s);
    }
    if !ev.grid_tracking.is_empty() {
        let _ = writeln!(s, "## The (m_P, l) grid\n");
        let _ = writeln!(
            s,
            "{} tracking and {} hover episodes per cell. Without a payload (m_P = 0) there is no cable to swing, whatever l \
             says: that row flies the bare quadrotor, and its T_s/T_n is n/a.\n",
            p.grid_episodes, p.grid_episodes
        );
        for (title, cells, f) in [
            (
                "Tracking payload RMSE [cm] (failures in brackets)",
                &ev.grid_tracking,
                0,
            ),
            (
                "Hover T_s/T_n, mean over settled episodes (settled/episodes)",
                &ev.grid_hover,
                1,
            ),
        ] {
            let _ = writeln!(s, "{title}:\n");
            let _ = write!(s, "| m_P \\ l |");
            for l in &p.grid_length {
                let _ = write!(s, " {l} |");
            }
            let _ = writeln!(s);
            let _ = writeln!(s, "|---|{}", "---|".repeat(p.grid_length.len()));
            for &m in &p.grid_mass {
                let _ = write!(s, "| {m} |");
                for &l in &p.grid_length {
                    let c = cells
                        .iter()
                        .find(|c| (c.mass - m).abs() < 1e-12 && (c.length - l).abs() < 1e-12);
                    let txt = match (c, f) {
                        (Some(c), 0) => {
                            let nf = c.failures.values().sum::<usize>();
                            if nf > 0 {
                                format!("{} ({nf})", cm(c.rmse))
                            } else {
                                cm(c.rmse)
                            }
                        }
                        (Some(c), _) => format!(
                            "{} ({}/{})",
                            opt(c.settling_ratio, 2),
                            c.settled.unwrap_or(0),
                            c.episodes
                        ),
                        (None, _) => "n/a".to_owned(),
                    };
                    let _ = write!(s, " {txt} |");
                }
                let _ = writeln!(s);
            }
            let _ = writeln!(s);
        }
        let ratios: Vec<f64> = ev
            .grid_hover
            .iter()
            .filter_map(|c| c.settling_ratio)
            .collect();
        if let (Some(med), Some((lo, hi))) = (
            metrics::median(&ratios),
            ratios
                .iter()
                .copied()
                .fold(None, |acc: Option<(f64, f64)>, x| {
                    Some(acc.map_or((x, x), |(a, b)| (a.min(x), b.max(x))))
                }),
        ) {
            let inside = ratios
                .iter()
                .filter(|r| (PAPER_SETTLING_RATIO.0..=PAPER_SETTLING_RATIO.1).contains(*r))
                .count();
            let _ = writeln!(
                s,
                "Grid T_s/T_n: median {med:.2}, range {lo:.2}-{hi:.2}; {inside} of {} cells with a cable inside the paper's {}-{}.\n",
                ratios.len(),
                PAPER_SETTLING_RATIO.0,
                PAPER_SETTLING_RATIO.1
            );
        }
    }
    let _ = writeln!(s, "## Failures by cause (all episodes)\n");
    if ev.failures.is_empty() {
        let _ = writeln!(
            s,
            "None of the {} episodes ended early.\n",
            ev.episodes.len()
        );
    } else {
        let _ = writeln!(s, "| cause | episodes |\n|---|---|");
        for (k, v) in &ev.failures {
            let _ = writeln!(s, "| {k} | {v} |");
        }
        let _ = writeln!(s, "\nOf {} episodes.\n", ev.episodes.len());
        failures_by_time(&mut s, ev);
    }
    if !files.is_empty() {
        let _ = writeln!(s, "## Plots\n");
        for f in files {
            let _ = writeln!(s, "![{f}]({f})\n");
        }
    }
    s
}

/// Failure times in these bins, s: the first second is where the initial perturbation acts.
const FAILURE_BINS: [(f64, f64); 4] = [(0.0, 0.5), (0.5, 1.0), (1.0, 5.0), (5.0, f64::INFINITY)];

/// When episodes failed, per suite: counts by time bin and the earliest and latest failure.
fn failures_by_time(s: &mut String, ev: &Evaluation) {
    let _ = writeln!(s, "## Failures by time\n");
    let _ = writeln!(
        s,
        "| suite | failed | < 0.5 s | 0.5-1 s | 1-5 s | >= 5 s | earliest [s] | latest [s] |\n|---|---|---|---|---|---|---|---|"
    );
    let mut suites: Vec<&str> = Vec::new();
    for e in &ev.episodes {
        if !suites.contains(&e.suite.as_str()) {
            suites.push(&e.suite);
        }
    }
    for suite in suites {
        let times: Vec<f64> = ev
            .episodes
            .iter()
            .filter(|e| e.suite == suite && e.end != "truncated")
            .map(|e| e.end_time)
            .collect();
        if times.is_empty() {
            continue;
        }
        let bins: Vec<String> = FAILURE_BINS
            .iter()
            .map(|(lo, hi)| {
                times
                    .iter()
                    .filter(|t| **t >= *lo && **t < *hi)
                    .count()
                    .to_string()
            })
            .collect();
        let lo = times.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = times.iter().copied().fold(0.0, f64::max);
        let total = ev.episodes.iter().filter(|e| e.suite == suite).count();
        let _ = writeln!(
            s,
            "| {suite} | {}/{total} | {} | {lo:.2} | {hi:.2} |",
            times.len(),
            bins.join(" | ")
        );
    }
    let _ = writeln!(s);
}

/// Writes one policy's evaluation into `dir`: `results.json`, `summary.csv`, `grid.csv`,
/// `episodes.csv`, the plots and `report.md`. Returns the report's path.
pub fn write_evaluation(
    dir: &Path,
    prov: &Provenance,
    ev: &Evaluation,
    command: &str,
) -> Result<std::path::PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create `{}`", dir.display()))?;
    let label = Path::new(&prov.source)
        .file_name()
        .map_or_else(|| prov.source.clone(), |n| n.to_string_lossy().into_owned());
    let json = serde_json::to_string_pretty(&Results {
        format: "roverfly-eval/1",
        generated: now_utc(),
        command,
        policy: prov,
        evaluation: ev,
    })?;
    write(&dir.join("results.json"), &json)?;
    let main: Vec<&Summary> = ev.tracking.iter().chain(&ev.hover).collect();
    write(&dir.join("summary.csv"), &summaries_csv(&main))?;
    if !ev.grid_tracking.is_empty() {
        let grid: Vec<&Summary> = ev.grid_tracking.iter().chain(&ev.grid_hover).collect();
        write(&dir.join("grid.csv"), &summaries_csv(&grid))?;
    }
    write(&dir.join("episodes.csv"), &episodes_csv(ev))?;
    let files = plots(dir, ev, &label)?;
    let md = dir.join("report.md");
    write(&md, &markdown(prov, ev, command, &files))?;
    Ok(md)
}

/// One row of the history ablation.
#[derive(Debug, Clone, Serialize)]
pub struct AblationRow {
    /// History length H.
    pub history: usize,
    /// Policy.
    pub source: String,
    /// Condition (`no_payload`, `payload`).
    pub condition: String,
    /// Episodes, completed.
    pub episodes: usize,
    /// Completed episodes.
    pub completed: usize,
    /// Per-axis RMSE, m.
    pub rmse_axes: [f64; 3],
    /// Total RMSE, m.
    pub rmse: f64,
    /// The paper's total at this H, m.
    pub paper: Option<f64>,
}

/// Writes the history ablation over several policies: `ablation.json`, `ablation.csv`,
/// `ablation.md`.
pub fn write_ablation(
    dir: &Path,
    evals: &[(Provenance, Evaluation)],
    command: &str,
) -> Result<std::path::PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create `{}`", dir.display()))?;
    let mut rows = Vec::new();
    for (prov, ev) in evals {
        for t in ev
            .tracking
            .iter()
            .filter(|t| t.suite.starts_with("tracking/"))
        {
            let cond = t.suite.trim_start_matches("tracking/").to_owned();
            rows.push(AblationRow {
                history: prov.history,
                source: prov.source.clone(),
                paper: PAPER_ABLATION
                    .iter()
                    .find(|p| p.0 == cond && p.1 == prov.history)
                    .map(|p| p.3),
                condition: cond,
                episodes: t.episodes,
                completed: t.completed,
                rmse_axes: t.rmse_axes,
                rmse: t.rmse,
            });
        }
    }
    rows.sort_by(|a, b| (a.condition.as_str(), a.history).cmp(&(b.condition.as_str(), b.history)));
    write(
        &dir.join("ablation.json"),
        &serde_json::to_string_pretty(&rows)?,
    )?;
    let mut csv = String::from(
        "condition,history,source,episodes,completed,rmse_x,rmse_y,rmse_z,rmse,paper_rmse\n",
    );
    for r in &rows {
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{}",
            r.condition,
            r.history,
            r.source,
            r.episodes,
            r.completed,
            r.rmse_axes[0],
            r.rmse_axes[1],
            r.rmse_axes[2],
            r.rmse,
            csv_opt(r.paper)
        );
    }
    write(&dir.join("ablation.csv"), &csv)?;
    let mut md = String::from("# History ablation\n\n");
    let _ = writeln!(md, "Generated {} by `{command}`. One policy trained per H (a policy's input size fixes its H); each is flown on the same unseen references (seed {}).\n",
        now_utc(),
        evals.first().map_or(0, |e| e.1.protocol.seed));
    let _ = writeln!(md, "| configuration | H | policy | completed | x [cm] | y [cm] | z [cm] | total [cm] | paper total [cm] |");
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|");
    for r in &rows {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {}/{} | {} | {} | {} | **{}** | {} |",
            r.condition,
            r.history,
            r.source,
            r.completed,
            r.episodes,
            cm(r.rmse_axes[0]),
            cm(r.rmse_axes[1]),
            cm(r.rmse_axes[2]),
            cm(r.rmse),
            r.paper.map_or_else(|| "n/a".to_owned(), cm)
        );
    }
    let _ = writeln!(md, "\nThe paper's table says it varies H on \"the same trained policy\"; with a fixed-size input that is not possible, so, as the reference notes conclude, each H here is its own training run with everything else equal.");
    let p = dir.join("ablation.md");
    write(&p, &md)?;
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_dates_are_civil() {
        let s = now_utc();
        assert_eq!(s.len(), 20, "{s}");
        assert!(s.starts_with("20") && s.ends_with('Z'));
    }

    #[test]
    fn comparisons_read_as_words() {
        assert!(ratio_text(0.016, 0.016).contains("matches"));
        assert!(ratio_text(0.008, 0.016).contains("better"));
        assert_eq!(ratio_text(0.048, 0.016), "3.0x the paper's");
    }
}
