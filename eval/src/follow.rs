//! Following a live run over Zenoh: subscribe to its weight snapshots and evaluate every
//! k-th new version in this process, so training is never slowed by evaluation (the learner
//! only publishes; a slow evaluator just skips versions, the subscription holds one).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use roverfly_common::env::EnvConfig;
use roverfly_common::net::{self, NetConfig, Role, ZenohWeights};
use roverfly_common::transport::WeightSource;
use roverfly_common::wire::LearnerProgress;
use serde::Serialize;
use zenoh::Wait;

use crate::policy::{self, Provenance};
use crate::protocol::{self, ProtocolConfig};
use crate::report::{self, PAPER_TRACKING};
use roverfly_common::plot::{self, HLine, Panel, Series, COLORS};

/// What to follow and how often to evaluate.
#[derive(Debug, Clone)]
pub struct FollowOptions {
    /// Run name.
    pub run: String,
    /// Transport settings.
    pub net: NetConfig,
    /// Evaluate a version when it is at least this many versions after the last evaluated.
    pub every: u64,
    /// Stop after this many evaluations.
    pub max_evals: Option<usize>,
    /// Stop when no new version arrives for this long.
    pub idle_exit: Option<Duration>,
    /// How long to wait for the learner to answer at the start.
    pub wait: Duration,
    /// The protocol run on each version.
    pub protocol: ProtocolConfig,
    /// Output folder.
    pub out: PathBuf,
    /// Write the full report of every evaluated version (`versions/vN/`), not just the latest.
    pub keep_reports: bool,
    /// `KEY=VALUE` changes to the run's environment for the evaluation.
    pub env_sets: Vec<String>,
}

/// One evaluated version.
#[derive(Debug, Clone, Serialize)]
pub struct CurvePoint {
    /// Policy version.
    pub version: u64,
    /// Env steps the learner had trained on at that version (from its progress records;
    /// `estimated` when the record of that exact version was not seen).
    pub env_steps: Option<u64>,
    /// Whether `env_steps` is extrapolated from the nearest record.
    pub estimated: bool,
    /// Seconds since the evaluator started.
    pub wall_seconds: f64,
    /// Mean total payload RMSE per suite, m.
    pub rmse: BTreeMap<String, f64>,
    /// Early terminations per suite.
    pub failures: BTreeMap<String, usize>,
    /// Mean T_s/T_n per hover suite, when hover runs.
    pub settling_ratio: BTreeMap<String, f64>,
}

/// Learner progress records seen: version → env steps.
type Progress = Arc<Mutex<BTreeMap<u64, u64>>>;

fn env_steps_of(progress: &Progress, version: u64, batch: u64) -> (Option<u64>, bool) {
    let Ok(g) = progress.lock() else {
        return (None, true);
    };
    if let Some(s) = g.get(&version) {
        return (Some(*s), false);
    }
    // Nearest record at or below, else the nearest above, moved by whole batches.
    let near = g
        .range(..=version)
        .next_back()
        .or_else(|| g.range(version..).next());
    (
        near.map(|(&v, &s)| {
            let dv = version as i128 - v as i128;
            (s as i128 + dv * batch as i128).max(0) as u64
        }),
        true,
    )
}

fn write_curve(out: &Path, points: &[CurvePoint]) -> Result<()> {
    let mut suites: Vec<String> = points.iter().flat_map(|p| p.rmse.keys().cloned()).collect();
    suites.sort();
    suites.dedup();
    let mut csv = String::from("version,env_steps,estimated,wall_seconds");
    for s in &suites {
        let _ = write!(csv, ",rmse:{s},failures:{s}");
    }
    csv.push('\n');
    for p in points {
        let _ = write!(
            csv,
            "{},{},{},{:.1}",
            p.version,
            p.env_steps.map_or_else(String::new, |v| v.to_string()),
            p.estimated,
            p.wall_seconds
        );
        for s in &suites {
            let _ = write!(
                csv,
                ",{},{}",
                p.rmse.get(s).map_or_else(String::new, |v| v.to_string()),
                p.failures.get(s).copied().unwrap_or(0)
            );
        }
        csv.push('\n');
    }
    std::fs::write(out.join("curve.csv"), csv).context("cannot write curve.csv")?;
    std::fs::write(
        out.join("curve.json"),
        serde_json::to_string_pretty(points)?,
    )
    .context("cannot write curve.json")?;
    // Env steps when every point has them, else versions for all (one axis, one unit).
    let uses_steps = points.iter().all(|p| p.env_steps.is_some());
    let x = |p: &CurvePoint| match (uses_steps, p.env_steps) {
        (true, Some(s)) => s as f64,
        _ => p.version as f64,
    };
    let series: Vec<Series> = suites
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let mut ser = Series::line(
                s.clone(),
                points
                    .iter()
                    .filter_map(|p| p.rmse.get(s).map(|v| (x(p), *v)))
                    .collect(),
                COLORS[k % COLORS.len()],
            );
            ser.markers = points.len() < 3;
            ser
        })
        .collect();
    let hlines = PAPER_TRACKING
        .iter()
        .filter(|(c, _, _)| suites.iter().any(|s| s.ends_with(&format!("/{c}"))))
        .map(|(c, _, total)| HLine {
            y: *total,
            label: format!("paper {c}"),
        })
        .collect();
    plot::line_chart(
        "evaluation payload RMSE while training",
        &[Panel {
            title: "mean payload RMSE [m], deterministic policy, unseen references".into(),
            x_label: if uses_steps {
                "env steps".into()
            } else {
                "policy version".into()
            },
            y_label: "RMSE [m]".into(),
            series,
            hlines,
            y_range: None,
        }],
        &out.join("eval_curve.png"),
    )
    .context("cannot draw eval_curve.png")
}

/// Follows `opts.run` until Ctrl-C (`stop`), `max_evals` or `idle_exit`; returns the curve.
pub fn follow(
    opts: &FollowOptions,
    stop: &AtomicBool,
    log: &dyn Fn(&str),
) -> Result<Vec<CurvePoint>> {
    opts.protocol.validate()?;
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create `{}`", opts.out.display()))?;
    let session = opts.net.open(Role::Actor)?;
    let keys = opts.net.keys(&opts.run)?;
    log(&format!(
        "waiting for the learner of `{}` on `{}`",
        opts.run,
        keys.base()
    ));
    let Some(info) = net::fetch_run_info(&session, &opts.net, &keys, &opts.run, opts.wait, stop)?
    else {
        log("stopped before the learner answered");
        return Ok(Vec::new());
    };
    let env = EnvConfig::from_toml_str(&info.env_toml)
        .context("the learner's environment configuration does not parse")?;
    let env = if opts.env_sets.is_empty() {
        env
    } else {
        EnvConfig::from_table_with_overrides(
            roverfly_common::config::to_table(&env)?,
            &opts.env_sets,
        )
        .context("--set")?
    };
    let batch = (info.num_envs * info.steps_per_env) as u64;
    let progress: Progress = Arc::default();
    let _stats = {
        let progress = Arc::clone(&progress);
        session
            .declare_subscriber(keys.stats_learner())
            .callback(move |s| {
                // Anything that is not a progress record is ignored.
                if let Ok(p) = LearnerProgress::from_json(&s.payload().to_bytes()) {
                    if let Ok(mut g) = progress.lock() {
                        g.insert(p.version, p.env_steps);
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot subscribe to the learner's progress: {e}"))?
    };
    let mut weights = ZenohWeights::new(&session, &opts.net, &keys, &opts.run)?;
    weights.expect(
        net::SnapshotFit {
            layout: env.layout(),
            policy: info.policy.clone(),
        },
        info.learner,
    );
    if opts.net.learner_key.is_none() {
        log("net.learner_key is not set: the weights followed are not authenticated");
    }
    let t0 = Instant::now();
    let mut held: Option<u64> = None;
    let mut last_eval: Option<u64> = None;
    let mut last_new = Instant::now();
    let mut points: Vec<CurvePoint> = Vec::new();
    let command = format!("roverfly-eval follow --run {}", opts.run);
    while !stop.load(Ordering::Relaxed) {
        if opts.max_evals.is_some_and(|m| points.len() >= m) {
            break;
        }
        let Some(snap) = weights.wait_newer(held, Duration::from_millis(500)) else {
            if opts.idle_exit.is_some_and(|d| last_new.elapsed() >= d) {
                log(&format!(
                    "no new version for {:?}: stopping",
                    last_new.elapsed()
                ));
                break;
            }
            continue;
        };
        held = Some(snap.version);
        last_new = Instant::now();
        // A restarted learner (lower version) starts the count again.
        let due =
            last_eval.is_none_or(|l| snap.version < l || snap.version >= l + opts.every.max(1));
        if !due {
            continue;
        }
        last_eval = Some(snap.version);
        let (env_steps, estimated) = env_steps_of(&progress, snap.version, batch);
        let loaded = policy::from_snapshot(
            (*snap).clone(),
            env.clone(),
            Provenance {
                source: format!("zenoh:{}", opts.run),
                kind: "live".into(),
                version: None,
                env_steps,
                training_seeds: vec![info.seed],
                history: 0,
                obs_dim: 0,
                config_hash: None,
            },
        )?;
        let started = Instant::now();
        let ev = protocol::evaluate(&loaded, &opts.protocol, &|_| {}, stop)?;
        let mut p = CurvePoint {
            version: snap.version,
            env_steps,
            estimated,
            wall_seconds: t0.elapsed().as_secs_f64(),
            rmse: BTreeMap::new(),
            failures: BTreeMap::new(),
            settling_ratio: BTreeMap::new(),
        };
        for s in &ev.tracking {
            p.rmse.insert(s.suite.clone(), s.rmse);
            p.failures
                .insert(s.suite.clone(), s.failures.values().sum());
        }
        for s in &ev.hover {
            if let Some(r) = s.settling_ratio {
                p.settling_ratio.insert(s.suite.clone(), r);
            }
            p.failures
                .insert(s.suite.clone(), s.failures.values().sum());
        }
        log(&format!(
            "v{} ({} env steps{}): {} in {:.1} s",
            snap.version,
            env_steps.map_or_else(|| "?".to_owned(), |s| s.to_string()),
            if estimated { ", estimated" } else { "" },
            p.rmse
                .iter()
                .map(|(k, v)| format!(
                    "{k} {:.2} cm ({} failed)",
                    v * 100.0,
                    p.failures.get(k).copied().unwrap_or(0)
                ))
                .collect::<Vec<_>>()
                .join(", "),
            started.elapsed().as_secs_f64()
        ));
        points.push(p);
        write_curve(&opts.out, &points)?;
        let dir = if opts.keep_reports {
            opts.out.join("versions").join(format!("v{}", snap.version))
        } else {
            opts.out.join("latest")
        };
        report::write_evaluation(&dir, &loaded.provenance, &ev, &command)?;
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn env_steps_come_from_records_or_whole_batches_away() {
        let p: Progress = Arc::default();
        assert_eq!(env_steps_of(&p, 3, 100), (None, true));
        if let Ok(mut g) = p.lock() {
            g.insert(2, 250);
            g.insert(5, 560);
        }
        assert_eq!(env_steps_of(&p, 5, 100), (Some(560), false));
        assert_eq!(env_steps_of(&p, 3, 100), (Some(350), true));
        assert_eq!(env_steps_of(&p, 1, 100), (Some(150), true));
        assert_eq!(env_steps_of(&p, 7, 100), (Some(760), true));
    }
}
