//! Who may publish a run's weights and run info: the learner's Ed25519 key.
//!
//! The learner signs every weights message (its run, learner incarnation, policy version and
//! the SHA-256 of the snapshot bytes, see [`weights_message`]) and its run info (the JSON
//! bytes). Actors and evaluators pin the run's public key (`net.learner_key`) and refuse
//! anything it did not sign, whoever delivered it: a peer, a compromised router, a replayed
//! capture of another run. Each signed message starts with its own domain tag, so a signature
//! over one kind of message never verifies as another.
//!
//! The secret key is 32 random bytes from the operating system, stored as 64 hex digits in a
//! file that only its owner may read ([`LearnerKey::load`] refuses anything else); the public
//! key is 64 hex digits, safe to put in every host's configuration.

use std::path::{Path, PathBuf};

use ed25519_dalek::{Signature, Signer as _, SigningKey, Verifier as _, VerifyingKey};
use sha2::{Digest as _, Sha256};

/// File name of a secret key made by [`LearnerKey::create`].
pub const SECRET_KEY_FILE: &str = "learner.key";
/// File name of its public key.
pub const PUBLIC_KEY_FILE: &str = "learner.pub";
/// Length of a signature, bytes.
pub const SIGNATURE_BYTES: usize = 64;

const WEIGHTS_TAG: &[u8] = b"roverfly/weights/v1\0";
const INFO_TAG: &[u8] = b"roverfly/run-info/v1\0";

/// A key that cannot be used, or a signature that does not verify.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    /// The key file cannot be read or written.
    #[error("key file {path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The key file is readable by others than its owner.
    #[error(
        "secret key {path} is readable by group or others (mode {mode:o}); \
         run `chmod 600 {path}`"
    )]
    Permissions {
        /// The file.
        path: PathBuf,
        /// Its permission bits.
        mode: u32,
    },
    /// Not 64 hex digits.
    #[error("{what}: expected 64 hex digits, got {got}")]
    Format {
        /// Which key.
        what: String,
        /// What was found (its length, never the secret).
        got: String,
    },
    /// The signing key is not the pinned public key's.
    #[error("net.learner_key {pinned} is not the public key of net.signing_key {path} ({actual})")]
    Mismatch {
        /// The pinned public key.
        pinned: String,
        /// The signing key's file.
        path: PathBuf,
        /// Its public key.
        actual: String,
    },
    /// The message carries no signature.
    #[error("unsigned")]
    Unsigned,
    /// The signature is not the pinned key's over this message.
    #[error("bad signature")]
    BadSignature,
}

impl AuthError {
    /// A short stable name for counting refusals.
    pub fn reason(&self) -> &'static str {
        match self {
            AuthError::Unsigned => "unsigned",
            AuthError::BadSignature => "bad_signature",
            _ => "bad_key",
        }
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex32(s: &str, what: &str) -> Result<[u8; 32], AuthError> {
    let s = s.trim();
    let bad = || AuthError::Format {
        what: what.to_owned(),
        got: format!("{} characters", s.chars().count()),
    };
    if s.len() != 64 || !s.is_ascii() {
        return Err(bad());
    }
    let mut out = [0u8; 32];
    for (i, o) in out.iter_mut().enumerate() {
        *o = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).map_err(|_| bad())?;
    }
    Ok(out)
}

/// SHA-256 of `bytes`.
pub fn sha256(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

/// The bytes a weights signature covers: the domain tag, the run name (length-prefixed), the
/// learner incarnation, the policy version and the SHA-256 of the snapshot bytes.
pub fn weights_message(
    run: &str,
    learner: u64,
    version: u64,
    payload_sha256: &[u8; 32],
) -> Vec<u8> {
    let mut m = Vec::with_capacity(WEIGHTS_TAG.len() + 4 + run.len() + 16 + 32);
    m.extend_from_slice(WEIGHTS_TAG);
    m.extend_from_slice(&(run.len() as u32).to_le_bytes());
    m.extend_from_slice(run.as_bytes());
    m.extend_from_slice(&learner.to_le_bytes());
    m.extend_from_slice(&version.to_le_bytes());
    m.extend_from_slice(payload_sha256);
    m
}

fn info_message(json: &[u8]) -> Vec<u8> {
    let mut m = Vec::with_capacity(INFO_TAG.len() + json.len());
    m.extend_from_slice(INFO_TAG);
    m.extend_from_slice(json);
    m
}

/// Checks that `path` is a regular file that only its owner may read (a secret key: the
/// learner's signing key, a TLS private key). Returns its metadata.
pub fn check_private_file(path: &Path) -> Result<std::fs::Metadata, AuthError> {
    let meta = std::fs::metadata(path).map_err(|e| AuthError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    if !meta.is_file() {
        return Err(AuthError::Io {
            path: path.to_path_buf(),
            message: "not a regular file".to_owned(),
        });
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(AuthError::Permissions {
                path: path.to_path_buf(),
                mode,
            });
        }
    }
    Ok(meta)
}

/// The learner's secret signing key.
pub struct LearnerKey(SigningKey);

impl std::fmt::Debug for LearnerKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "LearnerKey(public {})", self.public().to_hex())
    }
}

impl LearnerKey {
    /// A new key from the operating system's random bytes.
    pub fn generate() -> Result<Self, AuthError> {
        let mut seed = [0u8; 32];
        getrandom::getrandom(&mut seed).map_err(|e| AuthError::Io {
            path: PathBuf::from("(operating system random source)"),
            message: e.to_string(),
        })?;
        Ok(Self(SigningKey::from_bytes(&seed)))
    }

    /// A key from its 32 secret bytes (tests, and keys kept elsewhere).
    pub fn from_bytes(seed: &[u8; 32]) -> Self {
        Self(SigningKey::from_bytes(seed))
    }

    /// Makes a new key pair in `dir`: [`SECRET_KEY_FILE`] (mode 600, never overwritten) and
    /// [`PUBLIC_KEY_FILE`]. Returns the public key.
    pub fn create(dir: &Path) -> Result<PublicKey, AuthError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |e: std::io::Error| AuthError::Io {
                path,
                message: e.to_string(),
            }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let key = Self::generate()?;
        let secret = dir.join(SECRET_KEY_FILE);
        let mut opts = std::fs::OpenOptions::new();
        opts.write(true).create_new(true);
        #[cfg(unix)]
        std::os::unix::fs::OpenOptionsExt::mode(&mut opts, 0o600);
        let mut f = opts.open(&secret).map_err(io(&secret))?;
        std::io::Write::write_all(&mut f, format!("{}\n", hex(key.0.as_bytes())).as_bytes())
            .and_then(|()| f.sync_all())
            .map_err(io(&secret))?;
        let public = key.public();
        let pubfile = dir.join(PUBLIC_KEY_FILE);
        std::fs::write(&pubfile, format!("{}\n", public.to_hex())).map_err(io(&pubfile))?;
        Ok(public)
    }

    /// Reads a secret key file, refusing one that its group or others may read.
    pub fn load(path: &Path) -> Result<Self, AuthError> {
        let io = |e: std::io::Error| AuthError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let meta = check_private_file(path)?;
        if meta.len() > 1024 {
            return Err(AuthError::Format {
                what: format!("secret key {}", path.display()),
                got: format!("{} bytes", meta.len()),
            });
        }
        let text = std::fs::read_to_string(path).map_err(io)?;
        let seed = unhex32(&text, &format!("secret key {}", path.display()))?;
        Ok(Self::from_bytes(&seed))
    }

    /// Its public key.
    pub fn public(&self) -> PublicKey {
        PublicKey(self.0.verifying_key())
    }

    /// Signs a weights message's claim (see [`weights_message`]).
    pub fn sign_weights(
        &self,
        run: &str,
        learner: u64,
        version: u64,
        payload_sha256: &[u8; 32],
    ) -> [u8; SIGNATURE_BYTES] {
        self.0
            .sign(&weights_message(run, learner, version, payload_sha256))
            .to_bytes()
    }

    /// Signs the run info's JSON bytes.
    pub fn sign_info(&self, json: &[u8]) -> [u8; SIGNATURE_BYTES] {
        self.0.sign(&info_message(json)).to_bytes()
    }
}

/// A learner's public key, as pinned by actors and evaluators.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PublicKey(VerifyingKey);

impl PublicKey {
    /// Parses 64 hex digits.
    pub fn from_hex(s: &str) -> Result<Self, AuthError> {
        let bytes = unhex32(s, "public key")?;
        VerifyingKey::from_bytes(&bytes)
            .map(Self)
            .map_err(|_| AuthError::Format {
                what: "public key".to_owned(),
                got: "64 hex digits that are not a curve point".to_owned(),
            })
    }

    /// 64 hex digits.
    pub fn to_hex(&self) -> String {
        hex(self.0.as_bytes())
    }

    fn check(&self, message: &[u8], signature: Option<&[u8]>) -> Result<(), AuthError> {
        let sig = signature.ok_or(AuthError::Unsigned)?;
        let sig: [u8; SIGNATURE_BYTES] = sig.try_into().map_err(|_| AuthError::BadSignature)?;
        self.0
            .verify(message, &Signature::from_bytes(&sig))
            .map_err(|_| AuthError::BadSignature)
    }

    /// Checks a weights message's signature.
    pub fn verify_weights(
        &self,
        run: &str,
        learner: u64,
        version: u64,
        payload_sha256: &[u8; 32],
        signature: Option<&[u8]>,
    ) -> Result<(), AuthError> {
        self.check(
            &weights_message(run, learner, version, payload_sha256),
            signature,
        )
    }

    /// Checks the run info's signature over its JSON bytes.
    pub fn verify_info(&self, json: &[u8], signature: Option<&[u8]>) -> Result<(), AuthError> {
        self.check(&info_message(json), signature)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signatures_verify_only_for_their_own_claim_and_kind() {
        let k = LearnerKey::from_bytes(&[7; 32]);
        let p = k.public();
        let sha = sha256(b"snapshot");
        let sig = k.sign_weights("run", 5, 9, &sha);
        assert!(p.verify_weights("run", 5, 9, &sha, Some(&sig)).is_ok());
        for (run, learner, version, sha) in [
            ("run2", 5, 9, sha),
            ("run", 6, 9, sha),
            ("run", 5, 10, sha),
            ("run", 5, 9, sha256(b"other")),
        ] {
            assert_eq!(
                p.verify_weights(run, learner, version, &sha, Some(&sig))
                    .expect_err("altered claim")
                    .reason(),
                "bad_signature"
            );
        }
        assert_eq!(
            p.verify_weights("run", 5, 9, &sha, None)
                .expect_err("none")
                .reason(),
            "unsigned"
        );
        assert!(p
            .verify_weights("run", 5, 9, &sha, Some(&sig[..63]))
            .is_err());
        // A run-info signature is not a weights signature, and another key's is refused.
        let info = k.sign_info(b"{}");
        assert!(p.verify_info(b"{}", Some(&info)).is_ok());
        assert!(p.verify_info(b"{ }", Some(&info)).is_err());
        let other = LearnerKey::from_bytes(&[8; 32]).public();
        assert!(other.verify_info(b"{}", Some(&info)).is_err());
        assert_eq!(PublicKey::from_hex(&p.to_hex()).expect("hex"), p);
    }

    #[test]
    fn key_files_are_private_and_never_overwritten() {
        let dir = std::env::temp_dir().join(format!("roverfly-auth-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let public = LearnerKey::create(&dir).expect("create");
        let secret = dir.join(SECRET_KEY_FILE);
        let k = LearnerKey::load(&secret).expect("load");
        assert_eq!(k.public(), public);
        let pub_text = std::fs::read_to_string(dir.join(PUBLIC_KEY_FILE)).expect("pub");
        assert_eq!(PublicKey::from_hex(&pub_text).expect("parse"), public);
        assert!(LearnerKey::create(&dir).is_err(), "an existing key is kept");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt as _;
            std::fs::set_permissions(&secret, std::fs::Permissions::from_mode(0o644))
                .expect("chmod");
            let e = LearnerKey::load(&secret).expect_err("world-readable");
            assert!(e.to_string().contains("chmod 600"), "{e}");
        }
        std::fs::write(&secret, "abc").expect("write");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt as _;
            std::fs::set_permissions(&secret, std::fs::Permissions::from_mode(0o600))
                .expect("chmod");
        }
        let e = LearnerKey::load(&secret).expect_err("short");
        assert!(e.to_string().contains("64 hex digits"), "{e}");
        assert!(!format!("{k:?}").contains(&hex(k.0.as_bytes())));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
