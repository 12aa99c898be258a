//! The transport: a NATS server with JetStream (`nats-server`, run by `rtrl serve`).
//!
//! - Samples: workers publish [`SampleBatch`]es on `rtrl.samples`, kept by the stream
//!   `RTRL_SAMPLES` (bounded in bytes, the oldest discarded); the trainer reads them through its
//!   durable consumer with acknowledgements, and a resumed trainer reads on after the last one
//!   its checkpoint holds, so a restart loses nothing the stream still has.
//! - Weights: the trainer publishes [`Weights`] on `rtrl.weights`, kept by `RTRL_WEIGHTS` (one
//!   message): a worker that joins reads the newest at once (a direct get), then each new one.
//! - Hello: a worker's request on `rtrl.hello`, answered by the trainer with its run and
//!   protocol, signed: the protocols must match, and the worker applies weights of that run.
//! - Accounts ([`crate::server`]): the trainer's account owns the streams; each worker has an
//!   account of its own that imports only its samples subject, its hello, the weights and
//!   their newest message, so that no subject a worker names, reply subjects included, reaches
//!   into the trainer's account.
//! - TLS with the server's certificate; plain text on loopback only.

use std::net::ToSocketAddrs;
use std::time::Duration;

use async_nats::jetstream::context::PublishError;
use async_nats::jetstream::message::PublishMessage;
use async_nats::jetstream::{self, consumer, stream};
use async_nats::{ConnectErrorKind, Event, HeaderMap};
use prost::Message;
use tokio::sync::mpsc;

use super::credentials::{Credentials, Transport};
use super::proto::{HelloReply, HelloRequest, SampleBatch, Weights};
use super::{PROTOCOL, RemoteConfig, RemoteError, VERSION, signing};

/// A worker's samples subject in its own account (`rtrl.samples.NAME` in the trainer's).
pub const SAMPLES_SUBJECT: &str = "rtrl.samples";
pub const SAMPLES_STREAM: &str = "RTRL_SAMPLES";
pub const WEIGHTS_SUBJECT: &str = "rtrl.weights";
pub const WEIGHTS_STREAM: &str = "RTRL_WEIGHTS";
pub const HELLO_SUBJECT: &str = "rtrl.hello";
/// The trainer's durable consumer of `RTRL_SAMPLES`.
pub const TRAINER_CONSUMER: &str = "trainer";
/// Every sample batch and every weights message says which protocol it speaks.
pub const PROTOCOL_HEADER: &str = "Rtrl-Protocol";

/// Refuses plain text anywhere but loopback.
pub fn check_loopback(address: &str) -> Result<(), RemoteError> {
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
    if matches!(credentials.transport, Transport::Insecure) {
        check_loopback(address)?;
    }
    let (sender, events) = mpsc::unbounded_channel();
    let backoff = Backoff::new(config);
    let mut options = async_nats::ConnectOptions::with_user_and_password(
        credentials.user.clone(),
        credentials.token.clone(),
    )
    .name(name)
    .custom_inbox_prefix(credentials.inbox_prefix())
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
                    role: credentials.role,
                    user: credentials.user.clone(),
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
    credentials: &Credentials,
    reconnected: &tokio::sync::Notify,
    mut changed: impl FnMut(Reachability),
) -> Option<RemoteError> {
    let mut lost = false;
    while let Some(event) = events.recv().await {
        if let Some(error) = refusal(&event, address, credentials) {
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
fn refusal(event: &Event, address: &str, credentials: &Credentials) -> Option<RemoteError> {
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
        role: credentials.role,
        user: credentials.user.clone(),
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

/// A worker's hello: the trainer's protocol must be this one, and its answer signed by the
/// key of `credentials`. The trainer's run, or `None` when no trainer answers (none yet).
pub async fn hello(
    client: &async_nats::Client,
    credentials: &Credentials,
    name: &str,
) -> Result<Option<u64>, RemoteError> {
    let nonce: [u8; 16] = rand::random();
    let request = HelloRequest {
        protocol: PROTOCOL,
        version: VERSION.into(),
        name: name.into(),
        nonce: nonce.to_vec(),
    };
    let reply = match client
        .request(HELLO_SUBJECT, request.encode_to_vec().into())
        .await
    {
        Ok(reply) => reply,
        Err(error) => {
            tracing::debug!(%error, "no answer to hello (no trainer yet)");
            return Ok(None);
        }
    };
    let reply = HelloReply::decode(reply.payload)
        .map_err(|e| RemoteError::Setup(format!("the trainer's hello does not decode: {e}")))?;
    if reply.protocol != PROTOCOL {
        return Err(RemoteError::Version {
            ours: PROTOCOL,
            ours_version: VERSION.into(),
            theirs: reply.protocol,
            theirs_version: super::truncated(&reply.version),
        });
    }
    signing::verify_hello(&credentials.weights_key(), &nonce, &reply).map_err(|reason| {
        RemoteError::Setup(format!(
            "the hello answer: {reason} (is this worker's weights_key the trainer's?)"
        ))
    })?;
    Ok(Some(reply.run))
}

/// The prefix of the reply subjects the server makes for requests that cross into the
/// trainer's account: the only replies the trainer sends.
const SERVICE_REPLY_PREFIX: &str = "_R_.";

/// The trainer's side of hello: answers every worker's request with its run and protocol,
/// signed with `key`, until the connection closes. It answers only through the reply subject
/// the server routed (never one a client named).
pub async fn answer_hellos(client: async_nats::Client, run: u64, key: ed25519_dalek::SigningKey) {
    use tokio_stream::StreamExt;
    let mut requests = match client.subscribe(format!("{HELLO_SUBJECT}.*")).await {
        Ok(requests) => requests,
        Err(error) => {
            tracing::warn!(%error, "cannot answer hellos");
            return;
        }
    };
    while let Some(request) = requests.next().await {
        let Some(reply) = request
            .reply
            .filter(|r| r.starts_with(SERVICE_REPLY_PREFIX))
        else {
            continue;
        };
        let Ok(hello) = HelloRequest::decode(request.payload) else {
            continue;
        };
        if hello.protocol != PROTOCOL {
            tracing::warn!(
                worker = super::truncated(&request.subject),
                protocol = hello.protocol,
                version = super::truncated(&hello.version),
                "a worker of another protocol said hello: it stops"
            );
        }
        let answer = HelloReply {
            protocol: PROTOCOL,
            version: VERSION.into(),
            run,
            signature: signing::sign_hello(&key, &hello.nonce, run, PROTOCOL),
        };
        let _ = client.publish(reply, answer.encode_to_vec().into()).await;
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
        subjects: vec![format!("{SAMPLES_SUBJECT}.*")],
        max_bytes: config.queue_bytes as i64,
        max_message_size: config.max_message_bytes as i32,
        discard: stream::DiscardPolicy::Old,
        storage: stream::StorageType::File,
        // A batch sent again after a lost acknowledgement comes within the worker's backoff;
        // the server keeps every id for the window (memory: ids × the window), and the
        // trainer drops what comes again later (by session and sequence, an entry a worker).
        duplicate_window: DUPLICATE_WINDOW,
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

/// How often the server tells the trainer's feed it is there while no sample comes.
pub const FEED_HEARTBEAT: Duration = Duration::from_secs(2);

/// How long the server remembers a batch's id to store it once.
pub const DUPLICATE_WINDOW: Duration = Duration::from_secs(10);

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

/// Publishes the trainer's weights on `rtrl.weights`, signed with `key`, and waits until the
/// stream keeps them.
pub async fn store_weights(
    jetstream: &jetstream::Context,
    weights: &Weights,
    key: &ed25519_dalek::SigningKey,
) -> Result<(), PublishError> {
    let payload = weights.encode_to_vec();
    let mut headers = protocol_headers();
    headers.insert(
        signing::SIGNATURE_HEADER,
        signing::sign_weights(key, &payload).as_str(),
    );
    let message = PublishMessage::build()
        .payload(payload.into())
        .headers(headers);
    jetstream
        .send_publish(WEIGHTS_SUBJECT, message)
        .await?
        .await?;
    Ok(())
}

/// Where the trainer's reading of the samples' stream stands.
#[derive(Clone, Copy, Debug, Default)]
pub struct FeedPosition {
    /// The stream sequence the memory holds up to (0: from the start).
    pub after: u64,
    /// When the stream it read was made (ns since 1970), once it has read one.
    pub stream_made: Option<i128>,
}

/// The trainer's durable consumer of the samples, reading on after `feed.after` when that is
/// set (a resumed run, or a consumer made again after an error) and from where the consumer
/// stood otherwise. A stream made anew since (deleted and declared again, or a server that
/// lost its store) is read from its start: its sequence began again below `feed.after`.
pub async fn sample_consumer(
    jetstream: &jetstream::Context,
    config: &RemoteConfig,
    feed: &mut FeedPosition,
) -> Result<jetstream::consumer::PullConsumer, String> {
    declare_streams(jetstream, config)
        .await
        .map_err(|e| e.to_string())?;
    let mut stream = jetstream
        .get_stream(SAMPLES_STREAM)
        .await
        .map_err(|e| e.to_string())?;
    let info = stream.info().await.map_err(|e| error_chain(&e))?;
    let made = info.created.unix_timestamp_nanos();
    let made_anew = feed.stream_made.is_some_and(|before| before != made)
        || info.state.last_sequence < feed.after;
    if made_anew && feed.after > 0 {
        tracing::warn!(
            read_up_to = feed.after,
            "the samples' stream was made anew (deleted, or the server lost its store): \
             reading the new one from its start"
        );
        feed.after = 0;
        let _ = stream.delete_consumer(TRAINER_CONSUMER).await;
    }
    feed.stream_made = Some(made);
    let mut consumer_config = consumer::pull::Config {
        durable_name: Some(TRAINER_CONSUMER.into()),
        ack_policy: consumer::AckPolicy::All,
        ack_wait: Duration::from_secs(60),
        ..Default::default()
    };
    let made = if feed.after > 0 {
        let _ = stream.delete_consumer(TRAINER_CONSUMER).await;
        consumer_config.deliver_policy = consumer::DeliverPolicy::ByStartSequence {
            start_sequence: feed.after + 1,
        };
        stream.create_consumer(consumer_config).await
    } else {
        stream
            .get_or_create_consumer(TRAINER_CONSUMER, consumer_config)
            .await
    };
    made.map_err(|e| error_chain(&e))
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
        assert!(check_loopback("127.0.0.1:4222").is_ok());
        assert!(check_loopback("localhost:4222").is_ok());
        let error = check_loopback("10.1.2.3:4222").unwrap_err();
        assert!(error.to_string().contains("loopback only"), "{error}");
    }
}
