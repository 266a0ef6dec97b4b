//! The README's first command: the demo flight, through the library and through the binary.

use std::process::Command;

use roverfly_actor::demo;
use roverfly_common::sim::Params;

#[test]
fn payload_snaps_taut_and_the_controller_recovers() {
    let p = Params::default();
    let weight = p.payload.mass * p.gravity;
    let r = demo::fly(p, 3.0, 0.2, 6.0).expect("flies");
    let (t_snap, v_snap) = r.snap.expect("the cable must go taut");
    // 0.8 m of slack: free fall would take √(2·0.8/g) = 0.404 s; the quadrotor climbs a little
    // while the controller carries the payload's weight it does not yet feel.
    assert!((0.3..0.45).contains(&t_snap), "snap at {t_snap}");
    assert!((3.0..4.2).contains(&v_snap), "snap speed {v_snap}");
    assert!(
        r.peak_tension.0 > 10.0 * weight,
        "a snap is a shock: {}",
        r.peak_tension.0
    );
    assert!(
        r.final_quad_error < 0.01,
        "hover restored: {}",
        r.final_quad_error
    );
    assert!(
        (r.final_tension.0 - weight).abs() < 0.01 * weight,
        "{:?}",
        r.final_tension
    );
}

#[test]
fn cli_prints_the_flight_and_refuses_bad_presets() {
    let exe = env!("CARGO_BIN_EXE_roverfly-actor");
    let out = Command::new(exe)
        .args(["demo-flight", "--seconds", "2"])
        .output()
        .expect("runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("cable snapped taut at t ="), "{stdout}");

    let dir = std::env::temp_dir().join(format!("roverfly-demo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[payload]\nmass = -0.1\n").expect("write");
    let out = Command::new(exe)
        .args(["demo-flight", "--params"])
        .arg(&bad)
        .output()
        .expect("runs");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("payload.mass") && stderr.contains("bad.toml"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
