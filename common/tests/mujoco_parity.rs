//! The MuJoCo-parity randomisation (`randomization.mujoco_parity`, on in the reference profile):
//! weights from the drawn masses, inertial masses fixed at the original's compiled 0.835 kg and
//! 0.1 kg, the cable from the inertial reduced mass, no inertia scaling, tilt or CoM offset,
//! and every draw still made. Each physical claim is checked against its closed form.

mod support;

use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use roverfly_common::env::{
    sample_episode, EnvConfig, EpisodeOverrides, Profile, REFERENCE_CABLE_NATURAL_FREQUENCY,
};
use roverfly_common::sim::{Params, State};
use support::*;

const G: f64 = 9.81;
const QUAD_INERTIAL: f64 = 0.835;
const PAYLOAD_INERTIAL: f64 = 0.1;

fn parity_episode(seed: u64, mass: Option<f64>, length: Option<f64>) -> Params {
    let cfg = EnvConfig::reference();
    assert!(
        cfg.randomization.mujoco_parity,
        "on in the reference profile"
    );
    let overrides = EpisodeOverrides {
        payload_mass: mass,
        cable_length: length,
        trajectory: None,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    sample_episode(&cfg, &overrides, &mut rng).params
}

/// Parity-style parameters without anything else in the way (no lag, delay, floor or ground
/// effect; one substep per step).
fn bare_parity(weight_quad: f64, weight_payload: f64, length: f64) -> Params {
    let mut p = bare_params();
    p.quad.mass = weight_quad;
    p.quad.inertial_mass = Some(QUAD_INERTIAL);
    p.payload.mass = weight_payload;
    p.payload.inertial_mass = Some(PAYLOAD_INERTIAL);
    p.payload.cable_length = length;
    p
}

#[test]
fn the_switch_is_on_in_the_reference_profile_only() {
    assert!(EnvConfig::reference().randomization.mujoco_parity);
    assert!(!EnvConfig::paper().randomization.mujoco_parity);
    assert!(
        !EnvConfig::preset(Profile::Paper)
            .randomization
            .mujoco_parity
    );
    // Under the paper profile an episode's parameters carry no separate inertial masses.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let p = sample_episode(&EnvConfig::paper(), &EpisodeOverrides::default(), &mut rng).params;
    assert_eq!(p.quad.inertial_mass, None);
    assert_eq!(p.payload.inertial_mass, None);
}

/// A free payload on a slack cable falls at g · m_P / 0.1: a 0.2 kg payload at 2 g.
#[test]
fn a_free_payload_falls_at_its_weight_over_the_fixed_inertial_mass() {
    for m_p in [0.02, 0.1, 0.2] {
        // The quadrotor is held up by exactly its weight; the payload starts 0.5 m below it on
        // a 1 m cable, so the cable stays slack for the whole fall measured.
        let p = bare_parity(0.835, m_p, 1.0);
        let mut s = sim(&p);
        let start = State::at_rest(Vector3::new(0.0, 0.0, 10.0), 0.5);
        let hold = equal_thrust(p.quad.mass * G);
        s.reset(start, hold);
        let steps = 100; // 0.2 s: the payload falls 0.04 · m_P / 0.1 · g ≤ 0.4 m
        run(&mut s, hold, steps, |_| {});
        let t = s.time();
        let acc = G * m_p / PAYLOAD_INERTIAL;
        let fallen = start.payload_pos_world.z - s.state().payload_pos_world.z;
        assert!(
            (fallen - 0.5 * acc * t * t).abs() < 1e-9,
            "m_P {m_p}: fell {fallen} m in {t} s, expected {}",
            0.5 * acc * t * t
        );
        assert!(s.cable().expect("free payload").tension == 0.0, "slack");
        // The quadrotor, held by its weight, does not move.
        assert!((s.state().pos_world - start.pos_world).norm() < 1e-12);
    }
}

/// The quadrotor accelerates by (thrust − weight) over its fixed inertial mass: a drawn mass
/// changes its weight and not its inertia.
#[test]
fn the_quadrotor_weight_changes_and_its_inertia_does_not() {
    for weight_mass in [0.7515, 0.835, 0.9185] {
        let p = bare_parity(weight_mass, 0.0, 0.0);
        let mut s = sim(&p);
        // Rigidly carried payload (m_P = 0): inertial 0.835 + 0.1, weight the quadrotor's.
        assert!((s.quad_mass() - (QUAD_INERTIAL + PAYLOAD_INERTIAL)).abs() < 1e-15);
        let thrust = 10.0;
        let start = State::at_rest(Vector3::new(0.0, 0.0, 10.0), 0.0);
        s.reset(start, equal_thrust(thrust));
        run(&mut s, equal_thrust(thrust), 50, |_| {});
        let t = s.time();
        let acc = (thrust - weight_mass * G) / (QUAD_INERTIAL + PAYLOAD_INERTIAL);
        let climbed = s.state().pos_world.z - start.pos_world.z;
        assert!(
            (climbed - 0.5 * acc * t * t).abs() < 1e-9,
            "weight mass {weight_mass}: climbed {climbed} m, expected {}",
            0.5 * acc * t * t
        );
    }
    // With a free payload the quadrotor's own inertial mass is 0.835 kg.
    let p = bare_parity(0.9, 0.2, 1.0);
    assert!((sim(&p).quad_mass() - QUAD_INERTIAL).abs() < 1e-15);
}

/// The cable's stiffness and damping come from the inertial reduced mass 0.835·0.1/0.935,
/// whatever the weights are; the static stretch is then m_P g / (μ ω_c²), and hover thrust is
/// still the total weight.
#[test]
fn the_cable_follows_the_inertial_reduced_mass_and_hover_thrust_is_the_weight() {
    let mu = QUAD_INERTIAL * PAYLOAD_INERTIAL / (QUAD_INERTIAL + PAYLOAD_INERTIAL);
    for (quad_w, m_p) in [(0.8, 0.02), (0.835, 0.1), (0.9, 0.2)] {
        let mut p = bare_parity(quad_w, m_p, 1.0);
        p.cable.natural_frequency = REFERENCE_CABLE_NATURAL_FREQUENCY;
        let omega = p.cable.natural_frequency;
        let c = sim(&p).cable_constants().expect("free payload");
        assert!((c.stiffness - mu * omega * omega).abs() < 1e-12 * c.stiffness);
        assert!((c.damping - 2.0 * mu * omega).abs() < 1e-12 * c.damping);
        let stretch = m_p * G / c.stiffness;
        // Hover: thrust equal to the total weight holds both bodies at rest at the static
        // stretch, with the tension equal to the payload's weight.
        let start = State::at_rest(Vector3::new(0.0, 0.0, 5.0), 1.0 + stretch);
        let hover = equal_thrust(p.hover_weight());
        assert!((p.hover_weight() - (quad_w + m_p) * G).abs() < 1e-15);
        let mut s = sim(&p);
        s.reset(start, hover);
        let mut drift = 0.0f64;
        run(&mut s, hover, 2000, |s| {
            let st = s.state();
            drift = drift
                .max((st.pos_world - start.pos_world).norm())
                .max((st.payload_pos_world - start.payload_pos_world).norm());
        });
        assert!(drift < 1e-9, "({quad_w}, {m_p}): drift {drift} m in 4 s");
        let tension = s.cable().expect("taut").tension;
        assert!((tension - m_p * G).abs() < 1e-9, "T = {tension}");
    }
    // The original's rope: about 0.6 mm of static stretch under the 0.2 kg payload.
    let omega = REFERENCE_CABLE_NATURAL_FREQUENCY;
    let stretch = 0.2 * G / (mu * omega * omega);
    assert!((stretch - 0.6e-3).abs() < 0.05e-3, "{stretch} m");
}

/// Under parity the episode's inertia, inertia frame and centre of mass are the nominal ones,
/// the inertial masses are the compiled ones, and every other draw is the same as with parity
/// off (the draws are still made, in the same order).
#[test]
fn parity_keeps_every_draw_in_the_stream_and_applies_only_the_weights() {
    let on = EnvConfig::reference();
    let mut off = EnvConfig::reference();
    off.randomization.mujoco_parity = false;
    let nominal = &on.sim;
    for seed in 0..20 {
        let mut r_on = ChaCha8Rng::seed_from_u64(seed);
        let mut r_off = ChaCha8Rng::seed_from_u64(seed);
        let a = sample_episode(&on, &EpisodeOverrides::default(), &mut r_on);
        let b = sample_episode(&off, &EpisodeOverrides::default(), &mut r_off);
        let (pa, pb) = (&a.params, &b.params);
        assert_eq!(pa.quad.inertial_mass, Some(nominal.quad.mass));
        assert_eq!(pa.payload.inertial_mass, Some(nominal.payload.mass));
        assert_eq!(pb.quad.inertial_mass, None);
        assert_eq!(pa.quad.inertia_diag, nominal.quad.inertia_diag);
        assert_eq!(pa.quad.inertia_offdiag, [0.0; 3]);
        assert_eq!(pa.quad.com_offset_body, [0.0; 3]);
        assert_ne!(
            pb.quad.com_offset_body, [0.0; 3],
            "the paper physics applies the draw"
        );
        // The same weights, rotors, delays, payload, trajectory and initial payload state.
        assert_eq!(pa.quad.mass, pb.quad.mass);
        assert_eq!(pa.rotors, pb.rotors);
        assert_eq!(pa.payload.mass, pb.payload.mass);
        assert_eq!(pa.payload.cable_length, pb.payload.cable_length);
        assert_eq!(a.delay, b.delay);
        assert_eq!(a.trajectory, b.trajectory);
        assert_eq!(a.initial.payload_pos_world, b.initial.payload_pos_world);
        assert_eq!(a.initial.payload_vel_world, b.initial.payload_vel_world);
        assert_eq!(a.initial.attitude, b.initial.attitude);
        assert_eq!(a.initial.omega_body, b.initial.omega_body);
        // The generators stand at the same place afterwards.
        use rand::Rng;
        assert_eq!(r_on.random::<u64>(), r_off.random::<u64>());
    }
}

/// m_P = 0 or l = 0 under parity: the 0.1 kg inertial payload rides rigidly at the hook, so the
/// quadrotor's inertial mass is 0.935 kg while only its own weight acts.
#[test]
fn a_rigid_payload_adds_its_inertia_and_no_weight_when_massless() {
    for (mass, length) in [(0.0, 0.0), (0.0, 1.0)] {
        let p = parity_episode(5, Some(mass), Some(length));
        assert!(!p.has_free_payload());
        let s = sim(&p);
        assert!((s.quad_mass() - 0.935).abs() < 1e-15, "{}", s.quad_mass());
        assert!((p.hover_weight() - p.quad.mass * G).abs() < 1e-15);
    }
    // A payload with weight on a zero-length cable: both weights, both inertias.
    let p = parity_episode(5, Some(0.15), Some(0.0));
    assert!((sim(&p).quad_mass() - 0.935).abs() < 1e-15);
    assert!((p.hover_weight() - (p.quad.mass + 0.15) * G).abs() < 1e-15);
}

#[test]
fn bad_parity_settings_are_refused_by_name() {
    let err = EnvConfig::from_toml_str("profile = \"reference\"\n[sim.payload]\nmass = 0.0\n")
        .expect_err("no compiled payload inertia");
    assert!(err.to_string().contains("sim.payload.mass"), "{err}");
    let err =
        EnvConfig::from_toml_str("profile = \"reference\"\n[sim.quad]\ninertial_mass = 0.9\n")
            .expect_err("parity sets the inertial masses itself");
    assert!(err.to_string().contains("inertial_mass"), "{err}");
    let err = Params::from_toml_str("[payload]\ninertial_mass = -0.1\n").expect_err("negative");
    assert!(err.to_string().contains("payload.inertial_mass"), "{err}");
    let err = Params::from_toml_str("[quad]\ninertial_mass = 0.0\n").expect_err("zero");
    assert!(err.to_string().contains("quad.inertial_mass"), "{err}");
    // The switch itself is a plain key, off in the paper profile and allowed there.
    let cfg = EnvConfig::from_toml_str("[randomization]\nmujoco_parity = true\n").expect("valid");
    assert!(cfg.randomization.mujoco_parity);
}
