//! The stepping simulator: actuation chain and integrator at the substep rate.

use nalgebra::Vector3;

use super::actuation::{ctbr_setpoint, Command, DelayLine, Mixer, RatePid, RotorLag};
use super::disturbance::{ground_effect, Impulse, ScheduledImpulse};
use super::dynamics::{Inputs, Model};
use super::integrator::integrate;
use super::params::{Params, Scheme};
use super::payload::CableState;
use super::post_step::{floor, normalise};
use super::state::State;
use crate::error::{ParamsError, SimError};

/// What happened during one policy step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepReport {
    /// The quadrotor touched the floor in at least one substep.
    pub ground_contact: bool,
    /// The payload was on the floor at the end of the step.
    pub payload_on_floor: bool,
    /// Cable tension at the end of the step, N (0 when slack or without payload).
    pub tension: f64,
    /// Largest end-of-substep tension during the step, N.
    pub peak_tension: f64,
}

/// Running totals, for profiling and for tests (the simulator never logs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counters {
    /// Substeps taken since construction.
    pub substeps: u64,
    /// Substeps that ended with the cable taut.
    pub taut_substeps: u64,
    /// Substeps with the quadrotor on the floor.
    pub ground_contacts: u64,
}

/// A quadrotor with a cable-suspended payload, stepped at `integrator.dt` under commands held
/// for `integrator.substeps` substeps.
///
/// ```
/// use nalgebra::Vector3;
/// use roverfly_sim::{ctbr_thrust_action, Command, Params, Simulator, State};
///
/// let p = Params::default(); // 0.835 kg quadrotor, 0.1 kg payload on a 1 m cable
/// let mut sim = Simulator::new(p.clone())?;
/// // Hover: thrust (m_Q + m_P) g, zero body rates; payload hanging at its static stretch.
/// let hover = Command::Ctbr([ctbr_thrust_action(&p, 0.935 * 9.81), 0.0, 0.0, 0.0]);
/// let stretch = 0.1 * 9.81 / sim.cable_constants().expect("payload").stiffness;
/// sim.reset(State::at_rest(Vector3::new(0.0, 0.0, 3.0), 1.0 + stretch), hover);
/// for _ in 0..100 {
///     sim.step(hover)?; // 10 ms: five 2 ms substeps
/// }
/// assert!((sim.state().pos_world.z - 3.0).abs() < 1e-9);
/// assert!((sim.cable().expect("payload").tension - 0.981).abs() < 1e-9);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Debug, Clone)]
pub struct Simulator {
    params: Params,
    model: Model,
    mixer: Mixer,
    lag: RotorLag,
    delay: DelayLine,
    pid: RatePid,
    state: State,
    rotor_thrusts: [f64; 4],
    tick: u64,
    impulse: Option<ScheduledImpulse>,
    ground_push_dir_world: Vector3<f64>,
    /// The cable's condition in `state` (`None` without a free payload).
    cable: Option<CableState>,
    halted: bool,
    counters: Counters,
}

impl Simulator {
    /// A simulator whose mixer is built from the same rotor geometry as the force model.
    pub fn new(params: Params) -> Result<Self, ParamsError> {
        let mixer = Mixer::from_params(&params)?;
        Self::with_mixer(params, mixer)
    }

    /// A simulator with the given mixer: for a controller that only knows the nominal geometry
    /// while the plant is randomised.
    pub fn with_mixer(params: Params, mixer: Mixer) -> Result<Self, ParamsError> {
        params.validate()?;
        let model = Model::new(&params);
        let r = &params.rotors;
        let lag = RotorLag::new(
            r.tau_up,
            r.tau_down,
            params.integrator.dt,
            r.lag_discretisation,
        );
        let initial = Command::RotorThrusts([0.0; 4]);
        let mut sim = Self {
            delay: DelayLine::new(params.delay_substeps(), initial),
            params,
            model,
            mixer,
            lag,
            pid: RatePid::default(),
            state: State::default(),
            rotor_thrusts: [0.0; 4],
            tick: 0,
            impulse: None,
            ground_push_dir_world: Vector3::z(),
            cable: None,
            halted: false,
            counters: Counters::default(),
        };
        sim.reset(State::at_rest(Vector3::new(0.0, 0.0, 2.0), 1.0), initial);
        Ok(sim)
    }

    /// Restarts at `state` and time 0. The delay line is filled with `initial` and the rotors
    /// start at the thrusts `initial` asks for, so a hover command starts in equilibrium.
    /// Disturbances are cleared; the ground-push direction returns to +z.
    pub fn reset(&mut self, state: State, initial: Command) {
        self.state = state;
        normalise(&self.model, &mut self.state);
        self.delay.fill(initial);
        self.pid.reset();
        self.rotor_thrusts = self.desired_thrusts(&initial, false);
        self.tick = 0;
        self.impulse = None;
        self.ground_push_dir_world = Vector3::z();
        self.halted = false;
        self.cable = self.model.cable_state(&self.state);
    }

    fn tension(&self) -> f64 {
        self.cable.map_or(0.0, |c| c.tension)
    }

    /// The parameters this simulator was built with.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// The mixer in use.
    pub fn mixer(&self) -> &Mixer {
        &self.mixer
    }

    /// Current mechanical state.
    pub fn state(&self) -> &State {
        &self.state
    }

    /// Overwrites the mechanical state (tests, scripted initial conditions).
    pub fn set_state(&mut self, state: State) {
        self.state = state;
        normalise(&self.model, &mut self.state);
        self.cable = self.model.cable_state(&self.state);
    }

    /// Actual (lagged) rotor thrusts before the per-rotor gains, N.
    pub fn rotor_thrusts(&self) -> [f64; 4] {
        self.rotor_thrusts
    }

    /// Sets the actual rotor thrusts, N.
    pub fn set_rotor_thrusts(&mut self, thrusts: [f64; 4]) {
        self.rotor_thrusts = thrusts;
    }

    /// Simulation time since the last reset, s.
    pub fn time(&self) -> f64 {
        self.tick as f64 * self.params.integrator.dt
    }

    /// Substeps since the last reset.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Running totals.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The rate controller's memory.
    pub fn rate_pid(&self) -> &RatePid {
        &self.pid
    }

    /// Schedules an external impulse, replacing any earlier one.
    pub fn schedule_impulse(&mut self, impulse: Impulse) {
        self.impulse = Some(ScheduledImpulse::new(impulse, self.params.integrator.dt));
    }

    /// Sets the direction of the near-ground push (world frame; normalised here). The
    /// environment resamples it from its own RNG.
    pub fn set_ground_push_direction(&mut self, dir_world: Vector3<f64>) {
        let n = dir_world.norm();
        self.ground_push_dir_world = if n > 0.0 && n.is_finite() {
            dir_world / n
        } else {
            Vector3::z()
        };
    }

    /// The cable's condition now (`None` without a free payload).
    pub fn cable(&self) -> Option<CableState> {
        self.cable
    }

    /// Cable stiffness and rest length in use (`None` without a free payload).
    pub fn cable_constants(&self) -> Option<super::payload::Cable> {
        self.model.payload.map(|(_, c)| c)
    }

    /// Translational mass the quadrotor body is simulated with (includes a rigidly carried
    /// payload), kg.
    pub fn quad_mass(&self) -> f64 {
        self.model.mass_quad
    }

    /// One policy step: `integrator.substeps` substeps under `command`.
    pub fn step(&mut self, command: Command) -> Result<StepReport, SimError> {
        if self.halted {
            return Err(SimError::Halted);
        }
        command.check_finite()?;
        let mut report = StepReport::default();
        for _ in 0..self.params.integrator.substeps {
            let (contact, tension) = self.substep(command)?;
            report.ground_contact |= contact;
            report.peak_tension = report.peak_tension.max(tension);
            report.tension = tension;
        }
        report.payload_on_floor =
            self.model.payload.is_some() && self.state.payload_pos_world.z <= 0.0;
        Ok(report)
    }

    /// One substep under `command`: for callers that change the command inside a policy step
    /// (an outer loop of their own at the substep rate, or a delay model of their own; set
    /// `actuation.delay = 0` then). `ground_contact` and the tensions refer to this substep.
    pub fn substep_once(&mut self, command: Command) -> Result<StepReport, SimError> {
        if self.halted {
            return Err(SimError::Halted);
        }
        command.check_finite()?;
        let (ground_contact, tension) = self.substep(command)?;
        Ok(StepReport {
            ground_contact,
            payload_on_floor: self.model.payload.is_some() && self.state.payload_pos_world.z <= 0.0,
            tension,
            peak_tension: tension,
        })
    }

    /// Rotor thrust commands (N, clipped to [0, f_max]) for a command at the current state.
    #[inline(always)]
    fn desired_thrusts(&mut self, command: &Command, run_pid: bool) -> [f64; 4] {
        let fmax = self.params.rotors.max_thrust;
        let raw = match command {
            Command::RotorThrusts(t) => *t,
            Command::Ctbr(a) => {
                let (thrust, rates) = ctbr_setpoint(&self.params, a);
                let moment = if run_pid {
                    let h = self.params.integrator.dt;
                    self.pid.update(
                        &self.params.rate_controller,
                        &rates,
                        &self.state.omega_body,
                        h,
                    )
                } else {
                    Vector3::zeros()
                };
                self.mixer.mix(thrust, &moment)
            }
        };
        raw.map(|t| t.clamp(0.0, fmax))
    }

    /// One substep; returns whether the quadrotor is on the floor afterwards, and the cable
    /// tension at the end of the substep.
    #[inline(always)]
    fn substep(&mut self, command: Command) -> Result<(bool, f64), SimError> {
        let due = if self.delay.substeps() == 0 {
            command
        } else {
            self.delay.push(command)
        };
        let desired = self.desired_thrusts(&due, true);
        self.lag.apply(&mut self.rotor_thrusts, &desired);
        let (force_ge, thrust_gain) = ground_effect(
            &self.params.aero.ground_effect,
            self.state.pos_world.z,
            &self.ground_push_dir_world,
        );
        let (thrust, moment_body) = self.model.rotor_wrench(&self.rotor_thrusts);
        let mut inputs = Inputs {
            thrust: thrust * thrust_gain,
            moment_body: moment_body * thrust_gain,
            force_world: force_ge,
            torque_body: Vector3::zeros(),
        };
        if let Some(imp) = self.impulse.filter(|i| i.is_active(self.tick)) {
            inputs.force_world += imp.impulse.force_world;
            inputs.torque_body += imp.impulse.torque_body;
        }
        let h = self.params.integrator.dt;
        let mut next = self.integrate(&self.state, self.cable, &inputs, h, 1);
        let mut cable = self.model.cable_state(&next);
        let taut = |c: &Option<CableState>| c.is_some_and(|c| c.tension > 0.0);
        let refines = self.params.cable.transition_refinement > 1
            && self.params.integrator.scheme == Scheme::Rk4;
        if refines && taut(&cable) != taut(&self.cable) {
            // The cable went taut or slack inside this substep: redo it in micro-steps.
            let pieces = self.params.cable.transition_refinement;
            next = self.integrate(&self.state, self.cable, &inputs, h, pieces);
            cable = self.model.cable_state(&next);
        }
        if let Some(quantity) = next.first_non_finite() {
            self.halted = true;
            return Err(SimError::NonFinite {
                quantity,
                time: self.time(),
            });
        }
        let contacts = if self.params.aero.floor {
            floor(&self.model, &mut next)
        } else {
            Default::default()
        };
        if contacts.payload_on_floor || contacts.quad_on_floor {
            cable = self.model.cable_state(&next);
        }
        self.state = next;
        self.cable = cable;
        self.tick += 1;
        self.counters.substeps += 1;
        self.counters.ground_contacts += u64::from(contacts.quad_on_floor);
        let tension = self.tension();
        self.counters.taut_substeps += u64::from(tension > 0.0);
        Ok((contacts.quad_on_floor, tension))
    }

    /// `from` (with cable condition `cable`) advanced by `h` under `inputs`, in `pieces` equal
    /// integrator steps. Semi-implicit Euler is never refined: a changing step breaks the
    /// symplectic structure its bounded energy error relies on (measured: splitting a substep
    /// at the stretch's zero crossing tripled the energy error).
    #[inline(never)]
    fn integrate(
        &self,
        from: &State,
        cable: Option<CableState>,
        inputs: &Inputs,
        h: f64,
        pieces: u32,
    ) -> State {
        let scheme = self.params.integrator.scheme;
        let h = h / f64::from(pieces);
        let mut s = integrate(scheme, &self.model, from, cable, inputs, h);
        normalise(&self.model, &mut s);
        for _ in 1..pieces {
            s = integrate(
                scheme,
                &self.model,
                &s,
                self.model.cable_state(&s),
                inputs,
                h,
            );
            normalise(&self.model, &mut s);
        }
        s
    }
}
