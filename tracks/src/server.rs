//! The telemetry server of the synthetic game: the OpenPlanet plugin's protocol (11
//! little-endian f32 per game frame, no header) to every client that connects, newest frame
//! only, clients coming and going as they like.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use reward::Telemetry;
use reward::telemetry::EXTENDED_REQUEST;

/// How often idle threads look at the stop flag.
const POLL: Duration = Duration::from_millis(20);

#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error(
        "cannot serve telemetry on {address}: {source} (is another `rtrl sim` or the game's plugin on that port? try --port)"
    )]
    Bind {
        address: String,
        source: std::io::Error,
    },
}

/// The newest frame: its sequence number, the telemetry and the game time in milliseconds.
#[derive(Default)]
struct Latest {
    frame: Mutex<(u64, Telemetry, u32)>,
    changed: Condvar,
}

/// How long a new client has to ask for extended frames.
const REQUEST_WAIT: Duration = Duration::from_millis(50);

/// Serves telemetry until dropped.
pub struct TelemetryServer {
    address: SocketAddr,
    latest: Arc<Latest>,
    stop: Arc<AtomicBool>,
    acceptor: Option<JoinHandle<()>>,
}

impl TelemetryServer {
    /// Listens on `address` (port 0 picks a free one; see [`Self::address`]).
    pub fn bind(address: &str) -> Result<Self, ServerError> {
        let bind_error = |source| ServerError::Bind {
            address: address.to_owned(),
            source,
        };
        let listener = TcpListener::bind(address).map_err(bind_error)?;
        listener.set_nonblocking(true).map_err(bind_error)?;
        let address = listener.local_addr().map_err(bind_error)?;
        let latest = Arc::new(Latest::default());
        let stop = Arc::new(AtomicBool::new(false));
        let acceptor = {
            let (latest, stop) = (latest.clone(), stop.clone());
            std::thread::Builder::new()
                .name("telemetry-accept".into())
                .spawn(move || accept(listener, latest, stop))
                .expect("spawn the telemetry acceptor")
        };
        tracing::info!(%address, "serving telemetry");
        Ok(Self {
            address,
            latest,
            stop,
            acceptor: Some(acceptor),
        })
    }

    pub fn address(&self) -> SocketAddr {
        self.address
    }

    /// Makes `frame` (at game time `game_time_ms`) the newest frame; every client gets it
    /// (clients that are behind skip to it).
    pub fn publish(&self, frame: &Telemetry, game_time_ms: u32) {
        let mut latest = self.latest.frame.lock().unwrap_or_else(|e| e.into_inner());
        *latest = (latest.0 + 1, *frame, game_time_ms);
        self.latest.changed.notify_all();
    }
}

impl Drop for TelemetryServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.latest.changed.notify_all();
        if let Some(acceptor) = self.acceptor.take() {
            let _ = acceptor.join();
        }
    }
}

fn accept(listener: TcpListener, latest: Arc<Latest>, stop: Arc<AtomicBool>) {
    let mut clients = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, peer)) => {
                tracing::info!(%peer, "telemetry client connected");
                let (latest, stop) = (latest.clone(), stop.clone());
                clients.push(std::thread::spawn(move || {
                    serve(stream, peer, &latest, &stop)
                }));
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => std::thread::sleep(POLL),
            Err(e) => {
                tracing::warn!("telemetry accept failed: {e}");
                std::thread::sleep(POLL);
            }
        }
        clients.retain(|client: &JoinHandle<()>| !client.is_finished());
    }
    for client in clients {
        let _ = client.join();
    }
}

/// Sends frames to one client: rtrl's extended frames if it asks for them right after
/// connecting, the plugin's plain 44-byte frames otherwise.
fn serve(mut stream: TcpStream, peer: SocketAddr, latest: &Latest, stop: &AtomicBool) {
    let _ = stream.set_nodelay(true);
    let _ = stream.set_nonblocking(false);
    let mut request = [0; EXTENDED_REQUEST.len()];
    let extended = stream.set_read_timeout(Some(REQUEST_WAIT)).is_ok()
        && stream.read_exact(&mut request).is_ok()
        && request == EXTENDED_REQUEST;
    let mut sent = 0;
    while !stop.load(Ordering::Relaxed) {
        let frame = {
            let guard = latest.frame.lock().unwrap_or_else(|e| e.into_inner());
            let (guard, _) = latest
                .changed
                .wait_timeout_while(guard, POLL, |(sequence, ..)| *sequence == sent)
                .unwrap_or_else(|e| e.into_inner());
            if guard.0 == sent {
                continue;
            }
            sent = guard.0;
            (guard.1, guard.2)
        };
        let written = if extended {
            stream.write_all(&frame.0.to_extended_bytes(frame.1))
        } else {
            stream.write_all(&frame.0.to_plain_bytes())
        };
        if let Err(e) = written {
            tracing::info!(%peer, "telemetry client left: {e}");
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use reward::telemetry::FRAME_BYTES;

    fn read_frame(stream: &mut TcpStream) -> Telemetry {
        let mut bytes = [0; FRAME_BYTES];
        stream.read_exact(&mut bytes).expect("a whole frame");
        Telemetry::from_plain_bytes(&bytes)
    }

    #[test]
    fn clients_get_whole_frames_with_advancing_position_and_may_reconnect() {
        let server = TelemetryServer::bind("127.0.0.1:0").unwrap();
        for _client in 0..2 {
            let mut stream = TcpStream::connect(server.address()).unwrap();
            stream
                .set_read_timeout(Some(Duration::from_secs(5)))
                .unwrap();
            // Publish until the client has seen 20 frames, each 44 bytes, x increasing.
            let mut last_x = f32::NEG_INFINITY;
            let mut x = 0.0;
            let mut seen = 0;
            while seen < 20 {
                x += 1.0;
                let frame = Telemetry {
                    x,
                    speed: 100.0,
                    ..Telemetry::default()
                };
                server.publish(&frame, 0);
                std::thread::sleep(Duration::from_millis(2));
                let frame = read_frame(&mut stream);
                assert!(frame.x > last_x, "{} then {}", last_x, frame.x);
                assert_eq!(frame.speed, 100.0);
                last_x = frame.x;
                seen += 1;
            }
        }
    }

    #[test]
    fn a_client_that_asks_gets_extended_frames_with_the_game_time() {
        let server = TelemetryServer::bind("127.0.0.1:0").unwrap();
        let client = reward::TelemetryClient::connect(&server.address().to_string()).unwrap();
        let deadline = std::time::Instant::now() + Duration::from_secs(5);
        let received = loop {
            server.publish(
                &Telemetry {
                    x: 3.0,
                    ..Telemetry::default()
                },
                4321,
            );
            if let Ok(received) = client.wait_newer(0, Duration::from_millis(20)) {
                break received;
            }
            assert!(std::time::Instant::now() < deadline, "no frame");
        };
        assert_eq!(
            (received.telemetry.x, received.game_time_ms),
            (3.0, Some(4321))
        );
    }

    #[test]
    fn busy_port_is_a_clear_error() {
        let first = TelemetryServer::bind("127.0.0.1:0").unwrap();
        let err = TelemetryServer::bind(&first.address().to_string())
            .err()
            .expect("port taken")
            .to_string();
        assert!(err.contains("is another `rtrl sim`"), "{err}");
    }
}
