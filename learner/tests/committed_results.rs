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

#[test]
fn the_study_recipes_still_train() {
    for name in ["tracking-config.toml", "hover-config.toml"] {
        let p = results().join(name);
        if let Err(e) = TrainConfig::from_file(&p, &[]) {
            panic!("{}: {e}", p.display());
        }
    }
}
