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
    // Most runs share their files and environment with others (every checkpoint's config is
    // its run's; the study's seeds differ only in the seed): each distinct pair is read once.
    let mut read: std::collections::HashMap<String, usize> = std::collections::HashMap::new();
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
        let key = format!("{files:?} {:?}", cfg.env);
        let rows = match read.get(&key) {
            Some(&rows) => rows,
            None => {
                // As the learner reads them: each file's rows, recorded with a longer
                // history, cut to the run's as the file is read.
                let (d, _) = roverfly_common::policy::Demonstrations::read_joined_for_env(
                    &files,
                    roverfly_common::policy::MAX_DEMONSTRATION_BYTES,
                    &cfg.env,
                )
                .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                read.insert(key, d.rows());
                d.rows()
            }
        };
        assert!(rows > 0, "{}: no rows", p.display());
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

/// The default configuration (`configs/default.toml`, the README's first command) trains what
/// the study trained for row 67 at three seeds (`screening/s-bpL-s{1,2,3}`): the configuration
/// its seed-1 run wrote, which names the three committed demonstration files, read under its
/// layout to the 235 776 rows those runs imitated, and the committed backplay file of 1 548
/// flights those runs started from.
#[test]
fn the_default_is_the_studys_best_run_from_committed_rows() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let preset = TrainConfig::from_toml_str(roverfly_learner::config::DEFAULT_CONFIG, &[])
        .unwrap_or_else(|e| panic!("configs/default.toml: {e}"));
    let used = results().join("study/screening/s-bpL-s1/config.toml");
    let mut study = TrainConfig::from_file(&used, &["run_name=default".to_owned()])
        .unwrap_or_else(|e| panic!("{}: {e}", used.display()));
    // The study's runs ran with one update thread: threads change the order gradients are
    // summed in, not the recipe.
    study.ppo.threads = preset.ppo.threads;
    assert_eq!(
        preset, study,
        "configs/default.toml is not row 67's configuration"
    );
    for n in [2, 3] {
        let p = results().join(format!("study/screening/s-bpL-s{n}/config.toml"));
        let mut other = TrainConfig::from_file(&p, &["run_name=default".to_owned()])
            .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        other.ppo.threads = preset.ppo.threads;
        other.seed = preset.seed;
        assert_eq!(preset, other, "row 67's seed {n} trained another recipe");
    }
    let mut env = preset.env.clone();
    let file = env
        .training
        .backplay_file
        .clone()
        .expect("the default backplays");
    env.training.backplay_file = Some(root.join(&file).display().to_string());
    let b = roverfly_common::env::Backplay::for_env(&env)
        .unwrap_or_else(|e| panic!("configs/default.toml's backplay file: {e}"))
        .expect("read");
    assert_eq!(
        (b.len(), b.steps(), b.digest()),
        (
            1_548,
            315_184,
            "6ea647a4d8a86e00c6a07928afc0e732e2b0a586d4950594c34581342102671d"
        ),
        "the flights row 67's runs started from"
    );
    let dc = preset
        .ppo
        .demonstrations
        .clone()
        .expect("the default imitates demonstrations");
    let files: Vec<_> = dc.files().iter().map(|f| root.join(f)).collect();
    let d = roverfly_common::policy::Demonstrations::read_joined(
        &files,
        roverfly_common::policy::MAX_DEMONSTRATION_BYTES,
    )
    .unwrap_or_else(|e| panic!("configs/default.toml's demonstrations: {e}"));
    assert_eq!(
        (d.rows(), d.layout().history),
        (235_776, 5),
        "the rows that rows 39, 41, 42 and 59 imitated, recorded at H = 5"
    );
    // The learner reads them cut to the default's one step of history.
    let cut = d
        .clone()
        .for_env(&preset.env)
        .unwrap_or_else(|e| panic!("configs/default.toml's demonstrations: {e}"));
    assert_eq!((cut.rows(), cut.layout().history), (235_776, 1));
    // The rows fix what they were recorded under: the default with a longer history than
    // theirs or another action filter is refused (such a run trains from configs/ppo.toml).
    for set in [
        "env.observation.history=10",
        "env.action.filter_cutoff_hz=10.0",
    ] {
        let other =
            TrainConfig::from_toml_str(roverfly_learner::config::DEFAULT_CONFIG, &[set.to_owned()])
                .unwrap_or_else(|e| panic!("{set}: {e}"));
        assert!(d.check_env(&other.env).is_err(), "{set} was not refused");
        assert!(
            d.clone().for_env(&other.env).is_err(),
            "{set} was not refused"
        );
    }
    // A history up to the recorded one takes the rows cut to it: the history ablation at the
    // default recipe (`docs/results/eval/ablation-final/row41/`); at H = 5 they are read whole.
    for h in [0, 1, 5] {
        let other = TrainConfig::from_toml_str(
            roverfly_learner::config::DEFAULT_CONFIG,
            &[format!("env.observation.history={h}")],
        )
        .unwrap_or_else(|e| panic!("H {h}: {e}"));
        let cut = d
            .clone()
            .for_env(&other.env)
            .unwrap_or_else(|e| panic!("H {h}: {e}"));
        assert_eq!((cut.rows(), cut.layout().history), (235_776, h));
    }
}
