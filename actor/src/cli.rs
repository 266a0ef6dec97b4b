//! Command-line options shared by the binaries that open a Zenoh session.

/// Zenoh endpoints and mode; each given option replaces the matching `[net]` key.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct NetArgs {
    /// Zenoh mode, `peer` or `client` (`net.mode`).
    #[arg(long)]
    pub mode: Option<String>,
    /// Zenoh endpoint to connect to, e.g. `tcp/10.0.0.1:7447` (repeatable; replaces
    /// `net.connect`; peer-mode default: the learner's `tcp/127.0.0.1:7447`).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh endpoint to listen on, e.g. `tcp/0.0.0.0:7447` (repeatable; replaces
    /// `net.listen`).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
}

impl NetArgs {
    /// The options as `net.KEY=VALUE` overrides.
    pub fn overrides(&self) -> Vec<String> {
        let list = |v: &[String]| {
            let quoted: Vec<String> = v.iter().map(|e| format!("{e:?}")).collect();
            format!("[{}]", quoted.join(","))
        };
        let mut out = Vec::new();
        if let Some(m) = &self.mode {
            out.push(format!("net.mode={m:?}"));
        }
        if !self.connect.is_empty() {
            out.push(format!("net.connect={}", list(&self.connect)));
        }
        if !self.listen.is_empty() {
            out.push(format!("net.listen={}", list(&self.listen)));
        }
        out
    }
}
