//! The simulator's error types.

/// A parameter set that is refused when loaded.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ParamsError {
    /// A field outside its physical or numerical range.
    #[error("parameter `{field}` = {value} is out of range (allowed: {allowed})")]
    OutOfRange {
        /// Dotted path of the field, as in the TOML file.
        field: &'static str,
        /// The offending value.
        value: f64,
        /// The allowed range, in words.
        allowed: &'static str,
    },
    /// The cable is too stiff for the chosen substep and integrator.
    #[error(
        "cable.natural_frequency × integrator.dt = {omega_h:.3} is at or beyond the stability \
         limit {limit:.3} of the integrator: lower the frequency or the step"
    )]
    Unstable {
        /// ω_c·h.
        omega_h: f64,
        /// The largest ω_c·h accepted for this scheme and damping ratio.
        limit: f64,
    },
    /// The preset file could not be read.
    #[error("cannot read parameter file {path}")]
    Read {
        /// The path that was tried.
        path: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The preset is not valid TOML for `Params`.
    #[error("invalid parameter file: {message}")]
    Parse {
        /// The parser's message, naming the line and the field.
        message: String,
    },
}

/// A simulator step that could not be taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// A substep produced a non-finite state; the state before that substep is kept.
    #[error(
        "simulation produced a non-finite {quantity} at t = {time:.4} s; the step was not taken"
    )]
    NonFinite {
        /// Which state component went non-finite.
        quantity: &'static str,
        /// Simulation time at the start of the failed substep, s.
        time: f64,
    },
    /// A command with a NaN or infinite entry.
    #[error("command entry {index} is not finite ({value})")]
    NonFiniteCommand {
        /// Index of the entry in the command.
        index: usize,
        /// The value.
        value: f64,
    },
    /// The simulator failed earlier and must be reset before it steps again.
    #[error("simulator halted after an earlier failure; call reset first")]
    Halted,
}
