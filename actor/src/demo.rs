//! A scripted demo flight: a quadrotor hovering under a geometric controller releases its
//! payload slack; the payload free-falls, the cable snaps taut, and the controller recovers.

use nalgebra::Vector3;
use roverfly_common::control::HoverController;
use roverfly_common::sim::{Params, Simulator, State};
use roverfly_common::SimError;

/// One sample of the demo's time series.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Time, s.
    pub time: f64,
    /// Quadrotor altitude, m.
    pub quad_z: f64,
    /// Payload altitude, m.
    pub payload_z: f64,
    /// Payload vertical speed, m/s.
    pub payload_vz: f64,
    /// Cable tension, N.
    pub tension: f64,
}

/// What the demo flight observed.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoReport {
    /// Samples every `sample_every` policy steps.
    pub samples: Vec<Sample>,
    /// Time and payload speed at which the cable first went taut, s and m/s.
    pub snap: Option<(f64, f64)>,
    /// Largest tension seen, N, and when.
    pub peak_tension: (f64, f64),
    /// Lowest quadrotor altitude after the snap, m.
    pub min_quad_z: f64,
    /// Hover altitude the controller holds, m.
    pub hover_z: f64,
    /// Final distance of the quadrotor from its hover point, m.
    pub final_quad_error: f64,
    /// Final cable tension, N, against the payload weight m_P g.
    pub final_tension: (f64, f64),
}

/// Flies `seconds` of the demo: the quadrotor holds `hover_z` while the payload starts `drop`
/// metres below it, at rest (slack when `drop` < cable length).
pub fn fly(params: Params, hover_z: f64, drop: f64, seconds: f64) -> Result<DemoReport, DemoError> {
    let mut sim = Simulator::new(params.clone())?;
    let target = Vector3::new(0.0, 0.0, hover_z);
    let controller = HoverController::new(sim.quad_mass() + free_payload_mass(&params));
    let start = State::at_rest(target, drop);
    sim.reset(start, controller.command(&params, &start, &target));
    let steps = (seconds / (params.integrator.dt * f64::from(params.integrator.substeps))) as usize;
    let weight = params.payload.mass * params.gravity;
    let mut report = DemoReport {
        samples: Vec::new(),
        snap: None,
        peak_tension: (0.0, 0.0),
        min_quad_z: hover_z,
        hover_z,
        final_quad_error: 0.0,
        final_tension: (0.0, weight),
    };
    for k in 0..steps {
        let before = *sim.state();
        let cmd = controller.command(&params, sim.state(), &target);
        let step = sim.step(cmd)?;
        let s = sim.state();
        if report.snap.is_none() && step.peak_tension > 0.0 {
            report.snap = Some((sim.time(), before.payload_vel_world.norm()));
        }
        if step.peak_tension > report.peak_tension.0 {
            report.peak_tension = (step.peak_tension, sim.time());
        }
        if report.snap.is_some() {
            report.min_quad_z = report.min_quad_z.min(s.pos_world.z);
        }
        if k % 25 == 0 || k + 1 == steps {
            report.samples.push(Sample {
                time: sim.time(),
                quad_z: s.pos_world.z,
                payload_z: s.payload_pos_world.z,
                payload_vz: s.payload_vel_world.z,
                tension: step.tension,
            });
        }
        report.final_tension.0 = step.tension;
    }
    report.final_quad_error = (sim.state().pos_world - target).norm();
    Ok(report)
}

fn free_payload_mass(p: &Params) -> f64 {
    if p.has_free_payload() {
        p.payload.mass
    } else {
        0.0
    }
}

/// Why the demo could not fly.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DemoError {
    /// The parameter set was refused.
    #[error(transparent)]
    Params(#[from] roverfly_common::ParamsError),
    /// The simulator failed.
    #[error(transparent)]
    Sim(#[from] SimError),
}
