//! Validation of the rigid body on SO(3): T8–T10 of the physics validation suite (README, Validation).

mod support;

use nalgebra::{Matrix3, Vector3};
use roverfly_common::sim::{Params, Scheme, Simulator, State};
use support::*;

/// A torque-free quadrotor without payload, gravity off, spinning at `omega0`.
fn free_spin(scheme: Scheme, dt: f64, omega0: Vector3<f64>) -> (Params, Simulator) {
    let mut p = bare_params();
    p.gravity = 0.0;
    p.payload.mass = 0.0;
    p.integrator.scheme = scheme;
    p.integrator.dt = dt;
    let start = State {
        omega_body: omega0,
        ..State::default()
    };
    let mut s = sim(&p);
    s.reset(start, equal_thrust(0.0));
    (p, s)
}

/// Euler's equations J ω̇ = −ω × J ω by classical RK4 at a tiny step: an independent reference
/// for ω(t) (body frame) that needs no attitude.
fn euler_reference(j: &Matrix3<f64>, omega0: Vector3<f64>, t_end: f64, h: f64) -> Vector3<f64> {
    let jinv = j.try_inverse().expect("invertible");
    let f = |w: &Vector3<f64>| jinv * (-w.cross(&(j * w)));
    let n = (t_end / h).round() as usize;
    let mut w = omega0;
    for _ in 0..n {
        let k1 = f(&w);
        let k2 = f(&(w + k1 * (h / 2.0)));
        let k3 = f(&(w + k2 * (h / 2.0)));
        let k4 = f(&(w + k3 * h));
        w += (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0);
    }
    w
}

const DZHANIBEKOV: Vector3<f64> = Vector3::new(10.0, 0.01, 0.01);

/// T8: torque-free tumbling about the intermediate axis: |L_world| and E are conserved, ω(t)
/// matches an independent reference, and ω_x first flips at t = 3.2525 s.
#[test]
fn t8_torque_free_rigid_body_dzhanibekov() {
    let (p, mut s) = free_spin(Scheme::Rk4, 0.002, DZHANIBEKOV);
    let j = p.inertia();
    let l0 = s.state().rotation().matrix() * (j * DZHANIBEKOV);
    let e0 = 0.5 * DZHANIBEKOV.dot(&(j * DZHANIBEKOV));
    let (mut dl, mut de) = (0.0f64, 0.0f64);
    let mut flip = None;
    let mut prev = (0.0, DZHANIBEKOV.x);
    run(&mut s, equal_thrust(0.0), 5000, |s| {
        let st = s.state();
        let l = st.rotation().matrix() * (j * st.omega_body);
        dl = dl.max((l - l0).norm() / l0.norm());
        de = de.max((0.5 * st.omega_body.dot(&(j * st.omega_body)) - e0).abs() / e0);
        if flip.is_none() && st.omega_body.x < 0.0 {
            let (t0, w0) = prev;
            flip = Some(t0 + (s.time() - t0) * w0 / (w0 - st.omega_body.x));
        }
        prev = (s.time(), st.omega_body.x);
    });
    assert!(dl < 1e-9, "|ΔL|/L = {dl:e}");
    assert!(de < 1e-9, "|ΔE|/E = {de:e}");
    let flip = flip.expect("ω_x must flip");
    assert!((flip - 3.2525).abs() < 1e-3, "first flip at {flip} s");
    // Near the separatrix round-off grows ~1e8-fold in 10 s: two references at 1e-4 s and
    // 5e-5 s already differ by 1.3e-8 rad/s at 10 s. So: 1e-8 through the first flip (5 s),
    // and 1e-7 at 10 s, where the reference itself is only good to ~1e-8.
    let err_at = |t: f64| {
        let (_, mut s) = free_spin(Scheme::Rk4, 0.002, DZHANIBEKOV);
        run(
            &mut s,
            equal_thrust(0.0),
            (t / 0.002).round() as usize,
            |_| {},
        );
        (s.state().omega_body - euler_reference(&j, DZHANIBEKOV, t, 1e-4)).norm()
    };
    for t in [1.0, 2.0, 3.0, 4.0, 5.0] {
        let err = err_at(t);
        assert!(err < 1e-8, "|Δω| at {t} s = {err:e} rad/s");
    }
    let err = (s.state().omega_body - euler_reference(&j, DZHANIBEKOV, 10.0, 1e-4)).norm();
    assert!(err < 1e-7, "|Δω| at 10 s = {err:e} rad/s");
}

/// T9: 1e6 substeps at |ω| ≈ 10 rad/s keep R orthonormal and q unit.
#[test]
fn t9_rotation_stays_orthonormal_over_a_million_steps() {
    let (_, mut s) = free_spin(Scheme::Rk4, 0.002, Vector3::new(6.0, -5.0, 6.0));
    let mut worst_orth = 0.0f64;
    let mut worst_norm = 0.0f64;
    for k in 0..1_000_000u32 {
        s.step(equal_thrust(0.0)).expect("finite");
        if k % 1000 == 0 || k == 999_999 {
            let st = s.state();
            let r = st.rotation().into_inner();
            worst_orth = worst_orth.max((r.transpose() * r - Matrix3::identity()).norm());
            worst_norm = worst_norm.max((st.attitude.norm() - 1.0).abs());
        }
    }
    assert!(worst_orth < 1e-12, "‖RᵀR − I‖ = {worst_orth:e}");
    assert!(
        worst_norm <= 4.0 * f64::EPSILON,
        "|‖q‖ − 1| = {worst_norm:e}"
    );
}

fn spin_error(scheme: Scheme, dt: f64) -> f64 {
    let (p, mut s) = free_spin(scheme, dt, DZHANIBEKOV);
    let n = (2.0 / dt).round() as usize;
    run(&mut s, equal_thrust(0.0), n, |_| {});
    (s.state().omega_body - euler_reference(&p.inertia(), DZHANIBEKOV, 2.0, 1e-4)).norm()
}

/// Payload swing error at 2 s against a step 16× finer.
fn swing_error(dt: f64) -> f64 {
    let at = |dt: f64| {
        let mut p = bare_params();
        p.integrator.dt = dt;
        p.cable.natural_frequency = 60.0;
        let mut start = State::at_rest(Vector3::new(0.0, 0.0, 10.0), 0.0);
        let th = 20f64.to_radians();
        start.payload_pos_world = start.pos_world + Vector3::new(th.sin(), 0.0, -th.cos());
        let cmd = equal_thrust((p.quad.mass + p.payload.mass) * p.gravity);
        let mut s = sim(&p);
        s.reset(start, cmd);
        run(&mut s, cmd, (2.0 / dt).round() as usize, |_| {});
        s.state().payload_pos_world
    };
    (at(dt) - at(dt / 16.0)).norm()
}

/// T10: halving the step divides the error by 16 (RK4) or 2 (semi-implicit Euler).
#[test]
fn t10_convergence_order() {
    type ErrorAt = Box<dyn Fn(f64) -> f64>;
    let cases: [(&str, ErrorAt, f64); 3] = [
        ("rk4 spin", Box::new(|h| spin_error(Scheme::Rk4, h)), 16.0),
        (
            "sie spin",
            Box::new(|h| spin_error(Scheme::SemiImplicitEuler, h)),
            2.0,
        ),
        ("rk4 swing", Box::new(swing_error), 16.0),
    ];
    for (name, err, order_ratio) in cases {
        let (e1, e2) = (err(0.004), err(0.002));
        let ratio = e1 / e2;
        println!("{name}: error {e1:e} at 4 ms, {e2:e} at 2 ms, ratio {ratio:.2}");
        assert!(
            (ratio / order_ratio - 1.0).abs() < 0.2,
            "{name}: ratio {ratio} (expected {order_ratio} ± 20 %)"
        );
    }
}
