//! The training configuration: one TOML document, layered like the environment's (defaults,
//! then the file, then `--set key=value`), with the environment under `[env]`.

use std::path::Path;

use roverfly_common::config;
use roverfly_common::env::{EnvConfig, ObsLayout};
use roverfly_common::net::NetConfig;
use roverfly_common::policy::{ActorCritic, PolicyConfig};
use roverfly_common::wire::TrajectoryChunk;
use roverfly_common::ConfigError;
use serde::{Deserialize, Serialize};

use crate::ppo::PpoConfig;

/// Most network parameters a run may have (2^24, 64 MB in f32; the paper's network has about
/// 0.1 M): larger ones take minutes to initialise and gigabytes to train.
pub const MAX_PARAMETERS: usize = 1 << 24;

/// The default configuration the README's first command trains (`configs/default.toml`).
pub const DEFAULT_CONFIG: &str = include_str!("../../configs/default.toml");

/// Where a run without `--config` could be fooled: `configs/default.toml` under `dir` (the
/// working directory) exists and differs from the copy compiled into this binary (a binary
/// built before the file last changed). Returns the warning to log; `None` where the file is
/// absent, unreadable or the same.
pub fn stale_default_warning(dir: &std::path::Path) -> Option<String> {
    let path = dir.join("configs").join("default.toml");
    let on_disk = std::fs::read_to_string(&path).ok()?;
    (on_disk != DEFAULT_CONFIG).then(|| {
        format!(
            "{} differs from the default compiled into this binary, which this run trains \
             (the binary predates the file's last change): pass --config {} to train the \
             file, or rebuild",
            path.display(),
            path.display()
        )
    })
}

/// How experience is collected.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RolloutConfig {
    /// Environments per actor.
    pub num_envs: usize,
    /// Actor workers (threads in local mode).
    pub actors: usize,
    /// Steps per environment per chunk (a batch is one chunk from every actor).
    pub steps_per_env: usize,
    /// Chunks whose policy is more than this many versions old are dropped.
    pub max_policy_lag: u64,
    /// Actors wait for the new policy after each chunk (strictly on-policy). Off: actors keep
    /// acting with the newest weights they hold, and the learner takes lagged chunks.
    pub synchronous: bool,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        Self {
            num_envs: 64,
            actors: 1,
            steps_per_env: 64,
            max_policy_lag: 1,
            synchronous: true,
        }
    }
}

/// Checkpointing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CheckpointConfig {
    /// Write a checkpoint every this many updates (and always at exit).
    pub every_updates: u64,
    /// Checkpoints kept (oldest deleted first).
    pub keep: usize,
}

impl Default for CheckpointConfig {
    fn default() -> Self {
        Self {
            every_updates: 50,
            keep: 3,
        }
    }
}

/// Periodic deterministic evaluation during training (held-out environment streams).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Evaluate every this many updates (0: never).
    pub every_updates: u64,
    /// Episodes per evaluation (run as one batch).
    pub episodes: usize,
    /// Seed of the evaluation environments (disjoint from the training seed's streams).
    pub seed: u64,
    /// Changes to the training environment for evaluation, as `key=value` paths inside
    /// `[env]` (e.g. `"initial.cable_tilt=0"` for the paper's hover protocol).
    pub env: Vec<String>,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            every_updates: 10,
            episodes: 16,
            seed: 1_000_003,
            env: Vec::new(),
        }
    }
}

/// Logging.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Write update metrics every this many updates.
    pub every_updates: u64,
    /// Show a progress bar (off when stderr is not a terminal, regardless).
    pub progress_bar: bool,
}

impl Default for LogConfig {
    fn default() -> Self {
        Self {
            every_updates: 1,
            progress_bar: true,
        }
    }
}

/// Everything but the environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct Settings {
    run_name: String,
    seed: u64,
    total_env_steps: u64,
    rollout: RolloutConfig,
    ppo: PpoConfig,
    policy: PolicyConfig,
    checkpoint: CheckpointConfig,
    log: LogConfig,
    eval: EvalConfig,
    net: NetConfig,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            run_name: "default".to_owned(),
            seed: 1,
            total_env_steps: 8_000_000,
            rollout: RolloutConfig::default(),
            ppo: PpoConfig::default(),
            policy: PolicyConfig::default(),
            checkpoint: CheckpointConfig::default(),
            log: LogConfig::default(),
            eval: EvalConfig::default(),
            net: NetConfig::default(),
        }
    }
}

/// The resolved training configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Run name: the folder under the runs directory.
    pub run_name: String,
    /// Seed of everything (network init, environments, action sampling, shuffling).
    pub seed: u64,
    /// Train until this many environment steps.
    pub total_env_steps: u64,
    /// Experience collection.
    pub rollout: RolloutConfig,
    /// PPO.
    pub ppo: PpoConfig,
    /// Network.
    pub policy: PolicyConfig,
    /// Checkpoints.
    pub checkpoint: CheckpointConfig,
    /// Logging.
    pub log: LogConfig,
    /// Periodic evaluation.
    pub eval: EvalConfig,
    /// Zenoh transport of the distributed mode (unused by `--local`; not part of the hash).
    pub net: NetConfig,
    /// The environment.
    pub env: EnvConfig,
}

/// The `[env]` table of the embedded `configs/default.toml`, without its backplay settings:
/// like `[ppo.demonstrations]`, the default's flights are not what a file of its own asks for
/// unless it names them.
fn default_env_table() -> Result<toml::Table, ConfigError> {
    let mut t = match config::parse_table(DEFAULT_CONFIG)?.remove("env") {
        Some(toml::Value::Table(t)) => t,
        _ => toml::Table::new(),
    };
    if let Some(toml::Value::Table(tr)) = t.get_mut("training") {
        tr.retain(|k, _| !k.starts_with("backplay_"));
    }
    Ok(t)
}

/// Prefixes the field (or override) an error names with where it sits.
fn located(e: ConfigError, at: &str) -> ConfigError {
    match e {
        ConfigError::Invalid {
            field,
            value,
            allowed,
        } => ConfigError::Invalid {
            field: format!("{at}{field}"),
            value,
            allowed,
        },
        ConfigError::Override { spec, message } => ConfigError::Override {
            spec: format!("{at}{spec}"),
            message,
        },
        other => other,
    }
}

/// The text of the configuration file `path`.
fn read_text(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.display().to_string(),
        source,
    })
}

/// A parse error of the file `path`, with the file named.
fn in_file(path: &Path, e: ConfigError) -> ConfigError {
    match e {
        ConfigError::Parse { message } => ConfigError::Parse {
            message: format!("{}: {message}", path.display()),
        },
        other => other,
    }
}

impl TrainConfig {
    /// Parses TOML `text` (empty: all defaults) with `overrides` on top, and validates.
    pub fn from_toml_str(text: &str, overrides: &[String]) -> Result<Self, ConfigError> {
        Self::from_table(config::parse_table(text)?, overrides)
    }

    /// A run's configuration as an evaluation reads it: the `[net]` table (the Zenoh session
    /// and the message bounds) plays no part in flying a policy, so it is left at its
    /// defaults, and a run whose `[net]` a later version refuses (one configured before a
    /// bound existed) still evaluates. Everything else is read and checked as for training.
    pub fn from_file_for_evaluation(path: &Path) -> Result<Self, ConfigError> {
        let text = read_text(path)?;
        config::parse_table(&text)
            .and_then(|mut table| {
                table.remove("net");
                Self::from_table(table, &[])
            })
            .map_err(|e| in_file(path, e))
    }

    /// [`Self::from_toml_str`] on a parsed table.
    fn from_table(mut table: toml::Table, overrides: &[String]) -> Result<Self, ConfigError> {
        // Without an [env] table: the default file's environment (the recipe's changes to the
        // paper profile), under the overrides. With one: that table on its profile's preset.
        if !table.contains_key("env") {
            table.insert("env".to_owned(), toml::Value::Table(default_env_table()?));
        }
        for spec in overrides {
            config::apply_override(&mut table, spec)?;
        }
        let env_table = match table.remove("env") {
            None => toml::Table::new(),
            Some(toml::Value::Table(t)) => t,
            Some(other) => {
                return Err(ConfigError::invalid("env", other, "a table ([env])"));
            }
        };
        let env =
            EnvConfig::from_table_with_overrides(env_table, &[]).map_err(|e| located(e, "env."))?;
        let mut base = config::to_table(&Settings::default())?;
        config::merge(&mut base, table);
        let s: Settings = config::from_table(base)?;
        let cfg = Self {
            run_name: s.run_name,
            seed: s.seed,
            total_env_steps: s.total_env_steps,
            rollout: s.rollout,
            ppo: s.ppo,
            policy: s.policy,
            checkpoint: s.checkpoint,
            log: s.log,
            eval: s.eval,
            net: s.net,
            env,
        };
        cfg.validate()?;
        cfg.eval_env()?;
        Ok(cfg)
    }

    /// The evaluation environment: the training environment without its training emphasis
    /// (`randomization.payload_corner_fraction`, `randomization.no_payload_fraction` and the
    /// `[env.training]` table), with
    /// `eval.env` applied; `eval.env` may not set training-only settings.
    pub fn eval_env(&self) -> Result<EnvConfig, ConfigError> {
        let table = config::to_table(&self.env.without_training_emphasis())?;
        let env = EnvConfig::from_table_with_overrides(table, &self.eval.env)
            .map_err(|e| located(e, "eval.env: "))?;
        // Whatever `without_training_emphasis` removes, `eval.env` may not put back.
        if env != env.without_training_emphasis() {
            return Err(ConfigError::invalid(
                "eval.env",
                format!("{:?}", self.eval.env),
                "changes of the evaluation environment, not of training.* or the \
                 randomisation's corner and no-payload fractions (training-only settings never \
                 act in an evaluation)",
            ));
        }
        Ok(env)
    }

    /// Reads a file (see [`Self::from_toml_str`]).
    pub fn from_file(path: &Path, overrides: &[String]) -> Result<Self, ConfigError> {
        let text = read_text(path)?;
        Self::from_toml_str(&text, overrides).map_err(|e| in_file(path, e))
    }

    /// Refuses nonsense with the field named.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let name_ok = !self.run_name.is_empty()
            && self
                .run_name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
            && !self.run_name.starts_with('.');
        if !name_ok {
            return Err(ConfigError::invalid(
                "run_name",
                &self.run_name,
                "letters, digits, '-', '_' and '.', not starting with '.'",
            ));
        }
        self.net.validate()?;
        let r = &self.rollout;
        if !(1..=65_536).contains(&r.num_envs) {
            return Err(ConfigError::invalid(
                "rollout.num_envs",
                r.num_envs,
                "1..=65536",
            ));
        }
        if !(1..=256).contains(&r.actors) {
            return Err(ConfigError::invalid("rollout.actors", r.actors, "1..=256"));
        }
        if !(1..=100_000).contains(&r.steps_per_env) {
            return Err(ConfigError::invalid(
                "rollout.steps_per_env",
                r.steps_per_env,
                "1..=100000",
            ));
        }
        if self.total_env_steps == 0 {
            return Err(ConfigError::invalid("total_env_steps", 0, ">= 1"));
        }
        if self.checkpoint.every_updates == 0 || self.log.every_updates == 0 {
            return Err(ConfigError::invalid(
                "checkpoint.every_updates / log.every_updates",
                0,
                ">= 1",
            ));
        }
        self.ppo.validate()?;
        if let Some(dc) = &self.ppo.demonstrations {
            let a = self.env.action.dim();
            if !dc.action_weights.is_empty() && dc.action_weights.len() != a {
                return Err(ConfigError::invalid(
                    "ppo.demonstrations.action_weights",
                    format!("{} entries", dc.action_weights.len()),
                    format!("one per action entry ({a} for env.action.kind)"),
                ));
            }
        }
        self.policy.validate()?;
        self.env.validate()
    }

    /// Refuses, by name, a run that cannot fit: a network over [`MAX_PARAMETERS`], or a
    /// batch, environments, network and (distributed) inbox over the memory this process may
    /// still use ([`roverfly_common::resources`]). Called before anything large is allocated.
    pub fn check_resources(
        &self,
        layout: &ObsLayout,
        distributed: bool,
    ) -> Result<(), ConfigError> {
        let params: usize = ActorCritic::parameter_shapes(&self.policy, layout)
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum();
        if params > MAX_PARAMETERS {
            return Err(ConfigError::invalid(
                "policy (actor_hidden, critic_hidden, encoders)",
                format!("{params} parameters"),
                format!("at most {MAX_PARAMETERS} parameters"),
            ));
        }
        let r = &self.rollout;
        let per_step = TrajectoryChunk::bytes_per_env_step(layout.dim, layout.action_dim);
        let batch = (self.batch_steps() as u64).saturating_mul(per_step);
        // The actors' chunks in flight and in the channel, the batch, its flattened copy and
        // the update's buffers: about six batches; every parameter about eight times (weights,
        // gradients, two Adam moments, bf16 copies, snapshots); each environment 64 KiB.
        let envs = (r.actors as u64) * (r.num_envs as u64) * 65_536;
        let mut need = batch
            .saturating_mul(6)
            .saturating_add((params as u64).saturating_mul(32))
            .saturating_add(envs);
        let mut what = format!(
            "rollout.actors × num_envs × steps_per_env = {} × {} × {} env steps of {} observation \
             entries, with a {params}-parameter network",
            r.actors, r.num_envs, r.steps_per_env, layout.dim
        );
        if distributed {
            self.check_message_sizes(layout, params)?;
            let inbox = (self.net.inbox_messages as u64) * (self.net.max_message_bytes as u64);
            need = need.saturating_add(inbox);
            what.push_str(&format!(
                " and a net.inbox_messages × net.max_message_bytes = {} × {} byte inbox",
                self.net.inbox_messages, self.net.max_message_bytes
            ));
        }
        roverfly_common::resources::check_memory(&what, need)
            .map_err(|m| ConfigError::invalid("memory", format!("{:.2} GB", need as f64 / 1e9), m))
    }

    /// Refuses a run whose trajectory chunks or weight snapshots would not fit
    /// `net.max_message_bytes`: the learner would refuse every chunk as oversized, and Zenoh
    /// would drop every snapshot before an actor saw it.
    fn check_message_sizes(&self, layout: &ObsLayout, params: usize) -> Result<(), ConfigError> {
        let max = self.net.max_message_bytes as u64;
        let r = &self.rollout;
        let steps = (r.num_envs as u64).saturating_mul(r.steps_per_env as u64);
        // The per-step arrays, and for the header, the last values and a finished episode's
        // statistics per environment a generous 1 KiB each.
        let chunk = steps
            .saturating_mul(TrajectoryChunk::bytes_per_env_step(
                layout.dim,
                layout.action_dim,
            ))
            .saturating_add((r.num_envs as u64).saturating_mul(1024));
        if chunk > max {
            return Err(ConfigError::invalid(
                "rollout.num_envs × steps_per_env",
                format!(
                    "{} × {} env steps: trajectory chunks of about {chunk} bytes",
                    r.num_envs, r.steps_per_env
                ),
                format!("chunks within net.max_message_bytes = {max}"),
            ));
        }
        // f32 weights, the normaliser's f64 mean and variance, and the header's JSON.
        let snapshot = (params as u64)
            .saturating_mul(4)
            .saturating_add((layout.dim as u64).saturating_mul(16))
            .saturating_add(64 * 1024);
        if snapshot > max {
            return Err(ConfigError::invalid(
                "policy (actor_hidden, critic_hidden, encoders)",
                format!("{params} parameters: weight snapshots of about {snapshot} bytes"),
                format!("snapshots within net.max_message_bytes = {max}"),
            ));
        }
        Ok(())
    }

    /// Env steps in one batch (one chunk from every actor).
    pub fn batch_steps(&self) -> usize {
        self.rollout.actors * self.rollout.num_envs * self.rollout.steps_per_env
    }

    /// The resolved configuration as TOML (written next to the run's metrics).
    pub fn to_toml(&self) -> Result<String, ConfigError> {
        toml::to_string(self).map_err(|e| ConfigError::Parse {
            message: e.to_string(),
        })
    }

    /// A stable hash of the resolved configuration (FNV-1a over its TOML), hex.
    pub fn hash(&self) -> String {
        let mut c = self.clone();
        c.net = NetConfig::default();
        let text = c.to_toml().unwrap_or_default();
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in text.bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
        format!("{h:016x}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use roverfly_common::env::RewardTerm;

    /// One source of defaults: an empty configuration file trains exactly what the embedded
    /// `configs/default.toml` (the README's first command) trains, less its behaviour-cloning
    /// term and its backplay flights, whose files belong to the repository, not to the
    /// structs, and with the paper's
    /// network, which stays the structs' default, where the file flies the study's flat MLP.
    #[test]
    fn the_built_in_defaults_are_the_embedded_default_file() {
        let empty = TrainConfig::from_toml_str("", &[]).expect("empty config");
        let mut file = TrainConfig::from_toml_str(DEFAULT_CONFIG, &[]).expect("default.toml");
        assert!(empty.ppo.demonstrations.is_none());
        assert!(
            file.ppo.demonstrations.take().is_some(),
            "the default imitates the study's demonstrations"
        );
        // Nor does it start from the default's backplay flights.
        assert_eq!(empty.env.training.backplay_file, None);
        let tr = &mut file.env.training;
        assert!(tr.backplay_file.take().is_some(), "the default backplays");
        (
            tr.backplay_fraction,
            tr.backplay_seconds,
            tr.backplay_after_updates,
        ) = (None, None, None);
        assert_eq!(empty.policy, PolicyConfig::default());
        assert_eq!(
            file.policy,
            PolicyConfig::reference(),
            "the default flies the reference code's flat MLP"
        );
        file.policy = PolicyConfig::default();
        assert_eq!(
            (
                file.env.sim.rate_controller.ki,
                file.env.sim.rate_controller.integral_limit
            ),
            ([1.0, 1.0, 0.2], [0.5, 0.5, 0.1]),
            "the default's rate-loop integral"
        );
        let scales = &file.env.reward.scales;
        assert_eq!(
            (scales[RewardTerm::ActionRate], scales[RewardTerm::BodyRate]),
            (1.0, 0.5),
            "the default's smoothness scales"
        );
        assert_eq!(file.env.observation.history, 1, "the default's history");
        assert_eq!(
            empty, file,
            "configs/default.toml and the structs' defaults differ"
        );
        assert_eq!(empty.hash(), file.hash());
    }

    /// `configs/ppo.toml` is the default recipe without the study's seven additions (the
    /// behaviour-cloning term, the no-payload emphasis, the flat MLP, the stronger rate-loop
    /// integral, the unsaturated smoothness scales, one step of history, and the corner and
    /// start-tilt emphasis): the plain recipe, for runs that change what the demonstrations
    /// were recorded under.
    #[test]
    fn the_plain_recipe_is_the_default_less_its_eight_additions() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/ppo.toml");
        let plain = TrainConfig::from_file(std::path::Path::new(path), &[]).expect("ppo.toml");
        let mut d = TrainConfig::from_toml_str(DEFAULT_CONFIG, &["run_name=ppo".to_owned()])
            .expect("default.toml");
        assert_eq!(d.env.randomization.no_payload_fraction, 0.2);
        d.ppo.demonstrations = None;
        d.env.randomization.no_payload_fraction = 0.0;
        assert_eq!(d.policy, PolicyConfig::reference());
        d.policy = PolicyConfig::default();
        assert_ne!(d.env.sim.rate_controller, plain.env.sim.rate_controller);
        d.env.sim.rate_controller = plain.env.sim.rate_controller.clone();
        for term in [RewardTerm::ActionRate, RewardTerm::BodyRate] {
            assert_ne!(d.env.reward.scales[term], plain.env.reward.scales[term]);
            d.env.reward.scales[term] = plain.env.reward.scales[term];
        }
        assert_eq!(
            (d.env.observation.history, plain.env.observation.history),
            (1, 5)
        );
        d.env.observation.history = plain.env.observation.history;
        assert_eq!(
            (
                d.env.randomization.payload_corner_fraction,
                d.env.training.cable_tilt_min
            ),
            (0.5, Some(0.436))
        );
        d.env.randomization.payload_corner_fraction = 0.0;
        let tr = &d.env.training;
        assert_eq!(
            (
                tr.backplay_file.as_deref(),
                tr.backplay_fraction,
                tr.backplay_seconds,
                tr.backplay_after_updates
            ),
            (
                Some("docs/results/study/demos/merged7.backplay.json.gz"),
                Some(0.8),
                Some(2.0),
                Some(1000)
            )
        );
        d.env.training = Default::default();
        assert_eq!(
            plain, d,
            "configs/ppo.toml is not the default less its additions"
        );
        assert!(plain.env == plain.env.without_training_emphasis());
    }

    #[test]
    fn a_default_on_disk_that_differs_from_the_compiled_one_is_named() {
        let dir = std::env::temp_dir().join(format!("roverfly-stale-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("configs")).expect("dir");
        assert_eq!(stale_default_warning(&dir), None, "no file, no warning");
        let path = dir.join("configs/default.toml");
        std::fs::write(&path, DEFAULT_CONFIG).expect("write");
        assert_eq!(stale_default_warning(&dir), None, "the same file");
        std::fs::write(&path, format!("{DEFAULT_CONFIG}\n# edited\n")).expect("write");
        let w = stale_default_warning(&dir).expect("an edited file is named");
        assert!(w.contains("--config") && w.contains("default.toml"), "{w}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn an_evaluation_reads_a_run_whose_net_table_training_would_refuse() {
        let dir = std::env::temp_dir().join(format!("roverfly-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("config.toml");
        // The inbox a run configured before the bound had: 32 × 256 MiB.
        std::fs::write(
            &path,
            "seed = 5\n[net]\ninbox_messages = 32\nmax_message_bytes = 268435456\n",
        )
        .expect("write");
        let e = TrainConfig::from_file(&path, &[])
            .expect_err("training refuses it")
            .to_string();
        assert!(e.contains("net.inbox_messages"), "{e}");
        let cfg = TrainConfig::from_file_for_evaluation(&path).expect("evaluation reads it");
        assert_eq!(cfg.seed, 5);
        assert_eq!(cfg.net, NetConfig::default());
        // Everything else is still checked.
        std::fs::write(&path, "seed = 5\n[ppo]\nepochs = 0\n").expect("write");
        assert!(TrainConfig::from_file_for_evaluation(&path).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_in_training_evaluation_flies_without_the_training_table() {
        let sets = [
            "env.training.max_payload_position_error=1.0".to_owned(),
            "env.training.episode_steps=1500".to_owned(),
        ];
        let cfg = TrainConfig::from_toml_str("", &sets).expect("config");
        assert_eq!(cfg.env.training.max_payload_position_error, Some(1.0));
        let eval = cfg.eval_env().expect("eval env");
        assert!(eval.training.is_empty());
        let e = TrainConfig::from_toml_str(
            "",
            &["eval.env=[\"training.episode_steps=10\"]".to_owned()],
        )
        .expect_err("eval.env may not set training settings")
        .to_string();
        assert!(e.contains("eval.env"), "{e}");
        assert_eq!(eval.termination.max_payload_position_error, 0.5);
        assert_eq!(eval.episode_steps, 3000);
        // The setting is part of the configuration hash that names the run on the wire.
        assert_ne!(
            cfg.hash(),
            TrainConfig::from_toml_str("", &[]).expect("config").hash()
        );
    }

    #[test]
    fn the_no_payload_fraction_trains_only_and_leaves_earlier_configurations_alone() {
        // An [env] table of its own: the default's table sets the fraction to 0.2.
        let base = "[env]\nprofile = \"paper\"\n";
        let set = ["env.randomization.no_payload_fraction=0.25".to_owned()];
        let cfg = TrainConfig::from_toml_str(base, &set).expect("config");
        assert_eq!(cfg.env.randomization.no_payload_fraction, 0.25);
        let eval = cfg.eval_env().expect("eval env");
        assert_eq!(eval.randomization.no_payload_fraction, 0.0);
        // Written and read back (a resume), it stays; it is part of the hash.
        let text = cfg.to_toml().expect("write");
        assert!(text.contains("no_payload_fraction = 0.25"), "{text}");
        let back = TrainConfig::from_toml_str(&text, &[]).expect("read back");
        assert_eq!(back.env.randomization.no_payload_fraction, 0.25);
        let plain = TrainConfig::from_toml_str(base, &[]).expect("config");
        assert_ne!(cfg.hash(), plain.hash());
        // At 0 it is not written, so a configuration from before the option hashes as before.
        let text = plain.to_toml().expect("write");
        assert!(!text.contains("no_payload_fraction"), "{text}");
        // An evaluation may not set it, nor the corner emphasis.
        for sets in [
            "eval.env=[\"randomization.no_payload_fraction=0.5\"]",
            "eval.env=[\"randomization.payload_corner_fraction=0.5\"]",
        ] {
            let e = TrainConfig::from_toml_str("", &[sets.to_owned()])
                .expect_err("eval.env may not set training emphasis")
                .to_string();
            assert!(e.contains("eval.env") && e.contains("fractions"), "{e}");
        }
    }

    /// `[ppo.demonstrations]` survives the written configuration (a resume reads it back), and
    /// a configuration without it writes, and so hashes, exactly as before the option.
    #[test]
    fn the_demonstrations_table_round_trips_and_is_absent_when_off() {
        let plain = TrainConfig::from_toml_str("", &[]).expect("config");
        let text = plain.to_toml().expect("toml");
        assert!(!text.contains("demonstrations"), "{text}");
        let cfg = TrainConfig::from_toml_str(
            "[ppo.demonstrations]\nfile = \"d.safetensors.gz\"\ncoef = 0.25\n",
            &[],
        )
        .expect("config");
        let dc = cfg.ppo.demonstrations.clone().expect("the table");
        assert_eq!(dc.coef, 0.25);
        assert_eq!(dc.minibatch_size, 256);
        assert_eq!(dc.schedule, crate::ppo::Schedule::Constant);
        let back = TrainConfig::from_toml_str(&cfg.to_toml().expect("toml"), &[]).expect("back");
        assert_eq!(back, cfg);
        assert_ne!(cfg.hash(), plain.hash());
        let e = TrainConfig::from_toml_str("[ppo.demonstrations]\ncoef = 1.0\n", &[])
            .expect_err("no file")
            .to_string();
        assert!(e.contains("file"), "{e}");
        // Further files join after `file`, in order, and are written back only when present.
        assert!(!cfg.to_toml().expect("toml").contains("more_files"));
        let more = TrainConfig::from_toml_str(
            "[ppo.demonstrations]\nfile = \"a.gz\"\nmore_files = [\"b.gz\", \"a.gz\"]\n",
            &[],
        )
        .expect("config");
        let dc = more.ppo.demonstrations.clone().expect("the table");
        let names: Vec<String> = dc.files().iter().map(|f| f.display().to_string()).collect();
        assert_eq!(names, ["a.gz", "b.gz", "a.gz"]);
        let back = TrainConfig::from_toml_str(&more.to_toml().expect("toml"), &[]).expect("back");
        assert_eq!(back, more);
        let e = TrainConfig::from_toml_str(
            "[ppo.demonstrations]\nfile = \"a.gz\"\nmore_files = [\"\"]\n",
            &[],
        )
        .expect_err("an empty entry")
        .to_string();
        assert!(e.contains("ppo.demonstrations.more_files"), "{e}");
    }

    /// `action_weights` round-trips, is left out of the written file when empty, and is refused
    /// with a message naming it when it does not fit the action or weighs nothing.
    #[test]
    fn demonstration_action_weights_round_trip_and_are_checked() {
        let base = "[ppo.demonstrations]\nfile = \"a.gz\"\n";
        let cfg = TrainConfig::from_toml_str(base, &[]).expect("no weights");
        let dc = cfg.ppo.demonstrations.clone().expect("the table");
        assert!(dc.action_weights.is_empty());
        assert!(!cfg.to_toml().expect("toml").contains("action_weights"));
        let w = TrainConfig::from_toml_str(
            &format!("{base}action_weights = [1.0, 0.0, 0.0, 0.0]\n"),
            &[],
        )
        .expect("one weight per CTBR entry");
        let text = w.to_toml().expect("toml");
        let back = TrainConfig::from_toml_str(&text, &[]).expect("reads back");
        assert_eq!(
            back.ppo.demonstrations.expect("the table").action_weights,
            vec![1.0, 0.0, 0.0, 0.0]
        );
        for (weights, why) in [
            ("[1.0, 0.0, 0.0]", "3 entries"),
            ("[1.0, -1.0, 0.0, 0.0]", "finite weights >= 0"),
            ("[0.0, 0.0, 0.0, 0.0]", "at least one above 0"),
        ] {
            let e = TrainConfig::from_toml_str(&format!("{base}action_weights = {weights}\n"), &[])
                .expect_err(weights)
                .to_string();
            assert!(
                e.contains("ppo.demonstrations.action_weights") && e.contains(why),
                "{weights}: {e}"
            );
        }
    }

    #[test]
    fn chunks_and_snapshots_that_would_not_fit_a_message_are_refused_by_name() {
        let cfg = |sets: &[&str]| {
            let sets: Vec<String> = sets.iter().map(|s| (*s).to_owned()).collect();
            TrainConfig::from_toml_str("", &sets).expect("config")
        };
        let ok = cfg(&[]);
        let layout = ok.env.layout();
        ok.check_message_sizes(&layout, 300_000)
            .expect("the default run fits");
        // 64 envs × 64 steps of the default's 204-entry observation are megabytes.
        let small = cfg(&["net.max_message_bytes=1000000"]);
        let e = small
            .check_message_sizes(&layout, 1_000)
            .expect_err("chunks too large")
            .to_string();
        assert!(e.contains("rollout.num_envs × steps_per_env"), "{e}");
        assert!(e.contains("net.max_message_bytes = 1000000"), "{e}");
        let few = cfg(&[
            "net.max_message_bytes=1000000",
            "rollout.num_envs=4",
            "rollout.steps_per_env=16",
        ]);
        few.check_message_sizes(&layout, 1_000)
            .expect("small chunks fit");
        let e = few
            .check_message_sizes(&layout, 300_000)
            .expect_err("snapshot too large")
            .to_string();
        assert!(e.contains("policy (actor_hidden"), "{e}");
        assert!(e.contains("weight snapshots"), "{e}");
        // Only distributed runs send messages.
        few.check_resources(&layout, false)
            .expect("local runs send nothing");
    }
}
