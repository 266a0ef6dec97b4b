//! Every preset in `configs/sim/` loads, validates and builds a simulator; bad files are refused
//! with a message naming the problem.

use std::path::PathBuf;

use roverfly_common::sim::{Params, Simulator};
use roverfly_common::ParamsError;

fn presets_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/sim")
}

#[test]
fn all_presets_load_and_build() {
    let mut n = 0;
    for entry in std::fs::read_dir(presets_dir()).expect("configs/sim exists") {
        let path = entry.expect("readable").path();
        if path.extension().is_some_and(|e| e == "toml") {
            let p =
                Params::from_toml_file(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            Simulator::new(p).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            n += 1;
        }
    }
    assert!(n >= 3, "expected the three presets, found {n}");
}

#[test]
fn nominal_preset_equals_the_defaults() {
    let p = Params::from_toml_file(presets_dir().join("falcon_payload.toml")).expect("loads");
    let d = Params::default();
    assert_eq!(p.quad, d.quad);
    assert_eq!(p.payload, d.payload);
    assert_eq!(p.cable, d.cable);
    assert_eq!(p.integrator, d.integrator);
    assert!((p.rotors.tau_up - d.rotors.tau_up).abs() < 1e-12);
    let no_payload =
        Params::from_toml_file(presets_dir().join("falcon_no_payload.toml")).expect("loads");
    assert!(!no_payload.has_free_payload());
}

#[test]
fn bad_files_are_refused_with_a_clear_message() {
    let missing = Params::from_toml_file("/nonexistent/roverfly.toml").expect_err("missing");
    assert!(matches!(missing, ParamsError::Read { .. }));
    assert!(missing.to_string().contains("/nonexistent/roverfly.toml"));
    let garbage = Params::from_toml_str("[quad\nmass = ").expect_err("garbage");
    assert!(matches!(garbage, ParamsError::Parse { .. }), "{garbage}");
    let wrong_type = Params::from_toml_str("[payload]\nmass = \"heavy\"\n").expect_err("type");
    assert!(wrong_type.to_string().contains("mass"), "{wrong_type}");
    let neg_len = Params::from_toml_str("[payload]\ncable_length = -0.5\n").expect_err("negative");
    assert!(
        neg_len.to_string().contains("payload.cable_length"),
        "{neg_len}"
    );
    let bad_inertia = Params::from_toml_str("[quad]\ninertia_offdiag = [0.01, 0.0, 0.0]\n")
        .expect_err("indefinite");
    assert!(
        bad_inertia.to_string().contains("positive definite"),
        "{bad_inertia}"
    );
}
