//! Who may connect and what proves it: a user per worker machine and one for the trainer, each
//! with its own token, and the trainer's Ed25519 key that signs every weights message (workers
//! hold its public half).
//!
//! `rtrl serve --gen-cert DIR` writes them: the server's `users` file (a line per user; revoking
//! a worker is deleting its line) and a credentials file per peer (`trainer.credentials`,
//! `NAME.credentials`), each readable by its owner only. A peer refuses a credentials file that
//! its group or others can read.

use std::fmt;
use std::path::{Path, PathBuf};

use ed25519_dalek::{SigningKey, VerifyingKey};
use serde::{Deserialize, Serialize};

use super::RemoteError;

/// The trainer's NATS user (and the name no worker may take).
pub const TRAINER_USER: &str = "trainer";
/// A worker's name: its NATS user, its account and its samples' subject.
pub const MAX_WORKER_NAME: usize = 32;

/// Who a peer is to the server: what its credential lets it do.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Publishes samples, reads weights, says hello.
    Worker,
    /// Consumes samples, publishes weights, declares the streams, answers hellos.
    Trainer,
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Role::Worker => "worker",
            Role::Trainer => "trainer",
        })
    }
}

/// How the bytes travel.
#[derive(Clone, Debug)]
pub enum Transport {
    /// TLS, trusting the server's certificate (PEM file).
    Tls { certificate: PathBuf },
    /// Plain text, loopback only (`--insecure`): tests and a single machine.
    Insecure,
}

/// What a peer proves and checks beyond its token.
#[derive(Clone, Debug)]
pub enum Key {
    /// A worker's: the trainer's public key, which every weights message must verify against.
    Weights(VerifyingKey),
    /// The trainer's: the key it signs weights and hello answers with.
    Signing(SigningKey),
}

/// What a peer needs to talk to the server.
#[derive(Clone, Debug)]
pub struct Credentials {
    pub role: Role,
    /// The NATS user: `trainer`, or the worker's name.
    pub user: String,
    pub token: String,
    pub key: Key,
    pub transport: Transport,
}

impl Credentials {
    /// The inbox prefix of this user's replies: its own, which no other user may read.
    pub fn inbox_prefix(&self) -> String {
        format!("_INBOX.{}", self.user)
    }

    /// The trainer's public key (a worker's) or the key's public half (the trainer's).
    pub fn weights_key(&self) -> VerifyingKey {
        match &self.key {
            Key::Weights(key) => *key,
            Key::Signing(key) => key.verifying_key(),
        }
    }

    /// The credentials in `[remote] credentials` for `role`, with the transport of `config`:
    /// TLS with its `cert`, or plain text when `insecure`.
    pub fn load(
        config: &super::RemoteConfig,
        role: Role,
        insecure: bool,
    ) -> Result<Self, RemoteError> {
        let Some(path) = &config.credentials else {
            return Err(RemoteError::Setup(format!(
                "no credentials: set [remote] credentials (or --credentials) to this {role}'s \
                 credentials file; `rtrl serve --gen-cert DIR` writes them"
            )));
        };
        let transport = if insecure {
            Transport::Insecure
        } else {
            let Some(cert) = &config.cert else {
                return Err(RemoteError::Setup(
                    "TLS needs the server's certificate: set [remote] cert (or --cert), make one \
                     with `rtrl serve --gen-cert DIR`, or use --insecure on loopback"
                        .into(),
                ));
            };
            read(cert)?;
            Transport::Tls {
                certificate: cert.clone(),
            }
        };
        Self::read(path, role, transport)
    }

    /// The credentials file at `path`, which must be `role`'s.
    pub fn read(path: &Path, role: Role, transport: Transport) -> Result<Self, RemoteError> {
        let text = read_private(path)?;
        let file: CredentialsFile = toml::from_str(&text).map_err(|e| {
            RemoteError::Setup(format!(
                "{} is no rtrl credentials file: {}",
                path.display(),
                e.message()
            ))
        })?;
        file.into_credentials(role, transport)
            .map_err(|reason| RemoteError::Setup(format!("{}: {reason}", path.display())))
    }
}

/// A credentials file as written: TOML, every value a string.
#[derive(Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct CredentialsFile {
    role: Role,
    user: String,
    token: String,
    /// A worker's: the trainer's public key, hex.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    weights_key: Option<String>,
    /// The trainer's: its signing key, hex (secret).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    signing_key: Option<String>,
}

impl CredentialsFile {
    fn into_credentials(self, role: Role, transport: Transport) -> Result<Credentials, String> {
        if self.role != role {
            return Err(format!(
                "these are the {}'s credentials, and this is a {role}: give it the {role}'s",
                self.role
            ));
        }
        let token = checked_token(&self.token)?;
        let key = match role {
            Role::Worker => {
                check_worker_name(&self.user)?;
                let hex = self
                    .weights_key
                    .ok_or("no weights_key (the trainer's public key)")?;
                let bytes = key_bytes(&hex, "weights_key")?;
                Key::Weights(
                    VerifyingKey::from_bytes(&bytes)
                        .map_err(|_| "weights_key is no Ed25519 public key")?,
                )
            }
            Role::Trainer => {
                if self.user != TRAINER_USER {
                    return Err(format!("the trainer's user is {TRAINER_USER:?}"));
                }
                let hex = self.signing_key.ok_or("no signing_key")?;
                Key::Signing(SigningKey::from_bytes(&key_bytes(&hex, "signing_key")?))
            }
        };
        Ok(Credentials {
            role,
            user: self.user,
            token,
            key,
            transport,
        })
    }
}

fn key_bytes(hex: &str, name: &str) -> Result<[u8; 32], String> {
    let mut bytes = [0; 32];
    hex::decode_to_slice(hex.trim(), &mut bytes)
        .map_err(|_| format!("{name} must be 64 hex digits"))?;
    Ok(bytes)
}

/// A token: at least 16 printable characters, no spaces.
fn checked_token(token: &str) -> Result<String, String> {
    let token = token.trim();
    if token.len() < 16 || !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(format!(
            "the token must be at least 16 printable characters without spaces (it has {})",
            token.len()
        ));
    }
    Ok(token.to_owned())
}

/// A worker's name: 1–32 letters, digits, `-` or `_` (it is a subject token and an account
/// name), and not the trainer's.
pub fn check_worker_name(name: &str) -> Result<(), String> {
    let valid = !name.is_empty()
        && name.len() <= MAX_WORKER_NAME
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
        && name != TRAINER_USER;
    if valid {
        Ok(())
    } else {
        Err(format!(
            "worker name {:?}: 1 to {MAX_WORKER_NAME} letters, digits, '-' or '_', and not \
             {TRAINER_USER:?}",
            super::truncated(name)
        ))
    }
}

/// The users `rtrl serve` admits: the trainer and each worker, with their tokens.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Users {
    pub trainer: String,
    /// (name, token), in the file's order.
    pub workers: Vec<(String, String)>,
}

const USERS_HEADER: &str = "\
# The users rtrl serve admits, one a line: `trainer TOKEN` or `worker NAME TOKEN`.
# Revoke a worker: delete its line and restart rtrl serve. Add one: rtrl serve --gen-cert DIR --worker NAME.
";

impl Users {
    /// The `users` file at `path` (refused if others can read it).
    pub fn read(path: &Path) -> Result<Self, RemoteError> {
        let text = read_private(path)?;
        Self::parse(&text)
            .map_err(|reason| RemoteError::Setup(format!("{}: {reason}", path.display())))
    }

    fn parse(text: &str) -> Result<Self, String> {
        let mut trainer = None;
        let mut workers: Vec<(String, String)> = Vec::new();
        for (number, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let at = |reason: String| format!("line {}: {reason}", number + 1);
            match line.split_whitespace().collect::<Vec<_>>()[..] {
                ["trainer", token] => {
                    if trainer.replace(checked_token(token).map_err(at)?).is_some() {
                        return Err(at("a second trainer".into()));
                    }
                }
                ["worker", name, token] => {
                    check_worker_name(name).map_err(at)?;
                    if workers.iter().any(|(other, _)| other == name) {
                        return Err(at(format!("worker {name} twice")));
                    }
                    workers.push((name.to_owned(), checked_token(token).map_err(at)?));
                }
                _ => return Err(at("expected `trainer TOKEN` or `worker NAME TOKEN`".into())),
            }
        }
        let trainer = trainer.ok_or("no `trainer TOKEN` line")?;
        if workers.iter().any(|(_, token)| *token == trainer) {
            return Err("a worker has the trainer's token".into());
        }
        Ok(Self { trainer, workers })
    }

    pub fn to_text(&self) -> String {
        let mut text = format!("{USERS_HEADER}trainer {}\n", self.trainer);
        for (name, token) in &self.workers {
            text.push_str(&format!("worker {name} {token}\n"));
        }
        text
    }
}

/// What `rtrl serve --gen-cert` writes for a new set-up or for workers added to one.
pub struct GeneratedCredentials {
    /// The server's certificate and key (PEM); `None` when workers were added to a set-up.
    pub certificate: Option<(String, String)>,
    pub users: Users,
    /// `trainer.credentials`, unless workers were added.
    pub trainer: Option<String>,
    /// Each new worker's name and credentials file.
    pub workers: Vec<(String, String)>,
}

fn credentials_text(file: &CredentialsFile, about: &str) -> String {
    format!(
        "# rtrl credentials of {about}: keep them on that machine only (readable by its owner).\n{}",
        toml::to_string(file).expect("credentials serialise")
    )
}

/// A new set-up: a self-signed certificate for `hosts` (besides `localhost` and `127.0.0.1`),
/// the trainer's token and signing key, and a token for each of `workers`.
pub fn generate(hosts: &[String], workers: &[String]) -> Result<GeneratedCredentials, RemoteError> {
    let mut names = vec!["localhost".to_string(), "127.0.0.1".to_string()];
    for host in hosts {
        if host.parse::<std::net::IpAddr>().is_err() && host.contains(':') {
            return Err(RemoteError::Setup(format!(
                "--host {host}: give a host name or an address, without a port"
            )));
        }
        if !names.contains(host) {
            names.push(host.clone());
        }
    }
    let certified = rcgen::generate_simple_self_signed(names)
        .map_err(|e| RemoteError::Setup(format!("generating the certificate: {e}")))?;
    let signing = SigningKey::from_bytes(&rand::random());
    let trainer = CredentialsFile {
        role: Role::Trainer,
        user: TRAINER_USER.into(),
        token: new_token(),
        weights_key: None,
        signing_key: Some(hex::encode(signing.to_bytes())),
    };
    let users = Users {
        trainer: trainer.token.clone(),
        workers: Vec::new(),
    };
    let mut generated = add_workers(users, &signing.verifying_key(), workers)?;
    generated.certificate = Some((certified.cert.pem(), certified.signing_key.serialize_pem()));
    generated.trainer = Some(credentials_text(&trainer, "the trainer"));
    Ok(generated)
}

/// `workers` added to the set-up whose users are `users` and whose trainer's public key is
/// `weights_key`.
pub fn add_workers(
    mut users: Users,
    weights_key: &VerifyingKey,
    workers: &[String],
) -> Result<GeneratedCredentials, RemoteError> {
    let mut files = Vec::new();
    for name in workers {
        check_worker_name(name).map_err(RemoteError::Setup)?;
        if users.workers.iter().any(|(other, _)| other == name) {
            return Err(RemoteError::Setup(format!(
                "worker {name} exists: delete its line in the users file to revoke it first"
            )));
        }
        let file = CredentialsFile {
            role: Role::Worker,
            user: name.clone(),
            token: new_token(),
            weights_key: Some(hex::encode(weights_key.to_bytes())),
            signing_key: None,
        };
        users.workers.push((name.clone(), file.token.clone()));
        files.push((
            name.clone(),
            credentials_text(&file, &format!("worker {name}")),
        ));
    }
    Ok(GeneratedCredentials {
        certificate: None,
        users,
        trainer: None,
        workers: files,
    })
}

/// 32 random hex digits from the system's generator: a token.
pub fn new_token() -> String {
    hex::encode(rand::random::<[u8; 16]>())
}

pub(crate) fn read(path: &Path) -> Result<String, RemoteError> {
    std::fs::read_to_string(path).map_err(|source| RemoteError::Read {
        path: path.into(),
        source,
    })
}

/// A file of secrets: refused (with the command that fixes it) if its group or others may read
/// it. (Windows: the user's profile folder is private by default; not checked.)
pub fn read_private(path: &Path) -> Result<String, RemoteError> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(path)
            .map_err(|source| RemoteError::Read {
                path: path.into(),
                source,
            })?
            .permissions()
            .mode();
        if mode & 0o077 != 0 {
            return Err(RemoteError::Setup(format!(
                "{} holds secrets but its group or others may read it (mode {:o}): run \
                 `chmod 600 {}`",
                path.display(),
                mode & 0o777,
                path.display()
            )));
        }
    }
    read(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn private_file(dir: &Path, name: &str, text: &str) -> PathBuf {
        let path = dir.join(name);
        learn::run_folder::write_private(&path, text.as_bytes()).unwrap();
        path
    }

    #[test]
    fn generated_credentials_give_each_peer_its_own_user_token_and_key() {
        let generated = generate(&["gpu-server".into()], &["alice".into(), "bob".into()]).unwrap();
        let (certificate, key) = generated.certificate.unwrap();
        assert!(certificate.starts_with("-----BEGIN CERTIFICATE-----"));
        assert!(key.contains("PRIVATE KEY"));
        let dir = tempfile::tempdir().unwrap();
        let trainer = private_file(dir.path(), "t", &generated.trainer.unwrap());
        let trainer = Credentials::read(&trainer, Role::Trainer, Transport::Insecure).unwrap();
        let mut tokens = vec![trainer.token.clone()];
        for (name, text) in &generated.workers {
            let path = private_file(dir.path(), name, text);
            let worker = Credentials::read(&path, Role::Worker, Transport::Insecure).unwrap();
            assert_eq!(&worker.user, name);
            assert_eq!(worker.weights_key(), trainer.weights_key());
            tokens.push(worker.token);
        }
        tokens.sort();
        tokens.dedup();
        assert_eq!(tokens.len(), 3, "every token differs");
        assert_eq!(
            Users::parse(&generated.users.to_text()).unwrap(),
            generated.users
        );
        assert!(generate(&["host:7700".into()], &[]).is_err());
    }

    #[test]
    fn a_credentials_file_of_another_role_or_readable_by_others_is_refused() {
        let generated = generate(&[], &["alice".into()]).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let trainer = private_file(dir.path(), "t", &generated.trainer.unwrap());
        let error = Credentials::read(&trainer, Role::Worker, Transport::Insecure).unwrap_err();
        assert!(
            error.to_string().contains("the trainer's credentials"),
            "{error}"
        );
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&trainer, std::fs::Permissions::from_mode(0o644)).unwrap();
            let error =
                Credentials::read(&trainer, Role::Trainer, Transport::Insecure).unwrap_err();
            let text = error.to_string();
            assert!(
                text.contains("mode 644") && text.contains("chmod 600"),
                "{text}"
            );
        }
    }

    #[test]
    fn worker_names_are_subject_tokens_and_never_the_trainers() {
        for good in ["alice", "gaming-pc_2", &"w".repeat(32)] {
            assert!(check_worker_name(good).is_ok(), "{good}");
        }
        for bad in [
            "",
            "trainer",
            "a.b",
            "a*",
            "a>",
            "a b",
            &"w".repeat(33),
            "é",
        ] {
            assert!(check_worker_name(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_users_file_with_a_repeated_worker_or_no_trainer_is_refused() {
        let token = "0123456789abcdef0123";
        let other = "fedcba9876543210fedc";
        assert!(Users::parse(&format!("trainer {token}\nworker a {other}\n")).is_ok());
        for (text, reason) in [
            (format!("worker a {other}\n"), "no `trainer TOKEN`"),
            (
                format!("trainer {token}\nworker a {other}\nworker a {other}x\n"),
                "twice",
            ),
            (
                format!("trainer {token}\nworker a {token}\n"),
                "trainer's token",
            ),
            (format!("trainer {token}\nworker a.b {other}\n"), "line 2"),
            ("trainer short\n".to_string(), "at least 16"),
        ] {
            let error = Users::parse(&text).unwrap_err();
            assert!(error.contains(reason), "{text}: {error}");
        }
    }
}
