//! The ONNX reader and interpreter against the published reference policy's own outputs,
//! computed once with onnxruntime (`tests/fixtures/reference_onnx_outputs.json`; the model is
//! the published policy, described in `docs/reference-profile.md`).

use std::path::PathBuf;

use roverfly_eval::onnx::{OnnxModel, Tensor};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

struct Case {
    input: Vec<f32>,
    outputs: [Vec<f32>; 3],
}

fn cases() -> Vec<Case> {
    let text =
        std::fs::read_to_string(fixtures().join("reference_onnx_outputs.json")).expect("fixture");
    let v: serde_json::Value = serde_json::from_str(&text).expect("json");
    let list = |c: &serde_json::Value, k: &str| -> Vec<f32> {
        c[k].as_array()
            .expect("array")
            .iter()
            .map(|x| x.as_f64().expect("number") as f32)
            .collect()
    };
    v["cases"]
        .as_array()
        .expect("cases")
        .iter()
        .map(|c| Case {
            input: list(c, "input"),
            outputs: [list(c, "action"), list(c, "value"), list(c, "log_prob")],
        })
        .collect()
}

fn close(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (g, w) in got.iter().zip(want) {
        let tol = 1e-5 * w.abs().max(1.0);
        assert!((g - w).abs() <= tol, "{what}: got {g}, onnxruntime {w}");
    }
}

#[test]
fn reference_policy_matches_onnxruntime_on_fixed_inputs() {
    let m = OnnxModel::load(&fixtures().join("payload_tvec_filter_11.onnx")).expect("loads");
    assert_eq!(m.inputs.len(), 1);
    assert_eq!(m.inputs[0].0, "input");
    assert_eq!(m.inputs[0].1, vec![Some(1), Some(306)]);
    assert_eq!(m.outputs, vec!["67", "38", "65"]);
    assert_eq!(m.opset, 17);
    let cases = cases();
    assert_eq!(cases.len(), 5);
    for (k, c) in cases.iter().enumerate() {
        let out = m
            .run(&[("input", Tensor::f32(vec![1, 306], c.input.clone()))])
            .expect("runs");
        assert_eq!(out[0].shape, vec![1, 3]);
        assert_eq!(out[1].shape, vec![1, 1]);
        assert_eq!(out[2].shape, vec![1]);
        for (j, name) in ["action", "value", "log_prob"].iter().enumerate() {
            close(
                out[j].as_f32().expect("float"),
                &c.outputs[j],
                &format!("case {k} {name}"),
            );
        }
    }
    // The trained log-std the reference notes quote: (-1.53, -1.56, -1.31).
    let ls = m.initializer("policy.log_std").expect("log_std");
    let ls = ls.as_f32().expect("float");
    for (g, w) in ls.iter().zip([-1.53f32, -1.56, -1.31]) {
        assert!((g - w).abs() < 0.01, "log_std {g} vs {w}");
    }
}

#[test]
fn a_batch_gives_each_row_its_single_answer() {
    let m = OnnxModel::load(&fixtures().join("payload_tvec_filter_11.onnx")).expect("loads");
    let cases = cases();
    let x: Vec<f32> = cases.iter().flat_map(|c| c.input.clone()).collect();
    let out = m
        .run(&[("input", Tensor::f32(vec![cases.len(), 306], x))])
        .expect("a batch runs");
    assert_eq!(out[0].shape, vec![cases.len(), 3]);
    let a = out[0].as_f32().expect("float");
    for (k, c) in cases.iter().enumerate() {
        close(
            &a[k * 3..k * 3 + 3],
            &c.outputs[0],
            &format!("batch row {k}"),
        );
    }
}

#[test]
fn the_evaluator_flies_it_in_the_reference_profile() {
    let p =
        roverfly_eval::policy::from_path(&fixtures().join("payload_tvec_filter_11.onnx"), false)
            .expect("an ONNX source");
    assert_eq!(p.provenance.obs_dim, 306);
    assert_eq!(p.provenance.history, 5);
    assert_eq!(p.env.profile, roverfly_common::env::Profile::Reference);
    let mut pol = (p.factory)().expect("instance");
    let cases = cases();
    let mut out = Vec::new();
    pol.act(&cases[2].input, 1, &mut out).expect("acts");
    close(&out, &cases[2].outputs[0], "policy action");
}

#[test]
fn corrupt_and_foreign_files_are_refused_by_name() {
    let dir = std::env::temp_dir().join(format!("rvf-onnx-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let bytes = std::fs::read(fixtures().join("payload_tvec_filter_11.onnx")).expect("model");
    let cut = dir.join("truncated.onnx");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("write");
    let e = roverfly_eval::policy::from_path(&cut, false).expect_err("truncated");
    assert!(format!("{e:#}").contains("truncated.onnx"), "{e:#}");
    let junk = dir.join("junk.onnx");
    std::fs::write(&junk, b"this is not protobuf at all \xff\xfe").expect("write");
    let e = roverfly_eval::policy::from_path(&junk, false).expect_err("junk");
    assert!(format!("{e:#}").contains("junk.onnx"), "{e:#}");
    let e =
        roverfly_eval::policy::from_path(&dir.join("missing.onnx"), false).expect_err("missing");
    assert!(format!("{e:#}").contains("missing.onnx"), "{e:#}");
    std::fs::remove_dir_all(&dir).ok();
}
