//! Shared set-ups for the physics validation suite (T1–T17).
#![allow(dead_code, unreachable_pub)]

use nalgebra::Vector3;
use roverfly_common::sim::{Command, GroundEffect, Params, Simulator, State};

/// Nominal parameters with everything that is not under test switched off: no delay, no rotor
/// lag, no ground effect, no floor, one substep per step.
pub fn bare_params() -> Params {
    let mut p = Params::default();
    p.actuation.delay = 0.0;
    p.rotors.tau_up = 0.0;
    p.rotors.tau_down = 0.0;
    p.aero.ground_effect = GroundEffect::Off;
    p.aero.floor = false;
    p.integrator.substeps = 1;
    p
}

pub fn sim(p: &Params) -> Simulator {
    Simulator::new(p.clone()).expect("test parameters are valid")
}

/// Equal explicit rotor thrusts summing to `total` N.
pub fn equal_thrust(total: f64) -> Command {
    Command::RotorThrusts([total / 4.0; 4])
}

/// Steps `n` times under `cmd`, calling `f` after each step.
pub fn run(sim: &mut Simulator, cmd: Command, n: usize, mut f: impl FnMut(&Simulator)) {
    for _ in 0..n {
        sim.step(cmd).expect("finite step");
        f(sim);
    }
}

/// Total linear momentum, kg·m/s.
pub fn linear_momentum(p: &Params, s: &State) -> Vector3<f64> {
    s.vel_world * p.quad.mass + s.payload_vel_world * p.payload.mass
}

/// Total angular momentum about the system's centre of mass, world frame, kg·m²/s.
pub fn angular_momentum(p: &Params, s: &State) -> Vector3<f64> {
    let (mq, mp) = (p.quad.mass, p.payload.mass);
    let m = mq + mp;
    let com = (s.pos_world * mq + s.payload_pos_world * mp) / m;
    let vcom = (s.vel_world * mq + s.payload_vel_world * mp) / m;
    let orbital = (s.pos_world - com).cross(&(s.vel_world - vcom)) * mq
        + (s.payload_pos_world - com).cross(&(s.payload_vel_world - vcom)) * mp;
    let spin = s.rotation().matrix() * (p.inertia() * s.omega_body);
    orbital + spin
}

/// Complete elliptic integral of the first kind K(m), m = k², by the AGM.
pub fn elliptic_k(m: f64) -> f64 {
    let (mut a, mut b) = (1.0f64, (1.0 - m).sqrt());
    for _ in 0..30 {
        let (an, bn) = (0.5 * (a + b), (a * b).sqrt());
        a = an;
        b = bn;
    }
    std::f64::consts::PI / (2.0 * a)
}

/// Upward zero crossings of a sampled signal, by linear interpolation, s.
pub fn upward_crossings(samples: &[(f64, f64)]) -> Vec<f64> {
    samples
        .windows(2)
        .filter(|w| w[0].1 < 0.0 && w[1].1 >= 0.0)
        .map(|w| {
            let ((t0, y0), (t1, y1)) = (w[0], w[1]);
            t0 + (t1 - t0) * (-y0) / (y1 - y0)
        })
        .collect()
}

/// Mean period from successive upward crossings.
pub fn mean_period(crossings: &[f64]) -> f64 {
    assert!(
        crossings.len() >= 2,
        "need two crossings, got {}",
        crossings.len()
    );
    (crossings[crossings.len() - 1] - crossings[0]) / (crossings.len() - 1) as f64
}
