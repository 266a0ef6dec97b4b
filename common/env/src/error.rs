//! The environment's error types (and the simulator's, re-exported).

pub use roverfly_sim::error::{ParamsError, SimError};

/// A configuration that is refused when loaded.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// A field outside its allowed range, or inconsistent with another field.
    #[error("`{field}` = {value} is not allowed (allowed: {allowed})")]
    Invalid {
        /// Dotted path of the field, as in the TOML file.
        field: String,
        /// The offending value, as written.
        value: String,
        /// What is allowed, in words.
        allowed: String,
    },
    /// Not valid TOML, or a key or type the configuration does not have.
    #[error("invalid configuration: {message}")]
    Parse {
        /// The parser's message, naming the line and the key.
        message: String,
    },
    /// A configuration file could not be read.
    #[error("cannot read configuration file {path}")]
    Read {
        /// The path that was tried.
        path: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A malformed `--set key=value` override.
    #[error("override `{spec}`: {message}")]
    Override {
        /// The override as given.
        spec: String,
        /// What is wrong with it.
        message: String,
    },
    /// The simulator section (`sim`) is refused.
    #[error("`sim`: {0}")]
    Sim(#[from] ParamsError),
    /// `training.backplay_file` could not be used.
    #[error("`training.backplay_file`: {0}")]
    Backplay(#[from] crate::backplay::BackplayError),
}

impl ConfigError {
    /// An [`ConfigError::Invalid`] for `field`.
    pub fn invalid(
        field: impl Into<String>,
        value: impl std::fmt::Display,
        allowed: impl Into<String>,
    ) -> Self {
        Self::Invalid {
            field: field.into(),
            value: value.to_string(),
            allowed: allowed.into(),
        }
    }
}

/// An environment step or reset that could not be taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum EnvError {
    /// The action slice has the wrong length.
    #[error("action has {got} entries, the environment takes {expected}")]
    ActionLength {
        /// Entries the action space has.
        expected: usize,
        /// Entries given.
        got: usize,
    },
    /// An action entry is NaN or infinite (a policy bug: it is refused, not clipped).
    #[error("action entry {index} of environment {env} is not finite ({value})")]
    NonFiniteAction {
        /// Environment index in the batch (0 for a single environment).
        env: usize,
        /// Entry index.
        index: usize,
        /// The value.
        value: f32,
    },
    /// A buffer passed in has the wrong length.
    #[error("{what} has {got} entries, expected {expected}")]
    BufferLength {
        /// Which buffer.
        what: &'static str,
        /// Entries expected.
        expected: usize,
        /// Entries given.
        got: usize,
    },
    /// A randomised episode produced parameters the simulator refuses (a range in the
    /// configuration that reaches outside physical sense).
    #[error("randomised simulator parameters refused: {0}")]
    Params(String),
    /// A backplay flight asked for past the end of its file.
    #[error("backplay flight {index}: the file holds {flights}")]
    NoBackplayFlight {
        /// The index asked for.
        index: usize,
        /// Flights in the file.
        flights: usize,
    },
}
