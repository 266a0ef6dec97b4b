//! The fuzzer itself (`roverfly-fuzz`): each target runs clean on a short budget, and its
//! allocation bound really stops a decoder that would allocate past it.

use std::process::Command;

#[test]
fn every_target_runs_clean_on_a_short_budget() {
    let out = Command::new(env!("CARGO_BIN_EXE_roverfly-fuzz"))
        .args(["--inputs", "3000", "--seed", "7"])
        .output()
        .expect("run the fuzzer");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for t in [
        "chunk",
        "weights-header",
        "snapshot",
        "run-info",
        "progress",
        "checkpoint",
        "onnx",
        "demonstrations",
        "backplay",
    ] {
        assert!(
            text.lines()
                .any(|l| l.starts_with(t) && l.contains("3000 inputs")),
            "target {t} did not run:\n{text}"
        );
    }
}

#[test]
fn the_allocation_bound_aborts_the_run() {
    let out = Command::new(env!("CARGO_BIN_EXE_roverfly-fuzz"))
        .arg("--self-test-allocation")
        .output()
        .expect("run the fuzzer");
    assert!(
        !out.status.success(),
        "an oversized allocation went through"
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("an allocation of"), "{err}");
}
