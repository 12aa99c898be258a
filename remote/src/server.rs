//! The NATS server's config that `rtrl serve` writes: an account for the trainer and one for
//! each worker, so that a worker cannot name a subject of the trainer's at all.
//!
//! - `TRAINER` has JetStream and owns both streams. It exports to each worker's account, and
//!   to that account only, what the worker needs: `rtrl.samples.NAME` and `rtrl.hello.NAME` as
//!   services, `rtrl.weights` as a stream, and the direct get of the newest weights as a service.
//! - `WORKER_NAME` has no JetStream. It imports those: the worker publishes on `rtrl.samples`
//!   and says hello on `rtrl.hello` in its own account, and the server carries each request
//!   into the trainer's account with a reply subject the server made (`_R_.…`); the answer (a
//!   stream's acknowledgement, the trainer's hello, the newest weights) goes back into the
//!   worker's own account, to the reply subject it named. A reply subject naming
//!   `rtrl.weights` or `$JS.API.…` therefore reaches that worker alone: NATS checks a
//!   publish's subject against permissions, never its reply subject, and the account boundary
//!   is what keeps replies in.
//! - One account per worker: inside a shared account a worker could name another worker's
//!   inbox or weights subscription as a reply subject. Each user's replies come to its own
//!   inbox prefix (`_INBOX.NAME`), and each account has its own connection limit.

use std::path::PathBuf;

use super::credentials::{TRAINER_USER, Users};
use super::nats::{
    HELLO_SUBJECT, SAMPLES_STREAM, SAMPLES_SUBJECT, WEIGHTS_STREAM, WEIGHTS_SUBJECT, check_loopback,
};
use super::{RemoteConfig, RemoteError};

/// The trainer's account.
pub const TRAINER_ACCOUNT: &str = "TRAINER";

/// A worker's account.
pub fn worker_account(name: &str) -> String {
    format!("WORKER_{name}")
}

/// A worker's samples subject in the trainer's account: the trainer knows who sent a batch
/// from the subject, which the worker cannot choose.
pub fn worker_samples_subject(name: &str) -> String {
    format!("{SAMPLES_SUBJECT}.{name}")
}

fn worker_hello_subject(name: &str) -> String {
    format!("{HELLO_SUBJECT}.{name}")
}

/// The newest weights, read by a worker through its account's import.
pub fn newest_weights_subject() -> String {
    format!("$JS.API.DIRECT.GET.{WEIGHTS_STREAM}.{WEIGHTS_SUBJECT}")
}

/// Where `rtrl serve` listens and what it presents.
#[derive(Clone, Debug)]
pub struct ServerSetup {
    pub listen: String,
    /// The certificate and key files (PEM); `None`: plain text on loopback.
    pub tls: Option<(PathBuf, PathBuf)>,
    pub users: Users,
    /// JetStream's folder.
    pub store: PathBuf,
}

/// A string as the NATS config format reads it.
fn quoted(text: &str) -> String {
    serde_json::to_string(text).expect("a string serialises")
}

fn list(items: &[&str]) -> String {
    let items: Vec<String> = items.iter().map(|item| quoted(item)).collect();
    format!("[{}]", items.join(", "))
}

/// A user's line: its password and what it may publish and subscribe to.
fn user(name: &str, token: &str, publish: &[&str], subscribe: &[&str], responds: bool) -> String {
    format!(
        "{{ user: {}, password: {}, permissions: {{ publish: {{ allow: {} }}, subscribe: {{ \
         allow: {} }}, allow_responses: {responds} }} }}",
        quoted(name),
        quoted(token),
        list(publish),
        list(subscribe),
    )
}

/// The `nats-server` config of `setup` with `config`'s limits: the accounts and their users'
/// permissions, every client's payload, pending bytes, write deadline and authentication time
/// bounded, each account's connections bounded, and JetStream's disk bounded to the streams'
/// needs.
pub fn server_config(setup: &ServerSetup, config: &RemoteConfig) -> Result<String, RemoteError> {
    let (host, port) = setup.listen.rsplit_once(':').ok_or_else(|| {
        RemoteError::Setup(format!("listen = {:?}: give host:port", setup.listen))
    })?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let port: u16 = port
        .parse()
        .map_err(|_| RemoteError::Setup(format!("listen = {:?}: bad port", setup.listen)))?;
    if setup.tls.is_none() {
        check_loopback(&setup.listen)?;
    }
    let newest_weights = newest_weights_subject();
    let per_account = config.max_connections_per_account;
    let worker_accounts: Vec<String> = setup
        .users
        .workers
        .iter()
        .map(|(name, _)| worker_account(name))
        .collect();
    // An export with no `accounts` is public: with no workers there is none.
    let mut exports = Vec::new();
    if !worker_accounts.is_empty() {
        let everyone = format!("[{}]", worker_accounts.join(", "));
        exports.push(format!(
            "{{ stream: {}, accounts: {everyone} }}",
            quoted(WEIGHTS_SUBJECT)
        ));
        exports.push(format!(
            "{{ service: {}, accounts: {everyone} }}",
            quoted(&newest_weights)
        ));
    }
    let mut accounts = Vec::new();
    for (name, token) in &setup.users.workers {
        let account = worker_account(name);
        for subject in [worker_samples_subject(name), worker_hello_subject(name)] {
            exports.push(format!(
                "{{ service: {}, accounts: [{account}] }}",
                quoted(&subject)
            ));
        }
        let inbox = format!("_INBOX.{name}.>");
        let worker = user(
            name,
            token,
            &[SAMPLES_SUBJECT, HELLO_SUBJECT, &newest_weights],
            &[WEIGHTS_SUBJECT, &inbox],
            false,
        );
        let trainer = quoted(TRAINER_ACCOUNT);
        accounts.push(format!(
            "  {account} {{\n    limits: {{ max_connections: {per_account} }}\n    users: [ \
             {worker} ]\n    imports: [\n      \
             {{ stream: {{ account: {trainer}, subject: {weights} }} }}\n      \
             {{ service: {{ account: {trainer}, subject: {samples} }}, to: {to_samples} }}\n      \
             {{ service: {{ account: {trainer}, subject: {hello} }}, to: {to_hello} }}\n      \
             {{ service: {{ account: {trainer}, subject: {newest} }} }}\n    ]\n  }}",
            weights = quoted(WEIGHTS_SUBJECT),
            samples = quoted(&worker_samples_subject(name)),
            to_samples = quoted(SAMPLES_SUBJECT),
            hello = quoted(&worker_hello_subject(name)),
            to_hello = quoted(HELLO_SUBJECT),
            newest = quoted(&newest_weights),
        ));
    }
    // The trainer answers hellos only as responses (to the server's `_R_.` subjects), acks only
    // its own consumer's deliveries, and reads its own inbox and the workers' hellos.
    let trainer = user(
        TRAINER_USER,
        &setup.users.trainer,
        &[
            WEIGHTS_SUBJECT,
            "$JS.API.>",
            &format!("$JS.ACK.{SAMPLES_STREAM}.>"),
        ],
        &[
            &format!("{HELLO_SUBJECT}.*"),
            &format!("_INBOX.{TRAINER_USER}.>"),
        ],
        true,
    );
    accounts.insert(
        0,
        format!(
            "  {TRAINER_ACCOUNT} {{\n    jetstream: enabled\n    limits: {{ max_connections: \
             {per_account} }}\n    users: [ {trainer} ]\n    exports: [\n      {}\n    ]\n  }}",
            exports.join("\n      ")
        ),
    );
    let tls = match &setup.tls {
        Some((cert, key)) => format!(
            "tls {{\n  cert_file: {}\n  key_file: {}\n  timeout: {}\n}}\n",
            quoted(&cert.display().to_string()),
            quoted(&key.display().to_string()),
            config.auth_timeout
        ),
        None => String::new(),
    };
    // The samples' bound, the newest weights (one message, kept twice while replaced) and room
    // for JetStream's own files.
    let disk = config.queue_bytes + 2 * config.max_message_bytes + (16 << 20);
    Ok(format!(
        "# Written by rtrl serve from [remote] and the users file; rewritten at every start.\n\
         host: {host}\nport: {port}\n\
         max_payload: {payload}\n\
         max_pending: {pending}\n\
         max_connections: {connections}\n\
         max_control_line: 4096\n\
         write_deadline: \"{deadline}s\"\n\
         ping_interval: \"10s\"\n\
         ping_max: 3\n\
         authorization {{\n  timeout: {auth}\n}}\n\
         accounts {{\n{accounts}\n}}\n\
         {tls}\
         jetstream {{\n  store_dir: {store}\n  max_memory_store: 0\n  max_file_store: {disk}\n}}\n",
        host = quoted(host),
        payload = config.max_message_bytes,
        pending = 2 * config.max_message_bytes,
        connections = config.max_connections,
        deadline = config.write_deadline,
        auth = config.auth_timeout,
        accounts = accounts.join("\n"),
        store = quoted(&setup.store.display().to_string()),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_server_config_gives_each_worker_an_account_that_imports_only_what_it_needs() {
        let setup = ServerSetup {
            listen: "127.0.0.1:4222".into(),
            tls: None,
            users: Users {
                trainer: "t".repeat(32),
                workers: vec![
                    ("alice".into(), "a".repeat(32)),
                    ("bob".into(), "b".repeat(32)),
                ],
            },
            store: "/tmp/store".into(),
        };
        let config = RemoteConfig::default();
        let text = server_config(&setup, &config).unwrap();
        for line in [
            "max_payload: 67108864",
            "max_connections: 1024",
            "max_connections: 64 }",
            "write_deadline: \"10s\"",
            "timeout: 2",
            "{ service: \"rtrl.samples.alice\", accounts: [WORKER_alice] }",
            "{ service: { account: \"TRAINER\", subject: \"rtrl.samples.bob\" }, to: \"rtrl.samples\" }",
        ] {
            assert!(text.contains(line), "{line} missing in\n{text}");
        }
        let user = |name: &str| {
            text.lines()
                .find(|l| l.contains(&format!("user: \"{name}\"")))
                .unwrap()
                .to_owned()
        };
        let alice = user("alice");
        assert!(
            alice.contains("publish: { allow: [\"rtrl.samples\", \"rtrl.hello\""),
            "{alice}"
        );
        assert!(
            alice.contains("\"_INBOX.alice.>\"") && !alice.contains("_INBOX.bob"),
            "{alice}"
        );
        assert!(!alice.contains("$JS.API.>") && alice.contains("allow_responses: false"));
        // JetStream in the trainer's account only.
        assert_eq!(text.matches("jetstream: enabled").count(), 1);
        let off_loopback = ServerSetup {
            listen: "0.0.0.0:4222".into(),
            ..setup
        };
        assert!(server_config(&off_loopback, &config).is_err());
    }
}
