//! Validation of the actuation chain and disturbances: T11–T17 of the physics validation suite,
//! plus the health checks.

mod support;

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roverfly_common::sim::{
    ctbr_thrust_action, ground_effect, Command, GroundEffect, Impulse, LagDiscretisation, Mixer,
    Params, RotorLag, Simulator, State,
};
use roverfly_common::SimError;
use support::*;

const G: f64 = 9.81;

/// T11: the mixer inverts the allocation built from the force model's rotor geometry.
#[test]
fn t11_mixer_round_trip() {
    let p = Params::default();
    let mixer = Mixer::from_params(&p).expect("invertible");
    let id = mixer.allocation() * mixer.matrix();
    assert!((id - nalgebra::Matrix4::identity()).norm() < 1e-12);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..1000 {
        let f = rng.random_range(4.0..26.0);
        let m = Vector3::new(
            rng.random_range(-0.2..0.2),
            rng.random_range(-0.2..0.2),
            rng.random_range(-0.02..0.02),
        );
        let t = mixer.mix(f, &m);
        assert!(
            t.iter().all(|&x| (0.0..=p.rotors.max_thrust).contains(&x)),
            "{t:?}"
        );
        let (f2, m2) = mixer.wrench(&t);
        assert!((f2 - f).abs() < 1e-12 && (m2 - m).norm() < 1e-12);
    }
}

/// Angular acceleration produced by explicit rotor thrusts `t` on a level quadrotor at rest.
fn omega_after_one_substep(p: &Params, t: [f64; 4]) -> Vector3<f64> {
    let mut s = sim(p);
    s.reset(
        State::at_rest(Vector3::new(0.0, 0.0, 5.0), 0.0),
        Command::RotorThrusts(t),
    );
    s.step(Command::RotorThrusts(t)).expect("finite");
    s.state().omega_body / p.integrator.dt
}

/// T11, physically: the moment the mixer asks for is the moment the plant produces, per axis
/// (single-axis moments, so no gyroscopic coupling). The reference code's square-layout mixer
/// (arm 0.1078 m against true arms 0.1175/0.095 m) misses by −8 % in roll and +13 % in pitch.
#[test]
fn t11_mixer_matches_force_model_geometry() {
    let mut p = bare_params();
    p.payload.mass = 0.0;
    let j = Vector3::from(p.quad.inertia_diag);
    let ours = Mixer::from_params(&p).expect("invertible");
    let d = 0.1524 / 2f64.sqrt();
    let square = Mixer::new(
        &[[d, d, 0.0], [d, -d, 0.0], [-d, -d, 0.0], [-d, d, 0.0]],
        &p.rotors.yaw_moment_coeffs,
    )
    .expect("invertible");
    for axis in 0..3 {
        let mut m = Vector3::zeros();
        m[axis] = if axis == 2 { 0.01 } else { 0.1 };
        let produced = omega_after_one_substep(&p, ours.mix(8.0, &m))[axis] * j[axis];
        assert!(
            (produced - m[axis]).abs() < 1e-12 * m[axis].abs().max(1.0),
            "axis {axis}"
        );
        let reference = omega_after_one_substep(&p, square.mix(8.0, &m))[axis] * j[axis];
        let ratio = reference / m[axis];
        let expected = [0.1175 / d, 0.095 / d, 1.0][axis];
        assert!(
            (ratio - expected).abs() < 1e-9,
            "axis {axis}: square mixer gives {ratio}"
        );
    }
}

/// T12: rotor lag step response, exact ZOH, rising with τ_up and falling with τ_down.
#[test]
fn t12_motor_lag_step_response() {
    let mut p = bare_params();
    p.rotors.tau_up = 0.2164 * 0.05;
    p.rotors.tau_down = 0.1644 * 0.05;
    let h = p.integrator.dt;
    let (a_up, a_down) = RotorLag::new(
        p.rotors.tau_up,
        p.rotors.tau_down,
        h,
        LagDiscretisation::Exact,
    )
    .alphas();
    assert!(
        (a_up - 0.16877).abs() < 2e-5 && (a_down - 0.21596).abs() < 2e-5,
        "{a_up} {a_down}"
    );
    let (b_up, b_down) = RotorLag::new(
        p.rotors.tau_up,
        p.rotors.tau_down,
        h,
        LagDiscretisation::BackwardEuler,
    )
    .alphas();
    assert!(
        (b_up - 0.15601).abs() < 1e-5 && (b_down - 0.19569).abs() < 1e-5,
        "{b_up} {b_down}"
    );
    let mut s = sim(&p);
    s.reset(
        State::at_rest(Vector3::new(0.0, 0.0, 5.0), 1.0),
        Command::RotorThrusts([0.0; 4]),
    );
    let up = Command::RotorThrusts([5.0, 0.0, 0.0, 0.0]);
    for n in 1..=20 {
        s.step(up).expect("finite");
        let expected = 5.0 * (1.0 - (-(n as f64) * h / p.rotors.tau_up).exp());
        assert!(
            (s.rotor_thrusts()[0] - expected).abs() < 1e-12,
            "rise step {n}"
        );
        if n == 5 {
            assert!(
                (s.rotor_thrusts()[0] / 5.0 - 0.603).abs() < 1e-3,
                "60.3 % after 10 ms"
            );
        }
    }
    let f0 = s.rotor_thrusts()[0];
    let down = Command::RotorThrusts([0.0; 4]);
    for n in 1..=20 {
        s.step(down).expect("finite");
        let expected = f0 * (-(n as f64) * h / p.rotors.tau_down).exp();
        assert!(
            (s.rotor_thrusts()[0] - expected).abs() < 1e-12,
            "fall step {n}"
        );
    }
}

/// T12b: each rotor switches between τ_up and τ_down on its own.
#[test]
fn t12_rotors_switch_time_constant_independently() {
    let lag = RotorLag::new(0.01, 0.02, 0.002, LagDiscretisation::Exact);
    let (up, down) = lag.alphas();
    let mut f = [1.0, 1.0, 1.0, 1.0];
    lag.apply(&mut f, &[2.0, 0.0, 1.0, 2.0]);
    assert_eq!(f, [1.0 + up, 1.0 - down, 1.0, 1.0 + up]);
}

/// T13: a command issued at t₀ reaches the rotors at exactly t₀ + τ_d (5/10/15 substeps).
#[test]
fn t13_delay_exactness() {
    for (delay, substeps) in [(0.010, 5), (0.020, 10), (0.030, 15), (0.017, 9)] {
        let mut p = bare_params();
        p.actuation.delay = delay;
        let low = Command::RotorThrusts([1.0; 4]);
        let high = Command::RotorThrusts([3.0; 4]);
        let mut s = sim(&p);
        s.reset(State::at_rest(Vector3::new(0.0, 0.0, 5.0), 1.0), low);
        for _ in 0..7 {
            s.step(low).expect("finite");
        }
        let t0 = s.tick();
        let mut switched_at = None;
        for _ in 0..40 {
            let tick = s.tick();
            s.step(high).expect("finite");
            if switched_at.is_none() && s.rotor_thrusts()[0] == 3.0 {
                switched_at = Some(tick - t0);
            }
        }
        assert_eq!(switched_at, Some(substeps), "delay {delay}");
    }
}

/// T14: with M = K_p (ω_d − ω) held over each substep, the rate error shrinks by exactly
/// 1 − h K_p / J per substep (0.5012 for roll at K_p = 1), with the right sign.
#[test]
fn t14_rate_loop_sign_and_gain() {
    for axis in 0..2 {
        let mut p = bare_params();
        p.payload.mass = 0.0;
        p.rate_controller.kp = [1.0, 1.0, 0.8];
        p.rate_controller.ki = [0.0; 3];
        p.rate_controller.kd = [0.0; 3];
        let h = p.integrator.dt;
        let j = p.quad.inertia_diag[axis];
        let ratio = 1.0 - h * p.rate_controller.kp[axis] / j;
        if axis == 0 {
            assert!((ratio - 0.5012).abs() < 1e-4, "{ratio}");
        }
        let a_c = ctbr_thrust_action(&p, p.quad.mass * G);
        let mut a = [a_c, 0.0, 0.0, 0.0];
        a[1 + axis] = 0.1;
        let setpoint = p.actuation.max_rates[axis] * 0.1;
        let mut s = sim(&p);
        s.reset(
            State::at_rest(Vector3::new(0.0, 0.0, 5.0), 0.0),
            Command::Ctbr([a_c, 0.0, 0.0, 0.0]),
        );
        let mut err = setpoint;
        for n in 0..8 {
            s.step(Command::Ctbr(a)).expect("finite");
            let w = s.state().omega_body[axis];
            assert!(
                w > 0.0,
                "axis {axis}: positive set-point must give positive rate"
            );
            let new_err = setpoint - w;
            assert!(
                (new_err - err * ratio).abs() < 1e-12,
                "axis {axis} step {n}: {new_err} vs {}",
                err * ratio
            );
            err = new_err;
        }
    }
}

/// T15: an impulse gives Δv = F Δt / m and Δω = τ Δt / J exactly.
#[test]
fn t15_impulse_disturbance() {
    let mut p = bare_params();
    p.gravity = 0.0;
    p.payload.mass = 0.0;
    let mut s = sim(&p);
    s.reset(State::at_rest(Vector3::zeros(), 0.0), equal_thrust(0.0));
    s.schedule_impulse(Impulse {
        force_world: Vector3::new(0.5, 0.0, 0.0),
        torque_body: Vector3::new(0.005, 0.0, 0.0),
        start: 0.1,
        duration: 0.5,
    });
    run(&mut s, equal_thrust(0.0), 500, |_| {});
    let st = s.state();
    assert!(
        (st.vel_world.x - 0.5 * 0.5 / 0.835).abs() < 1e-12,
        "{}",
        st.vel_world.x
    );
    assert!((st.vel_world.x - 0.2994).abs() < 1e-4);
    assert!(
        (st.omega_body.x - 0.005 * 0.5 / 4.01e-3).abs() < 1e-12,
        "{}",
        st.omega_body.x
    );
    assert!((st.omega_body.x - 0.6234).abs() < 1e-4);
    assert!(st.vel_world.y == 0.0 && st.vel_world.z == 0.0);
}

/// T15 with the payload hanging: the system's centre of mass gets F Δt / (m_Q + m_P).
#[test]
fn t15_impulse_moves_the_centre_of_mass_of_quad_and_payload() {
    let p = bare_params();
    let total = (p.quad.mass + p.payload.mass) * G;
    let cmd = equal_thrust(total);
    let k = sim(&p).cable_constants().expect("payload").stiffness;
    let mut s = sim(&p);
    s.reset(
        State::at_rest(Vector3::new(0.0, 0.0, 5.0), 1.0 + p.payload.mass * G / k),
        cmd,
    );
    s.schedule_impulse(Impulse {
        force_world: Vector3::new(0.5, 0.0, 0.0),
        torque_body: Vector3::zeros(),
        start: 0.0,
        duration: 0.5,
    });
    run(&mut s, cmd, 400, |_| {});
    let v_com = linear_momentum(&p, s.state()).x / (p.quad.mass + p.payload.mass);
    assert!((v_com - 0.25 / 0.935).abs() < 1e-12, "{v_com}");
    assert!((v_com - 0.2674).abs() < 1e-4);
}

/// T16: the reference push is (0.5 − z) N below 0.5 m, continuous at 0.5 m; the
/// Cheeseman–Bennett multiplier is 1/(1 − (R/4z)²).
#[test]
fn t16_ground_effect_models() {
    let push = GroundEffect::Push {
        height: 0.5,
        gain: 1.0,
    };
    let dir = Vector3::new(0.6, 0.0, 0.8);
    for z in [0.0, 0.1, 0.25, 0.4999, 0.5, 0.7] {
        let (f, mult) = ground_effect(&push, z, &dir);
        let mag = (0.5f64 - z).max(0.0);
        assert!((f - dir * mag).norm() < 1e-15 && mult == 1.0, "z {z}");
    }
    let cb = GroundEffect::CheesemanBennett {
        rotor_radius: 0.1,
        min_height: 0.05,
        max_height: 1.0,
    };
    for (z, expected) in [
        (0.1, 1.0 / (1.0 - 0.0625)),
        (0.2, 1.0 / (1.0 - 0.015625)),
        (0.01, 4.0 / 3.0),
    ] {
        let (f, mult) = ground_effect(&cb, z, &dir);
        assert!(
            f == Vector3::zeros() && (mult - expected).abs() < 1e-15,
            "z {z}: {mult}"
        );
    }
    assert_eq!(ground_effect(&cb, 1.5, &dir).1, 1.0);
}

/// T16 in the plant: hovering at 0.2 m, the push accelerates the quadrotor by 0.3 N / m_Q.
#[test]
fn t16_push_acts_on_the_quadrotor() {
    let mut p = bare_params();
    p.payload.mass = 0.0;
    p.aero.ground_effect = GroundEffect::Push {
        height: 0.5,
        gain: 1.0,
    };
    let cmd = equal_thrust(p.quad.mass * G);
    let mut s = sim(&p);
    s.reset(State::at_rest(Vector3::new(0.0, 0.0, 0.2), 0.0), cmd);
    s.set_ground_push_direction(Vector3::new(0.0, 3.0, 4.0));
    s.step(cmd).expect("finite");
    let a = s.state().vel_world / p.integrator.dt;
    let expected = Vector3::new(0.0, 0.6, 0.8) * (0.3 / p.quad.mass);
    assert!((a - expected).norm() < 1e-6, "{a} vs {expected}");
}

fn rollout(seed: u64, steps: usize) -> Vec<u64> {
    let p = Params::default();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut s = sim(&p);
    let mut start = State::at_rest(Vector3::new(0.0, 0.0, 3.0), 0.6);
    start.payload_vel_world = Vector3::new(0.3, -0.2, 0.0);
    s.reset(start, Command::Ctbr([-0.39, 0.0, 0.0, 0.0]));
    let mut bits = Vec::new();
    for _ in 0..steps {
        let a = [
            rng.random_range(-0.45..-0.3),
            rng.random_range(-0.1..0.1),
            rng.random_range(-0.1..0.1),
            0.0,
        ];
        s.step(Command::Ctbr(a)).expect("finite");
        let st = s.state();
        for v in [
            st.pos_world,
            st.vel_world,
            st.omega_body,
            st.payload_pos_world,
            st.payload_vel_world,
        ] {
            bits.extend(v.iter().map(|x| x.to_bits()));
        }
        bits.extend(st.attitude.coords.iter().map(|x| x.to_bits()));
    }
    bits
}

/// T17: the same inputs give bitwise-identical states, on one thread or many.
#[test]
fn t17_determinism_across_runs_and_threads() {
    let seeds: Vec<u64> = (0..4).collect();
    let sequential: Vec<Vec<u64>> = seeds.iter().map(|&s| rollout(s, 300)).collect();
    assert_eq!(sequential[0], rollout(0, 300));
    let threaded: Vec<Vec<u64>> = std::thread::scope(|scope| {
        let handles: Vec<_> = seeds
            .iter()
            .map(|&s| scope.spawn(move || rollout(s, 300)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("thread"))
            .collect()
    });
    assert_eq!(sequential, threaded);
    assert_ne!(sequential[0], sequential[1], "different seeds must differ");
}

/// A non-finite command or state is a typed error; the state before the failure is kept and
/// the simulator refuses to step on until reset.
#[test]
fn non_finite_input_and_state_are_refused() {
    let p = Params::default();
    let mut s = sim(&p);
    let before = *s.state();
    let err = s
        .step(Command::Ctbr([0.0, f64::NAN, 0.0, 0.0]))
        .expect_err("NaN command");
    assert!(
        matches!(err, SimError::NonFiniteCommand { index: 1, value } if value.is_nan()),
        "{err}"
    );
    assert_eq!(*s.state(), before);

    let mut bad = State::at_rest(Vector3::new(0.0, 0.0, 5.0), 1.0);
    bad.omega_body = Vector3::new(1e300, 1e300, 0.0);
    s.set_state(bad);
    let kept = *s.state();
    let err = s.step(Command::Ctbr([0.0; 4])).expect_err("overflow");
    assert!(matches!(err, SimError::NonFinite { .. }), "{err}");
    assert_eq!(*s.state(), kept, "the failed substep must not be committed");
    assert_eq!(s.step(Command::Ctbr([0.0; 4])), Err(SimError::Halted));
    s.reset(
        State::at_rest(Vector3::new(0.0, 0.0, 5.0), 1.0),
        Command::Ctbr([0.0; 4]),
    );
    s.step(Command::Ctbr([0.0; 4]))
        .expect("steps again after reset");
}

/// The floor: the quadrotor's contact is reported; a payload lands and rests on it.
#[test]
fn floor_contact_is_reported_and_payload_rests() {
    let mut p = Params::default();
    p.aero.ground_effect = GroundEffect::Off;
    let hover = (p.quad.mass + p.payload.mass) * G;
    let cmd = Command::Ctbr([ctbr_thrust_action(&p, hover * 0.5), 0.0, 0.0, 0.0]);
    let mut s = sim(&p);
    s.reset(State::at_rest(Vector3::new(0.0, 0.0, 1.5), 1.0), cmd);
    let mut contact = false;
    let mut payload_rested = false;
    for _ in 0..300 {
        let r = s.step(cmd).expect("finite");
        payload_rested |= r.payload_on_floor;
        contact |= r.ground_contact;
        assert!(s.state().payload_pos_world.z >= 0.0 && s.state().pos_world.z >= 0.0);
        if contact {
            break;
        }
    }
    assert!(payload_rested, "the payload reaches the floor first");
    assert!(contact, "the quadrotor's contact is reported");
    assert!(s.counters().ground_contacts > 0);
}

#[test]
fn step_is_five_substeps_at_500_hz() {
    let p = Params::default();
    let mut s = Simulator::new(p).expect("valid");
    s.step(Command::Ctbr([0.0; 4])).expect("finite");
    assert_eq!(s.tick(), 5);
    assert!((s.time() - 0.01).abs() < 1e-15);
}

/// Drag: linear drag decays velocity as v₀ e^{−ct/m}; quadratic as v₀ / (1 + c v₀ t / m).
#[test]
fn drag_matches_closed_forms() {
    for (lin, quad) in [(0.3, 0.0), (0.0, 0.2)] {
        let mut p = bare_params();
        p.gravity = 0.0;
        p.payload.mass = 0.0;
        p.aero.quad_drag_linear = lin;
        p.aero.quad_drag_quadratic = quad;
        let mut start = State::at_rest(Vector3::zeros(), 0.0);
        start.vel_world = Vector3::new(3.0, 0.0, 0.0);
        let mut s = sim(&p);
        s.reset(start, equal_thrust(0.0));
        run(&mut s, equal_thrust(0.0), 1000, |_| {});
        let (m, t, v0) = (p.quad.mass, s.time(), 3.0);
        let expected = if lin > 0.0 {
            v0 * (-lin * t / m).exp()
        } else {
            v0 / (1.0 + quad * v0 * t / m)
        };
        let v = s.state().vel_world.x;
        assert!(
            (v - expected).abs() < 1e-9,
            "lin {lin} quad {quad}: {v} vs {expected}"
        );
    }
}

/// A centre-of-mass offset is physically effective: equal rotor thrusts F then pitch the
/// quadrotor with M_y = c_x F, exactly.
#[test]
fn com_offset_moves_the_rotor_arms() {
    let mut p = bare_params();
    p.gravity = 0.0;
    p.payload.mass = 0.0;
    p.quad.com_offset_body = [0.01, 0.0, 0.0];
    let f = 8.0;
    let mut s = sim(&p);
    s.reset(State::at_rest(Vector3::zeros(), 0.0), equal_thrust(f));
    s.step(equal_thrust(f)).expect("finite");
    let expected = p.integrator.dt * 0.01 * f / p.quad.inertia_diag[1];
    let w = s.state().omega_body;
    assert!(
        (w.y - expected).abs() < 1e-12 && w.x == 0.0,
        "{w} vs {expected}"
    );
}

/// A hook below the centre of mass gives the cable a lever arm: a payload hanging off to +x
/// pulls the hook toward +x and pitches the body nose-down: M = r_hook × Rᵀ(−T d̂).
#[test]
fn hook_offset_gives_the_cable_a_lever_arm() {
    let mut p = bare_params();
    p.gravity = 0.0;
    p.quad.hook_body = [0.0, 0.0, -0.05];
    // Undamped, so the tension stays near its initial value over the one substep compared.
    p.cable.damping_ratio = 0.0;
    let mut s = sim(&p);
    let mut start = State::at_rest(Vector3::zeros(), 0.0);
    // Hook at (0, 0, −0.05); payload 1.001 m from it along +x: taut, stretch 1 mm.
    start.payload_pos_world = Vector3::new(1.001, 0.0, -0.05);
    s.reset(start, equal_thrust(0.0));
    let c = s.cable().expect("payload");
    assert!(c.tension > 0.0);
    // Force on the quadrotor −T d̂ = +T x̂ at r = (0, 0, −0.05): M = r × F = (0, −0.05 T, 0).
    let torque_y = -0.05 * c.tension;
    s.step(equal_thrust(0.0)).expect("finite");
    let w = s.state().omega_body;
    let expected = p.integrator.dt * torque_y / p.quad.inertia_diag[1];
    assert!(
        w.y < 0.0 && (w.y / expected - 1.0).abs() < 0.05,
        "{w} vs {expected}"
    );
}
