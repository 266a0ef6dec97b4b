//! Every training configuration committed under `docs/results/` still reads: each run there
//! can be evaluated (`roverfly-eval run`, which reads it as an evaluation does), and the
//! recipes the study trains from (`docs/results/*-config.toml`) still train.

use std::path::{Path, PathBuf};

use roverfly_learner::config::TrainConfig;

fn results() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/results")
}

fn configs(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("entry").path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            configs(&p, out);
        } else if p.file_name().is_some_and(|n| n == "config.toml") {
            out.push(p);
        }
    }
}

#[test]
fn every_committed_run_configuration_reads_for_evaluation() {
    let mut found = Vec::new();
    configs(&results(), &mut found);
    assert!(found.len() >= 40, "{} configurations", found.len());
    for p in &found {
        if let Err(e) = TrainConfig::from_file_for_evaluation(p) {
            panic!("{}: {e}", p.display());
        }
    }
}

/// A committed run that imitated demonstrations names a committed file (relative to the
/// repository root, where its training command ran), and the file reads under the run's
/// observation layout and environment contract: the run can be trained again.
#[test]
fn every_committed_demonstration_file_reads_under_its_runs_layout() {
    let mut found = Vec::new();
    configs(&results(), &mut found);
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut imitating = 0;
    for p in &found {
        let cfg = TrainConfig::from_file_for_evaluation(p).expect("reads");
        let Some(dc) = &cfg.ppo.demonstrations else {
            continue;
        };
        for f in dc.files() {
            assert!(
                f.is_relative() && f.starts_with("docs/results"),
                "{}: {} is not a committed file",
                p.display(),
                f.display()
            );
        }
        let files: Vec<_> = dc.files().iter().map(|f| root.join(f)).collect();
        let d = roverfly_common::policy::Demonstrations::read_joined(
            &files,
            roverfly_common::policy::MAX_DEMONSTRATION_BYTES,
        )
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        d.check_env(&cfg.env)
            .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert!(d.rows() > 0, "{}: no rows", p.display());
        imitating += 1;
    }
    // The study's behaviour-cloning rows (STUDY.md rows 28–29), run and last checkpoint each.
    assert!(
        imitating >= 4,
        "{imitating} committed runs imitate demonstrations"
    );
}

#[test]
fn the_study_recipes_still_train() {
    for name in ["tracking-config.toml", "hover-config.toml"] {
        let p = results().join(name);
        if let Err(e) = TrainConfig::from_file(&p, &[]) {
            panic!("{}: {e}", p.display());
        }
    }
}
