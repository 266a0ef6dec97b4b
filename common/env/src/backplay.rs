//! Backplay: training episodes started part of the way along a recorded flight (a reverse
//! curriculum).
//!
//! A backplay file holds flights that some controller flew to completion from hard starts
//! (`roverfly-eval recover --backplay`: the search's saving flights): each flight's draws (the
//! plant, the delay, the reference, the initial state) and the actions flown from its first
//! step to the end of the saving correction. Under `env.training.backplay_file` a fraction of
//! the training episodes ([`crate::TrainingConfig::backplay_fraction`]) draws one flight and a
//! step `k` uniform over `0..=steps`, flies the recorded actions open-loop up to `k` and hands
//! the episode to the policy there: from late along the flight the policy only has to finish
//! a rescue, from `k = 0` it meets the hard start itself. The physics between the start and
//! `k` is the recorded flight's to the bit (the actions fix it; no impulse disturbance is
//! drawn while replaying; sensor noise only changes what is observed).
//!
//! The file is gzip-compressed JSON (exact floats) and untrusted: bounded before it is read,
//! every field checked before it is used, and refused unless it was recorded under this
//! environment's action contract and policy step.

use std::io::Read as _;
use std::path::Path;

use nalgebra::{Quaternion, Vector3};
use roverfly_sim::{Params, State};
use serde::{Deserialize, Serialize};
use sha2::{Digest as _, Sha256};

use crate::config::{ActionConfig, DelayModel, EnvConfig};
use crate::randomization::Episode;
use crate::reference::Trajectory;
use crate::MAX_ACTION_DIM;

/// The format line every backplay file starts with.
pub const BACKPLAY_FORMAT: &str = "roverfly backplay flights, version 1";
/// No backplay file is larger, on disk or decompressed.
pub const MAX_BACKPLAY_BYTES: u64 = 256 << 20;
/// Flights per file at most.
pub const MAX_BACKPLAY_FLIGHTS: usize = 100_000;
/// Recorded steps per flight at most.
pub const MAX_BACKPLAY_STEPS: usize = 100_000;

/// A backplay file that cannot be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BackplayError {
    /// The file could not be read or written.
    #[error("backplay file {path}: {source}")]
    Io {
        /// The path tried.
        path: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The file is larger than [`MAX_BACKPLAY_BYTES`].
    #[error("backplay file {path}: {what} more than {MAX_BACKPLAY_BYTES} bytes")]
    TooLarge {
        /// The path.
        path: String,
        /// What was too large.
        what: String,
    },
    /// Not a backplay file, or one with a field out of bounds.
    #[error("backplay file {path}: {message}")]
    Format {
        /// The path (or `<bytes>`).
        path: String,
        /// What is wrong, naming the flight and field.
        message: String,
    },
    /// A sound file recorded under another environment than this one.
    #[error("backplay file {path}: {message}")]
    Mismatch {
        /// The path.
        path: String,
        /// What differs.
        message: String,
    },
    /// Its SHA-256 is not the one the configuration pins.
    #[error(
        "backplay file {path} has SHA-256 {found}, the configuration pins {pinned} \
         (training.backplay_sha256)"
    )]
    Digest {
        /// The path.
        path: String,
        /// The file's digest.
        found: String,
        /// The pinned one.
        pinned: String,
    },
}

/// One recorded flight as written: the episode's draws and the actions flown.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackplayFlight {
    /// Where it came from (suite, seed, stream), for the reader.
    pub source: String,
    /// The plant.
    pub params: Params,
    /// The episode's input delay, s.
    pub delay: f64,
    /// The reference.
    pub trajectory: Trajectory,
    /// The initial state: x_Q, v_Q, the attitude quaternion (w, i, j, k), Ω, x_P, v_P.
    pub initial: [f64; 19],
    /// Effective payload mass, kg (0 without a free payload).
    pub payload_mass: f64,
    /// Effective cable length, m (0 without a free payload).
    pub cable_length: f64,
    /// The actions flown from the episode's first step, `steps × action_dim`, row-major.
    pub actions: Vec<f32>,
}

impl BackplayFlight {
    /// The flight of `episode` with `actions` (row-major, `action_dim` per step).
    pub fn new(source: &str, episode: &Episode, actions: Vec<f32>) -> Self {
        let s = &episode.initial;
        let q = s.attitude;
        let mut initial = [0.0; 19];
        let parts: [&[f64]; 6] = [
            s.pos_world.as_slice(),
            s.vel_world.as_slice(),
            &[q.w, q.i, q.j, q.k],
            s.omega_body.as_slice(),
            s.payload_pos_world.as_slice(),
            s.payload_vel_world.as_slice(),
        ];
        let mut k = 0;
        for p in parts {
            for &x in p {
                initial[k] = x;
                k += 1;
            }
        }
        Self {
            source: source.to_owned(),
            params: episode.params.clone(),
            delay: episode.delay,
            trajectory: episode.trajectory,
            initial,
            payload_mass: episode.payload_mass,
            cable_length: episode.cable_length,
            actions,
        }
    }

    /// The episode's draws.
    pub fn episode(&self) -> Episode {
        let v = |i: usize| Vector3::new(self.initial[i], self.initial[i + 1], self.initial[i + 2]);
        let a = &self.initial;
        Episode {
            params: self.params.clone(),
            delay: self.delay,
            trajectory: self.trajectory,
            initial: State {
                pos_world: v(0),
                vel_world: v(3),
                attitude: Quaternion::new(a[6], a[7], a[8], a[9]),
                omega_body: v(10),
                payload_pos_world: v(13),
                payload_vel_world: v(16),
            },
            payload_mass: self.payload_mass,
            cable_length: self.cable_length,
        }
    }
}

/// A backplay file's document.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Document {
    format: String,
    /// The action contract the flights were flown under.
    action: ActionConfig,
    /// The policy step they were flown at, s.
    policy_dt: f64,
    flights: Vec<BackplayFlight>,
}

/// Recorded flights to start training episodes from, checked and ready to fly.
#[derive(Debug, Clone, PartialEq)]
pub struct Backplay {
    action: ActionConfig,
    policy_dt: f64,
    flights: Vec<BackplayFlight>,
    episodes: Vec<Episode>,
    digest: String,
}

impl Backplay {
    /// Flights recorded under `env` (its action contract and policy step).
    pub fn new(env: &EnvConfig, flights: Vec<BackplayFlight>) -> Result<Self, BackplayError> {
        Self::checked(
            "<new>",
            Document {
                format: BACKPLAY_FORMAT.to_owned(),
                action: env.action.clone(),
                policy_dt: env.policy_dt(),
                flights,
            },
        )
    }

    /// The flights of `parts`, in order, as one file; refused unless all were flown under the
    /// same action contract and policy step.
    pub fn merged(parts: &[Backplay]) -> Result<Self, BackplayError> {
        let Some(first) = parts.first() else {
            return Err(BackplayError::Format {
                path: "<merge>".to_owned(),
                message: "nothing to merge".to_owned(),
            });
        };
        for (i, p) in parts.iter().enumerate().skip(1) {
            if p.action != first.action || p.policy_dt.to_bits() != first.policy_dt.to_bits() {
                return Err(BackplayError::Mismatch {
                    path: "<merge>".to_owned(),
                    message: format!(
                        "part {i} was flown under another [env.action] table or policy step \
                         than part 0"
                    ),
                });
            }
        }
        Self::checked(
            "<merge>",
            Document {
                format: BACKPLAY_FORMAT.to_owned(),
                action: first.action.clone(),
                policy_dt: first.policy_dt,
                flights: parts.iter().flat_map(|p| p.flights.clone()).collect(),
            },
        )
    }

    /// Flights in the file.
    pub fn len(&self) -> usize {
        self.flights.len()
    }

    /// Whether there are none (a file never holds none).
    pub fn is_empty(&self) -> bool {
        self.flights.is_empty()
    }

    /// Flight `i` as recorded, and its episode.
    pub fn flight(&self, i: usize) -> Option<(&BackplayFlight, &Episode)> {
        Some((self.flights.get(i)?, self.episodes.get(i)?))
    }

    /// Recorded steps of flight `i` (0 past the file).
    pub fn flight_steps(&self, i: usize) -> usize {
        self.flights
            .get(i)
            .map_or(0, |f| f.actions.len() / self.action_dim())
    }

    /// Recorded steps of every flight together.
    pub fn steps(&self) -> usize {
        (0..self.flights.len()).map(|i| self.flight_steps(i)).sum()
    }

    /// Action entries per step.
    pub fn action_dim(&self) -> usize {
        self.action.dim()
    }

    /// SHA-256 of the document as written, hex.
    pub fn digest(&self) -> &str {
        &self.digest
    }

    /// The document's bytes (uncompressed JSON; [`Self::from_bytes`] reads them back).
    pub fn to_bytes(&self) -> Result<Vec<u8>, BackplayError> {
        serde_json::to_vec(&Document {
            format: BACKPLAY_FORMAT.to_owned(),
            action: self.action.clone(),
            policy_dt: self.policy_dt,
            flights: self.flights.clone(),
        })
        .map_err(|e| BackplayError::Format {
            path: "<bytes>".to_owned(),
            message: e.to_string(),
        })
    }

    /// Refused unless the flights were flown under `env`'s action contract (the whole
    /// `[env.action]` table) at its policy step, with its delay model's determinism.
    pub fn check_env(&self, env: &EnvConfig, path: &str) -> Result<(), BackplayError> {
        let mismatch = |message: String| {
            Err(BackplayError::Mismatch {
                path: path.to_owned(),
                message,
            })
        };
        if env.action.delay == DelayModel::ReferenceQueue {
            return mismatch(
                "backplay needs action.delay = \"clean\": the reference queue redraws its delays \
                 at every step, so a recorded flight would not fly again as recorded"
                    .to_owned(),
            );
        }
        if self.action != env.action {
            return mismatch(format!(
                "the flights were flown under another [env.action] table ({:?}) than this \
                 environment's ({:?})",
                self.action, env.action
            ));
        }
        if self.policy_dt.to_bits() != env.policy_dt().to_bits() {
            return mismatch(format!(
                "the flights were flown at a {} s policy step, this environment steps {} s",
                self.policy_dt,
                env.policy_dt()
            ));
        }
        for (i, f) in self.flights.iter().enumerate() {
            let p = &f.params.integrator;
            if *p != env.sim.integrator {
                return mismatch(format!(
                    "flight {i} ({}) was integrated under {p:?}, this environment under {:?}",
                    f.source, env.sim.integrator
                ));
            }
            let steps = f.actions.len() / self.action_dim();
            if steps > env.episode_steps as usize {
                return mismatch(format!(
                    "flight {i} ({}) records {steps} steps, longer than this environment's \
                     {}-step episode",
                    f.source, env.episode_steps
                ));
            }
        }
        Ok(())
    }

    fn checked(path: &str, doc: Document) -> Result<Self, BackplayError> {
        let bad = |message: String| {
            Err(BackplayError::Format {
                path: path.to_owned(),
                message,
            })
        };
        if doc.format != BACKPLAY_FORMAT {
            return bad(format!(
                "format {:?}, expected {BACKPLAY_FORMAT:?}",
                doc.format
            ));
        }
        if doc.flights.is_empty() || doc.flights.len() > MAX_BACKPLAY_FLIGHTS {
            return bad(format!(
                "{} flights, 1..={MAX_BACKPLAY_FLIGHTS} allowed",
                doc.flights.len()
            ));
        }
        if !(doc.policy_dt.is_finite() && doc.policy_dt > 0.0) {
            return bad(format!("policy_dt {}: a positive step", doc.policy_dt));
        }
        let a = doc.action.dim();
        if a == 0 || a > MAX_ACTION_DIM {
            return bad(format!("action dimension {a}"));
        }
        let mut episodes = Vec::with_capacity(doc.flights.len());
        for (i, f) in doc.flights.iter().enumerate() {
            let name = format!("flight {i} ({})", f.source);
            if f.source.len() > 1024 {
                return bad(format!(
                    "flight {i}: a source name of {} bytes",
                    f.source.len()
                ));
            }
            if f.actions.len() % a != 0 || f.actions.len() / a > MAX_BACKPLAY_STEPS {
                return bad(format!(
                    "{name}: {} action entries, a whole number of {a}-entry steps, at most \
                     {MAX_BACKPLAY_STEPS}",
                    f.actions.len()
                ));
            }
            if let Some((k, x)) = f
                .actions
                .iter()
                .enumerate()
                .find(|(_, x)| !(x.is_finite() && (-1.0..=1.0).contains(*x)))
            {
                return bad(format!(
                    "{name}: action entry {k} is {x}, not a finite action in [-1, 1]"
                ));
            }
            if let Some((k, x)) = f.initial.iter().enumerate().find(|(_, x)| !x.is_finite()) {
                return bad(format!("{name}: initial state entry {k} is {x}"));
            }
            let qn = f.initial[6..10].iter().map(|x| x * x).sum::<f64>().sqrt();
            if (qn - 1.0).abs() > 1e-6 {
                return bad(format!(
                    "{name}: the initial attitude quaternion has norm {qn}, not 1"
                ));
            }
            if !(f.delay.is_finite() && (0.0..=1.0).contains(&f.delay)) {
                return bad(format!("{name}: delay {} s, 0..=1 s", f.delay));
            }
            if let Err(e) = f.params.validate() {
                return bad(format!("{name}: the plant is refused: {e}"));
            }
            let free = f.params.has_free_payload();
            let (m, l) = if free {
                (f.params.payload.mass, f.params.payload.cable_length)
            } else {
                (0.0, 0.0)
            };
            if f.payload_mass.to_bits() != m.to_bits() || f.cable_length.to_bits() != l.to_bits() {
                return bad(format!(
                    "{name}: payload {} kg on {} m, its plant says {m} kg on {l} m",
                    f.payload_mass, f.cable_length
                ));
            }
            if let Err(m) = f.trajectory.check() {
                return bad(format!("{name}: the reference is refused: {m}"));
            }
            episodes.push(f.episode());
        }
        let mut b = Self {
            action: doc.action,
            policy_dt: doc.policy_dt,
            flights: doc.flights,
            episodes,
            digest: String::new(),
        };
        let h = Sha256::digest(b.to_bytes()?);
        b.digest = h.iter().map(|x| format!("{x:02x}")).collect();
        Ok(b)
    }

    /// Writes the file, gzip-compressed, through a temporary file renamed into place.
    pub fn write(&self, path: &Path) -> Result<(), BackplayError> {
        use std::io::Write as _;
        let io = |source| BackplayError::Io {
            path: path.display().to_string(),
            source,
        };
        let mut z = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
        z.write_all(&self.to_bytes()?).map_err(io)?;
        let bytes = z.finish().map_err(io)?;
        write_replacing(path, &bytes).map_err(io)
    }

    /// Reads and checks the file at `path` (gzip-compressed), refusing one larger than
    /// [`MAX_BACKPLAY_BYTES`] on disk or decompressed before reading past the bound.
    pub fn read(path: &Path) -> Result<Self, BackplayError> {
        let name = path.display().to_string();
        let io = |source| BackplayError::Io {
            path: name.clone(),
            source,
        };
        let f = std::fs::File::open(path).map_err(io)?;
        let on_disk = f.metadata().map_err(io)?.len();
        if on_disk > MAX_BACKPLAY_BYTES {
            return Err(BackplayError::TooLarge {
                path: name,
                what: format!("{on_disk} bytes on disk,"),
            });
        }
        let mut buf = Vec::new();
        flate2::read::GzDecoder::new(f)
            .take(MAX_BACKPLAY_BYTES + 1)
            .read_to_end(&mut buf)
            .map_err(|e| BackplayError::Format {
                path: name.clone(),
                message: format!("not a gzip-compressed backplay file: {e}"),
            })?;
        if buf.len() as u64 > MAX_BACKPLAY_BYTES {
            return Err(BackplayError::TooLarge {
                path: name,
                what: "it decompresses to".to_owned(),
            });
        }
        Self::from_bytes(&name, &buf)
    }

    /// Checks an uncompressed document.
    pub fn from_bytes(path: &str, bytes: &[u8]) -> Result<Self, BackplayError> {
        let doc: Document = serde_json::from_slice(bytes).map_err(|e| BackplayError::Format {
            path: path.to_owned(),
            message: format!("not a backplay document: {e}"),
        })?;
        Self::checked(path, doc)
    }

    /// Reads the file `env.training.backplay_file` names, checks it against `env` and against
    /// the pinned digest (`training.backplay_sha256`) if there is one; `None` when unset.
    pub fn for_env(env: &EnvConfig) -> Result<Option<Self>, BackplayError> {
        let Some(file) = &env.training.backplay_file else {
            return Ok(None);
        };
        let b = Self::read(Path::new(file)).map_err(|e| match e {
            BackplayError::Io { path, source } if source.kind() == std::io::ErrorKind::NotFound => {
                let cwd = std::env::current_dir()
                    .map(|d| d.display().to_string())
                    .unwrap_or_else(|_| "?".to_owned());
                BackplayError::Io {
                    path: format!(
                        "{path} (training.backplay_file; relative paths are taken from the \
                         working directory, {cwd}, on every host that runs environments)"
                    ),
                    source,
                }
            }
            other => other,
        })?;
        if let Some(pinned) = &env.training.backplay_sha256 {
            if !pinned.eq_ignore_ascii_case(&b.digest) {
                return Err(BackplayError::Digest {
                    path: file.clone(),
                    found: b.digest.clone(),
                    pinned: pinned.clone(),
                });
            }
        }
        b.check_env(env, file)?;
        Ok(Some(b))
    }
}

/// Writes `bytes` to `path` through a temporary file beside it (`path` + `.tmp`), synced and
/// renamed into place: a reader sees the old file or the whole new one, and a failed write
/// leaves nothing half-written under either name.
pub fn write_replacing(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write as _;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}
