//! Credentials (the shared token, the relay's certificate), client channels to the relay with
//! the token on every call and the protocol check, and reconnection backoff.

use std::net::{IpAddr, ToSocketAddrs};
use std::path::Path;
use std::time::Duration;

use tonic::metadata::MetadataValue;
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Code, Request, Status};

use super::proto::relay_client::RelayClient;
use super::proto::{HelloRequest, Role};
use super::{PROTOCOL, RemoteConfig, RemoteError, VERSION};

/// How the bytes travel.
#[derive(Clone, Debug)]
pub enum Transport {
    /// TLS with the relay's certificate (PEM); the key is the relay's own (serve only).
    Tls {
        certificate: String,
        key: Option<String>,
    },
    /// Plain text, loopback only (`--insecure`): tests and a single machine.
    Insecure,
}

/// What every peer needs to talk to the relay.
#[derive(Clone, Debug)]
pub struct Credentials {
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

impl Credentials {
    /// The token (`RTRL_TOKEN`, else `token_file`) and the transport of `config`: TLS with its
    /// `cert` (and `key` for the relay), or plain text when `insecure`.
    pub fn load(config: &RemoteConfig, insecure: bool, serving: bool) -> Result<Self, RemoteError> {
        let (token, source) = match std::env::var(TOKEN_VARIABLE) {
            Ok(token) => (token, TOKEN_VARIABLE.to_owned()),
            Err(_) => match &config.token_file {
                Some(path) => (read(path)?, path.display().to_string()),
                None => {
                    return Err(RemoteError::Setup(format!(
                        "no token: set [remote] token_file (or --token-file) or {TOKEN_VARIABLE}; \
                         `rtrl serve --gen-cert DIR` writes one"
                    )));
                }
            },
        };
        let token = token.trim().to_owned();
        if token.len() < 16 || !token.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(RemoteError::Setup(format!(
                "the token from {source} must be at least 16 printable characters without \
                 spaces (it has {})",
                token.len()
            )));
        }
        let transport = if insecure {
            Transport::Insecure
        } else {
            let Some(cert) = &config.cert else {
                return Err(RemoteError::Setup(
                    "TLS needs the relay's certificate: set [remote] cert (or --cert), make one \
                     with `rtrl serve --gen-cert DIR`, or use --insecure on loopback"
                        .into(),
                ));
            };
            let key = match (&config.key, serving) {
                (Some(key), true) => Some(read(key)?),
                (None, true) => {
                    return Err(RemoteError::Setup(
                        "the relay needs its private key: set [remote] key (or --key)".into(),
                    ));
                }
                (_, false) => None,
            };
            Transport::Tls {
                certificate: read(cert)?,
                key,
            }
        };
        Ok(Self { token, transport })
    }
}

/// Refuses plain text anywhere but loopback.
pub fn check_insecure(credentials: &Credentials, address: &str) -> Result<(), RemoteError> {
    if !matches!(credentials.transport, Transport::Insecure) {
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

/// Adds `authorization: Bearer <token>` to every call.
#[derive(Clone)]
pub struct BearerToken(MetadataValue<tonic::metadata::Ascii>);

impl Interceptor for BearerToken {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        request
            .metadata_mut()
            .insert("authorization", self.0.clone());
        Ok(request)
    }
}

/// A relay client that sends the token.
pub type Client = RelayClient<InterceptedService<Channel, BearerToken>>;

/// Connects to the relay at `address` (host:port), says hello as `role` and checks the
/// protocol. A refused token and a protocol mismatch are final; anything else is
/// [`RemoteError::Unreachable`], worth a retry.
pub async fn connect(
    address: &str,
    credentials: &Credentials,
    config: &RemoteConfig,
    role: Role,
    name: &str,
) -> Result<Client, RemoteError> {
    check_insecure(credentials, address)?;
    let unreachable = |reason: String| RemoteError::Unreachable {
        address: address.into(),
        reason,
    };
    let (scheme, tls) = match &credentials.transport {
        Transport::Insecure => ("http", None),
        Transport::Tls { certificate, .. } => {
            let host = address.rsplit_once(':').map_or(address, |(host, _)| host);
            let host = host.trim_start_matches('[').trim_end_matches(']');
            let tls = ClientTlsConfig::new()
                .ca_certificate(Certificate::from_pem(certificate))
                .domain_name(host);
            ("https", Some(tls))
        }
    };
    let mut endpoint = Endpoint::from_shared(format!("{scheme}://{address}"))
        .map_err(|e| RemoteError::Setup(format!("relay address {address}: {e}")))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(5))
        .keep_alive_timeout(Duration::from_secs(10))
        .keep_alive_while_idle(true);
    if let Some(tls) = tls {
        endpoint = endpoint
            .tls_config(tls)
            .map_err(|e| RemoteError::Setup(format!("TLS: {e}")))?;
    }
    let channel = endpoint.connect().await.map_err(|e| {
        let chain = error_chain(&e);
        if chain.contains("certificate") {
            // Not something a retry mends.
            RemoteError::Setup(format!(
                "TLS with the relay at {address} failed ({chain}): `relay` must name a host the \
                 relay's certificate was made for (rtrl serve --gen-cert --host NAME) and \
                 `cert` must be that certificate"
            ))
        } else {
            unreachable(chain)
        }
    })?;
    let token = format!("Bearer {}", credentials.token)
        .parse()
        .map_err(|_| RemoteError::Setup("the token is not a valid header value".into()))?;
    let mut client = RelayClient::with_interceptor(channel, BearerToken(token))
        .max_decoding_message_size(config.max_message_bytes)
        .max_encoding_message_size(config.max_message_bytes);
    let reply = client
        .hello(HelloRequest {
            protocol: PROTOCOL,
            version: VERSION.into(),
            role: role as i32,
            name: name.into(),
        })
        .await
        .map_err(|status| classify(status, address))?
        .into_inner();
    if reply.protocol != PROTOCOL {
        return Err(RemoteError::Version {
            ours: PROTOCOL,
            ours_version: VERSION.into(),
            theirs: reply.protocol,
            theirs_version: reply.version,
        });
    }
    Ok(client)
}

/// A failed call as the error it means: a refused token, a protocol mismatch the relay found,
/// or a connection problem.
pub fn classify(status: Status, address: &str) -> RemoteError {
    match status.code() {
        Code::Unauthenticated => RemoteError::Unauthenticated {
            address: address.into(),
        },
        Code::FailedPrecondition => RemoteError::Setup(format!(
            "the relay at {address} refused: {}",
            status.message()
        )),
        Code::Unavailable | Code::Unknown | Code::Cancelled | Code::DeadlineExceeded => {
            RemoteError::Unreachable {
                address: address.into(),
                reason: status.message().into(),
            }
        }
        _ => RemoteError::Call(status),
    }
}

impl RemoteError {
    /// Worth trying again later (the relay is away), not a refusal.
    pub fn is_transient(&self) -> bool {
        matches!(self, RemoteError::Unreachable { .. })
    }
}

/// An error and its sources on one line.
pub fn error_chain(error: &dyn std::error::Error) -> String {
    let mut text = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        text.push_str(": ");
        text.push_str(&cause.to_string());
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
}

/// A self-signed certificate for a private set-up, valid for `hosts` (names or addresses)
/// besides `localhost` and `127.0.0.1`; and a random token. PEM certificate, PEM key, token.
/// 32 random hex digits from the system's generator: a token.
pub fn new_token() -> String {
    use rand::RngExt;
    let mut rng = rand::rng();
    (0..32)
        .map(|_| char::from(b"0123456789abcdef"[rng.random_range(0..16)]))
        .collect()
}

pub fn generate_certificate(hosts: &[String]) -> Result<(String, String, String), RemoteError> {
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
    Ok((
        certified.cert.pem(),
        certified.signing_key.serialize_pem(),
        new_token(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_text_is_refused_off_loopback() {
        let insecure = Credentials {
            token: "0123456789abcdef".into(),
            transport: Transport::Insecure,
        };
        assert!(check_insecure(&insecure, "127.0.0.1:7700").is_ok());
        assert!(check_insecure(&insecure, "localhost:7700").is_ok());
        let error = check_insecure(&insecure, "10.1.2.3:7700").unwrap_err();
        assert!(error.to_string().contains("loopback only"), "{error}");
    }

    #[test]
    fn a_generated_certificate_names_its_hosts_and_comes_with_a_long_token() {
        let (certificate, key, token) = generate_certificate(&["gpu-server".into()]).unwrap();
        assert!(certificate.starts_with("-----BEGIN CERTIFICATE-----"));
        assert!(key.contains("PRIVATE KEY"));
        assert_eq!(token.len(), 32);
        assert!(generate_certificate(&["host:7700".into()]).is_err());
    }
}
