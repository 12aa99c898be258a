//! The transport: a NATS server with JetStream (`nats-server`, run by `rtrl serve`).
//!
//! - Samples: workers publish [`SampleBatch`]es on `rtrl.samples`, kept by the stream
//!   `RTRL_SAMPLES` (bounded in bytes, the oldest discarded); the trainer reads them through its
//!   durable consumer with acknowledgements, and a resumed trainer reads on after the last one
//!   its checkpoint holds, so a restart loses nothing the stream still has.
//! - Weights: the trainer publishes [`Weights`] on `rtrl.weights`, kept by `RTRL_WEIGHTS` (one
//!   message): a worker that joins reads the newest at once (a direct get), then each new one.
//! - Hello: a worker's request on `rtrl.hello`, answered by the trainer: the protocols must match.
//! - Credentials per role (NATS users `worker` and `trainer`, a token each): workers may publish
//!   samples and read weights; only the trainer may publish weights and consume samples. Each
//!   role's replies come to its own inbox prefix, which the other role cannot read.
//! - TLS with the server's certificate; plain text on loopback only.

use std::net::{IpAddr, ToSocketAddrs};
use std::path::{Path, PathBuf};
use std::time::Duration;

use async_nats::jetstream::context::PublishError;
use async_nats::jetstream::message::PublishMessage;
use async_nats::jetstream::{self, consumer, stream};
use async_nats::{ConnectErrorKind, Event, HeaderMap};
use prost::Message;
use tokio::sync::mpsc;

use super::proto::{HelloReply, HelloRequest, SampleBatch, Weights};
use super::{PROTOCOL, RemoteConfig, RemoteError, VERSION};

pub const SAMPLES_SUBJECT: &str = "rtrl.samples";
pub const SAMPLES_STREAM: &str = "RTRL_SAMPLES";
pub const WEIGHTS_SUBJECT: &str = "rtrl.weights";
pub const WEIGHTS_STREAM: &str = "RTRL_WEIGHTS";
pub const HELLO_SUBJECT: &str = "rtrl.hello";
/// The trainer's durable consumer of `RTRL_SAMPLES`.
pub const TRAINER_CONSUMER: &str = "trainer";
/// Every sample batch and every weights message says which protocol it speaks.
pub const PROTOCOL_HEADER: &str = "Rtrl-Protocol";

/// Who a peer is to the server: what its credential lets it do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// Publishes samples, reads weights.
    Worker,
    /// Consumes samples, publishes weights, declares the streams.
    Trainer,
}

impl Role {
    /// The role's NATS user.
    pub fn user(self) -> &'static str {
        match self {
            Role::Worker => "worker",
            Role::Trainer => "trainer",
        }
    }

    fn inbox_prefix(self) -> String {
        format!("_INBOX.{}", self.user())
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

/// What a peer needs to talk to the server: its role's token and the transport.
#[derive(Clone, Debug)]
pub struct Credentials {
    pub role: Role,
    pub token: String,
    pub transport: Transport,
}

/// The environment variable that holds the token (wins over `token_file`).
pub const TOKEN_VARIABLE: &str = "RTRL_TOKEN";

fn read(path: &Path) -> Result<String, RemoteError> {
    std::fs::read_to_string(path).map_err(|source| RemoteError::Read {
        path: path.into(),
        source,
    })
}

/// A token read from `source`: at least 16 printable characters, no spaces.
fn checked_token(token: &str, source: &str) -> Result<String, RemoteError> {
    let token = token.trim();
    if token.len() < 16 || !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(RemoteError::Setup(format!(
            "the token from {source} must be at least 16 printable characters without spaces \
             (it has {})",
            token.len()
        )));
    }
    Ok(token.to_owned())
}

/// The token in `path`.
pub fn read_token(path: &Path) -> Result<String, RemoteError> {
    checked_token(&read(path)?, &path.display().to_string())
}

impl Credentials {
    /// This peer's token (`RTRL_TOKEN`, else `token_file`) and the transport of `config`: TLS
    /// with its `cert`, or plain text when `insecure`.
    pub fn load(config: &RemoteConfig, role: Role, insecure: bool) -> Result<Self, RemoteError> {
        let token = match std::env::var(TOKEN_VARIABLE) {
            Ok(token) => checked_token(&token, TOKEN_VARIABLE)?,
            Err(_) => match &config.token_file {
                Some(path) => read_token(path)?,
                None => {
                    return Err(RemoteError::Setup(format!(
                        "no token: set [remote] token_file (or --token-file) or {TOKEN_VARIABLE} \
                         to the {} token; `rtrl serve --gen-cert DIR` writes one per role",
                        role.user()
                    )));
                }
            },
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
        Ok(Self {
            role,
            token,
            transport,
        })
    }
}

/// Refuses plain text anywhere but loopback.
pub fn check_insecure(transport: &Transport, address: &str) -> Result<(), RemoteError> {
    if !matches!(transport, Transport::Insecure) {
        return Ok(());
    }
    let loopback = address
        .to_socket_addrs()
        .map_err(|e| RemoteError::Setup(format!("address {address}: {e}")))?
        .all(|socket| socket.ip().is_loopback());
    if loopback {
        Ok(())
    } else {
        Err(RemoteError::Setup(format!(
            "--insecure is for loopback only ({address} is not): use TLS between machines"
        )))
    }
}

/// A connection to the server and what happens to it (disconnections, refusals).
pub struct Connection {
    pub client: async_nats::Client,
    pub events: mpsc::UnboundedReceiver<Event>,
}

/// Connects to the server at `address` (host:port) as `credentials.role`, named `name` in the
/// server's logs. A refused token or a TLS mismatch is final; anything else is
/// [`RemoteError::Unreachable`], worth a retry. Once connected the client reconnects by
/// itself, with the waits of `config`'s backoff.
pub async fn connect(
    address: &str,
    credentials: &Credentials,
    config: &RemoteConfig,
    name: &str,
) -> Result<Connection, RemoteError> {
    check_insecure(&credentials.transport, address)?;
    let (sender, events) = mpsc::unbounded_channel();
    let backoff = Backoff::new(config);
    let mut options = async_nats::ConnectOptions::with_user_and_password(
        credentials.role.user().into(),
        credentials.token.clone(),
    )
    .name(name)
    .custom_inbox_prefix(credentials.role.inbox_prefix())
    .connection_timeout(Duration::from_secs(5))
    .request_timeout(Some(Duration::from_secs(10)))
    .ping_interval(Duration::from_secs(5))
    .max_reconnects(None)
    .reconnect_delay_callback(move |attempts| backoff.wait(attempts))
    .event_callback(move |event| {
        let sender = sender.clone();
        async move {
            let _ = sender.send(event);
        }
    });
    let scheme = match &credentials.transport {
        Transport::Insecure => "nats",
        Transport::Tls { certificate } => {
            options = options
                .add_root_certificates(certificate.clone())
                .require_tls(true);
            "tls"
        }
    };
    let client = options
        .connect(format!("{scheme}://{address}"))
        .await
        .map_err(|error| match error.kind() {
            ConnectErrorKind::AuthorizationViolation | ConnectErrorKind::Authentication => {
                RemoteError::Unauthenticated {
                    address: address.into(),
                    role: credentials.role.user(),
                }
            }
            ConnectErrorKind::Tls => RemoteError::Setup(format!(
                "TLS with the server at {address} failed ({}): the address must name a host \
                 the server's certificate was made for (rtrl serve --gen-cert --host NAME) and \
                 `cert` must be that certificate",
                error_chain(&error)
            )),
            _ => RemoteError::Unreachable {
                address: address.into(),
                reason: error_chain(&error),
            },
        })?;
    Ok(Connection { client, events })
}

/// A connection going away and coming back, as its users report it.
pub enum Reachability {
    Lost(String),
    Back,
}

/// Connects like [`connect`], trying again with `config`'s backoff while the server cannot be
/// reached; `changed` hears `Lost` once when a try fails and `Back` once it succeeds after that.
pub async fn connect_retrying(
    address: &str,
    credentials: &Credentials,
    config: &RemoteConfig,
    name: &str,
    changed: &mut impl FnMut(Reachability),
) -> Result<Connection, RemoteError> {
    let mut backoff = Backoff::new(config);
    let mut lost = false;
    loop {
        match connect(address, credentials, config, name).await {
            Ok(connection) => {
                if lost {
                    changed(Reachability::Back);
                }
                return Ok(connection);
            }
            Err(error) if error.is_transient() => {
                if !lost {
                    lost = true;
                    changed(Reachability::Lost(error.to_string()));
                }
                tokio::time::sleep(backoff.failed()).await;
            }
            Err(error) => return Err(error),
        }
    }
}

/// Follows a connection's events until it closes: `changed` hears each loss and each return
/// (after which `reconnected` is notified: what the server kept may need sending again). A
/// refusal no reconnection cures ends it, returned.
pub async fn follow_connection(
    mut events: mpsc::UnboundedReceiver<Event>,
    address: &str,
    role: Role,
    reconnected: &tokio::sync::Notify,
    mut changed: impl FnMut(Reachability),
) -> Option<RemoteError> {
    let mut lost = false;
    while let Some(event) = events.recv().await {
        if let Some(error) = refusal(&event, address, role) {
            return Some(error);
        }
        match event {
            Event::Disconnected if !lost => {
                lost = true;
                changed(Reachability::Lost(format!(
                    "the connection to {address} dropped"
                )));
            }
            Event::Connected if lost => {
                lost = false;
                changed(Reachability::Back);
                reconnected.notify_one();
            }
            event => tracing::debug!(%event, "connection event"),
        }
    }
    None
}

/// What an event of the connection means: `Some(error)` for a refusal no reconnection cures.
fn refusal(event: &Event, address: &str, role: Role) -> Option<RemoteError> {
    let refused = match event {
        Event::ServerError(async_nats::ServerError::AuthorizationViolation) => true,
        // A reconnection refused: the client reports the kind of its connect error.
        Event::ClientError(async_nats::ClientError::Other(kind)) => {
            *kind == ConnectErrorKind::AuthorizationViolation.to_string()
        }
        _ => false,
    };
    refused.then(|| RemoteError::Unauthenticated {
        address: address.into(),
        role: role.user(),
    })
}

/// The headers of a sample batch or weights message.
pub fn protocol_headers() -> HeaderMap {
    let mut headers = HeaderMap::new();
    headers.insert(PROTOCOL_HEADER, PROTOCOL.to_string().as_str());
    headers
}

/// Refuses a message of another protocol (or none).
pub fn check_protocol(headers: Option<&HeaderMap>) -> Result<(), String> {
    let theirs = headers
        .and_then(|h| h.get(PROTOCOL_HEADER))
        .map(|v| v.as_str());
    match theirs {
        Some(value) if value == PROTOCOL.to_string() => Ok(()),
        Some(value) => Err(format!(
            "protocol {value}, this rtrl {VERSION} speaks {PROTOCOL}: run the same rtrl \
             version on every machine"
        )),
        None => Err(format!("no {PROTOCOL_HEADER} header: not from rtrl")),
    }
}

/// A worker's hello: the trainer's protocol must be this one. No trainer yet is no error.
pub async fn hello(client: &async_nats::Client, name: &str) -> Result<(), RemoteError> {
    let request = HelloRequest {
        protocol: PROTOCOL,
        version: VERSION.into(),
        name: name.into(),
    };
    let reply = match client
        .request(HELLO_SUBJECT, request.encode_to_vec().into())
        .await
    {
        Ok(reply) => reply,
        Err(error) => {
            tracing::debug!(%error, "no answer to hello (no trainer yet)");
            return Ok(());
        }
    };
    let reply = HelloReply::decode(reply.payload)
        .map_err(|e| RemoteError::Setup(format!("the trainer's hello does not decode: {e}")))?;
    if reply.protocol != PROTOCOL {
        return Err(RemoteError::Version {
            ours: PROTOCOL,
            ours_version: VERSION.into(),
            theirs: reply.protocol,
            theirs_version: reply.version,
        });
    }
    Ok(())
}

/// The trainer's side of hello: answers every request with its protocol, until the
/// connection closes.
pub async fn answer_hellos(client: async_nats::Client) {
    use tokio_stream::StreamExt;
    let mut requests = match client.subscribe(HELLO_SUBJECT).await {
        Ok(requests) => requests,
        Err(error) => {
            tracing::warn!(%error, "cannot answer hellos");
            return;
        }
    };
    let reply = HelloReply {
        protocol: PROTOCOL,
        version: VERSION.into(),
    }
    .encode_to_vec();
    while let Some(request) = requests.next().await {
        if let Ok(hello) = HelloRequest::decode(request.payload)
            && hello.protocol != PROTOCOL
        {
            tracing::warn!(
                worker = hello.name,
                protocol = hello.protocol,
                version = hello.version,
                "a worker of another protocol said hello: it stops"
            );
        }
        if let Some(inbox) = request.reply {
            let _ = client.publish(inbox, reply.clone().into()).await;
        }
    }
}

/// Declares (or updates) the two streams with `config`'s bounds: the trainer does this at
/// every (re)connection, so a server with a fresh store works at once.
pub async fn declare_streams(
    jetstream: &jetstream::Context,
    config: &RemoteConfig,
) -> Result<(), RemoteError> {
    let samples = stream::Config {
        name: SAMPLES_STREAM.into(),
        subjects: vec![SAMPLES_SUBJECT.into()],
        max_bytes: config.queue_bytes as i64,
        max_message_size: config.max_message_bytes as i32,
        discard: stream::DiscardPolicy::Old,
        storage: stream::StorageType::File,
        duplicate_window: Duration::from_secs(120),
        ..Default::default()
    };
    let weights = stream::Config {
        name: WEIGHTS_STREAM.into(),
        subjects: vec![WEIGHTS_SUBJECT.into()],
        max_messages_per_subject: 1,
        max_message_size: config.max_message_bytes as i32,
        discard: stream::DiscardPolicy::Old,
        storage: stream::StorageType::File,
        allow_direct: true,
        ..Default::default()
    };
    for stream in [samples, weights] {
        let name = stream.name.clone();
        jetstream
            .create_or_update_stream(stream)
            .await
            .map_err(|e| RemoteError::Unreachable {
                address: "the server".into(),
                reason: format!("declaring the stream {name}: {}", error_chain(&e)),
            })?;
    }
    Ok(())
}

/// Sample batches a worker has on their way at once: it publishes them back to back and then
/// waits for their acknowledgements, so the round trip is paid once per this many.
pub const BATCHES_IN_FLIGHT: usize = 8;

/// Publishes `batches` on `rtrl.samples` in order, all on their way at once, and waits for
/// each one's acknowledgement: how many of them (from the first) the stream stored, and the
/// failure that stopped the rest, if any. `id` names each batch for the stream's duplicate
/// check, so a batch sent again is stored once.
pub async fn store_batches(
    jetstream: &jetstream::Context,
    batches: &[SampleBatch],
    id: impl Fn(&SampleBatch) -> String,
) -> (usize, Option<PublishError>) {
    let mut acknowledgements = Vec::with_capacity(batches.len());
    let mut failure = None;
    for batch in batches {
        let message = PublishMessage::build()
            .payload(batch.encode_to_vec().into())
            .headers(protocol_headers())
            .message_id(id(batch));
        match jetstream.send_publish(SAMPLES_SUBJECT, message).await {
            Ok(acknowledgement) => acknowledgements.push(acknowledgement),
            Err(error) => {
                failure = Some(error);
                break;
            }
        }
    }
    let mut stored = 0;
    for acknowledgement in acknowledgements {
        if let Err(error) = acknowledgement.await {
            return (stored, Some(error));
        }
        stored += 1;
    }
    (stored, failure)
}

/// Publishes a worker's batch on `rtrl.samples` and waits until the stream has stored it.
pub async fn store_samples(
    jetstream: &jetstream::Context,
    batch: &SampleBatch,
    id: &str,
) -> Result<(), PublishError> {
    match store_batches(jetstream, std::slice::from_ref(batch), |_| id.to_owned()).await {
        (_, Some(error)) => Err(error),
        (_, None) => Ok(()),
    }
}

/// Publishes the trainer's weights on `rtrl.weights` and waits until the stream keeps them.
pub async fn store_weights(
    jetstream: &jetstream::Context,
    weights: &Weights,
) -> Result<(), PublishError> {
    let message = PublishMessage::build()
        .payload(weights.encode_to_vec().into())
        .headers(protocol_headers());
    jetstream
        .send_publish(WEIGHTS_SUBJECT, message)
        .await?
        .await?;
    Ok(())
}

/// The trainer's durable consumer of the samples, reading on after `after` when that is set
/// (a resumed run, or a consumer made again after an error) and from where the consumer stood
/// otherwise.
pub async fn sample_consumer(
    jetstream: &jetstream::Context,
    config: &RemoteConfig,
    after: u64,
) -> Result<jetstream::consumer::PullConsumer, String> {
    declare_streams(jetstream, config)
        .await
        .map_err(|e| e.to_string())?;
    let stream = jetstream
        .get_stream(SAMPLES_STREAM)
        .await
        .map_err(|e| e.to_string())?;
    let mut consumer_config = consumer::pull::Config {
        durable_name: Some(TRAINER_CONSUMER.into()),
        ack_policy: consumer::AckPolicy::All,
        ack_wait: Duration::from_secs(60),
        ..Default::default()
    };
    let made = if after > 0 {
        let _ = stream.delete_consumer(TRAINER_CONSUMER).await;
        consumer_config.deliver_policy = consumer::DeliverPolicy::ByStartSequence {
            start_sequence: after + 1,
        };
        stream.create_consumer(consumer_config).await
    } else {
        stream
            .get_or_create_consumer(TRAINER_CONSUMER, consumer_config)
            .await
    };
    made.map_err(|e| error_chain(&e))
}

/// The two tokens `rtrl serve` admits, one per role.
#[derive(Clone, Debug)]
pub struct Tokens {
    pub worker: String,
    pub trainer: String,
}

/// Where `rtrl serve` listens and what it presents.
#[derive(Clone, Debug)]
pub struct ServerSetup {
    pub listen: String,
    /// The certificate and key files (PEM); `None`: plain text on loopback.
    pub tls: Option<(PathBuf, PathBuf)>,
    pub tokens: Tokens,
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

/// The `nats-server` config of `setup` with `config`'s limits: the roles' permissions, every
/// client's payload, pending bytes, write deadline and authentication time bounded, and
/// JetStream's disk bounded to the streams' needs.
pub fn server_config(setup: &ServerSetup, config: &RemoteConfig) -> Result<String, RemoteError> {
    let (host, port) = setup.listen.rsplit_once(':').ok_or_else(|| {
        RemoteError::Setup(format!("listen = {:?}: give host:port", setup.listen))
    })?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let port: u16 = port
        .parse()
        .map_err(|_| RemoteError::Setup(format!("listen = {:?}: bad port", setup.listen)))?;
    if setup.tls.is_none() {
        check_insecure(&Transport::Insecure, &setup.listen)?;
    }
    let worker_inbox = format!("{}.>", Role::Worker.inbox_prefix());
    let trainer_inbox = format!("{}.>", Role::Trainer.inbox_prefix());
    let direct_get = format!("$JS.API.DIRECT.GET.{WEIGHTS_STREAM}");
    let direct_get_subject = format!("{direct_get}.>");
    let acks = format!("$JS.ACK.{SAMPLES_STREAM}.>");
    let worker = format!(
        "{{ user: \"worker\", password: {}, permissions: {{ publish: {{ allow: {} }}, \
         subscribe: {{ allow: {} }} }} }}",
        quoted(&setup.tokens.worker),
        list(&[
            SAMPLES_SUBJECT,
            HELLO_SUBJECT,
            &direct_get,
            &direct_get_subject
        ]),
        list(&[WEIGHTS_SUBJECT, &worker_inbox]),
    );
    let trainer = format!(
        "{{ user: \"trainer\", password: {}, permissions: {{ publish: {{ allow: {} }}, \
         subscribe: {{ allow: {} }} }} }}",
        quoted(&setup.tokens.trainer),
        list(&[WEIGHTS_SUBJECT, "$JS.API.>", &acks, &worker_inbox]),
        list(&[HELLO_SUBJECT, &trainer_inbox]),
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
        "# Written by rtrl serve from [remote]; rewritten at every start.\n\
         host: {host}\nport: {port}\n\
         max_payload: {payload}\n\
         max_pending: {pending}\n\
         max_connections: {connections}\n\
         max_control_line: 4096\n\
         write_deadline: \"{deadline}s\"\n\
         ping_interval: \"10s\"\n\
         ping_max: 3\n\
         authorization {{\n  timeout: {auth}\n  users: [\n    {worker}\n    {trainer}\n  ]\n}}\n\
         {tls}\
         jetstream {{\n  store_dir: {store}\n  max_memory_store: 0\n  max_file_store: {disk}\n}}\n",
        host = quoted(host),
        payload = config.max_message_bytes,
        pending = 2 * config.max_message_bytes,
        connections = config.max_connections,
        deadline = config.write_deadline,
        auth = config.auth_timeout,
        store = quoted(&setup.store.display().to_string()),
    ))
}

/// An error and its sources on one line.
pub fn error_chain(error: &dyn std::error::Error) -> String {
    let mut text = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        let cause_text = cause.to_string();
        if !text.contains(&cause_text) {
            text.push_str(": ");
            text.push_str(&cause_text);
        }
        source = cause.source();
    }
    text
}

/// Reconnection waits: `initial`, doubled each failure up to `max`; reset on success.
#[derive(Clone, Debug)]
pub struct Backoff {
    initial: Duration,
    max: Duration,
    next: Duration,
}

impl Backoff {
    pub fn new(config: &RemoteConfig) -> Self {
        let initial = Duration::from_secs_f64(config.backoff_initial);
        Self {
            initial,
            max: Duration::from_secs_f64(config.backoff_max),
            next: initial,
        }
    }

    /// The wait before the next try.
    pub fn failed(&mut self) -> Duration {
        let wait = self.next;
        self.next = (self.next * 2).min(self.max);
        wait
    }

    pub fn succeeded(&mut self) {
        self.next = self.initial;
    }

    /// The wait before reconnection attempt `attempts` (1, 2, …): `initial`·2^(attempts − 1), at
    /// most `max` (past 2²⁰ the doubling stops, long after `max` is reached).
    fn wait(&self, attempts: usize) -> Duration {
        let doublings = attempts.saturating_sub(1).min(20) as u32;
        (self.initial * 2u32.pow(doublings)).min(self.max)
    }
}

/// 32 random hex digits from the system's generator: a token.
pub fn new_token() -> String {
    use rand::RngExt;
    let mut rng = rand::rng();
    (0..32)
        .map(|_| char::from(b"0123456789abcdef"[rng.random_range(0..16)]))
        .collect()
}

/// What `rtrl serve --gen-cert` writes: a self-signed certificate for a private set-up, valid
/// for `hosts` (names or addresses) besides `localhost` and `127.0.0.1`, its key, and a token
/// per role.
pub struct GeneratedCredentials {
    pub certificate: String,
    pub key: String,
    pub tokens: Tokens,
}

pub fn generate_credentials(hosts: &[String]) -> Result<GeneratedCredentials, RemoteError> {
    let mut names = vec!["localhost".to_string(), "127.0.0.1".to_string()];
    names.extend(
        hosts
            .iter()
            .filter(|h| !names.contains(h))
            .cloned()
            .collect::<Vec<_>>(),
    );
    for name in &names {
        if name.parse::<IpAddr>().is_err() && name.contains(':') {
            return Err(RemoteError::Setup(format!(
                "--host {name}: give a host name or an address, without a port"
            )));
        }
    }
    let certified = rcgen::generate_simple_self_signed(names)
        .map_err(|e| RemoteError::Setup(format!("generating the certificate: {e}")))?;
    Ok(GeneratedCredentials {
        certificate: certified.cert.pem(),
        key: certified.signing_key.serialize_pem(),
        tokens: Tokens {
            worker: new_token(),
            trainer: new_token(),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reconnection_waits_double_from_the_initial_up_to_the_max() {
        let backoff = Backoff::new(&RemoteConfig::default());
        let waits = [1, 2, 3, 5, 6, 1000, usize::MAX].map(|attempts| backoff.wait(attempts));
        let expected = [200, 400, 800, 3200, 5000, 5000, 5000].map(Duration::from_millis);
        assert_eq!(waits, expected);
    }

    #[test]
    fn plain_text_is_refused_off_loopback() {
        assert!(check_insecure(&Transport::Insecure, "127.0.0.1:4222").is_ok());
        assert!(check_insecure(&Transport::Insecure, "localhost:4222").is_ok());
        let error = check_insecure(&Transport::Insecure, "10.1.2.3:4222").unwrap_err();
        assert!(error.to_string().contains("loopback only"), "{error}");
    }

    #[test]
    fn generated_credentials_name_their_hosts_and_give_each_role_a_long_token() {
        let generated = generate_credentials(&["gpu-server".into()]).unwrap();
        assert!(
            generated
                .certificate
                .starts_with("-----BEGIN CERTIFICATE-----")
        );
        assert!(generated.key.contains("PRIVATE KEY"));
        assert_eq!(generated.tokens.worker.len(), 32);
        assert_ne!(generated.tokens.worker, generated.tokens.trainer);
        assert!(generate_credentials(&["host:7700".into()]).is_err());
    }

    #[test]
    fn the_server_config_bounds_every_client_and_lets_workers_only_publish_samples() {
        let setup = ServerSetup {
            listen: "127.0.0.1:4222".into(),
            tls: None,
            tokens: Tokens {
                worker: "w".repeat(32),
                trainer: "t".repeat(32),
            },
            store: "/tmp/store".into(),
        };
        let config = RemoteConfig::default();
        let text = server_config(&setup, &config).unwrap();
        for line in [
            "max_payload: 67108864",
            "max_connections: 1024",
            "write_deadline: \"10s\"",
            "timeout: 2",
        ] {
            assert!(text.contains(line), "{line} missing in\n{text}");
        }
        let worker = text
            .lines()
            .find(|l| l.contains("user: \"worker\""))
            .unwrap();
        assert!(worker.contains("\"rtrl.samples\""), "{worker}");
        assert!(!worker.contains("$JS.API.>"), "{worker}");
        assert!(
            !worker.contains("publish: { allow: [\"rtrl.weights\""),
            "{worker}"
        );
        let off_loopback = ServerSetup {
            listen: "0.0.0.0:4222".into(),
            ..setup
        };
        assert!(server_config(&off_loopback, &config).is_err());
    }
}
