//! The telemetry client: reads the game plugin's feed on a thread of its own,
//! frames it on exactly 44 bytes whatever the TCP segmentation, keeps only the newest frame
//! with a sequence number and its arrival time, reconnects with backoff when the feed drops,
//! and says clearly when nothing fresh arrives instead of hanging.

use std::io::{ErrorKind, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::telemetry::{EXTENDED_BYTES, EXTENDED_MAGIC, EXTENDED_REQUEST, FRAME_BYTES, Telemetry};

/// How long a read waits before the thread looks at its stop flag.
const READ_POLL: Duration = Duration::from_millis(100);
const FIRST_BACKOFF: Duration = Duration::from_millis(50);
const MAX_BACKOFF: Duration = Duration::from_secs(2);

#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    #[error(
        "no fresh telemetry from {address} for {seconds:.1} s — is the plugin loaded and the game on a map? ({state})"
    )]
    Silent {
        address: String,
        seconds: f64,
        state: String,
    },
    #[error("bad telemetry address `{0}`: {1}")]
    Address(String, String),
}

/// One frame as received.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Received {
    pub telemetry: Telemetry,
    /// The game's clock at this frame, from rtrl's extended frame (`None` from a plain plugin).
    pub game_time_ms: Option<u32>,
    /// 1 for the first frame this client received, then one more per frame (across
    /// reconnections).
    pub sequence: u64,
    pub received_at: Instant,
}

impl Received {
    /// How long ago the frame arrived.
    pub fn age(&self) -> Duration {
        self.received_at.elapsed()
    }
}

#[derive(Default)]
struct Shared {
    latest: Mutex<Option<Received>>,
    arrived: Condvar,
    connected: AtomicBool,
    connections: std::sync::atomic::AtomicU64,
    /// Frames refused as implausible, and why the newest of them was.
    rejected: std::sync::atomic::AtomicU64,
    rejection: Mutex<Option<String>>,
}

/// A connection to the telemetry feed, kept up until dropped.
pub struct TelemetryClient {
    address: String,
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
    reader: Option<JoinHandle<()>>,
}

impl TelemetryClient {
    /// Starts reading from `address` (`127.0.0.1:9000` for the game's plugin). Returns at
    /// once; the connection is made (and remade) in the background.
    pub fn connect(address: &str) -> Result<Self, TelemetryError> {
        let resolved = address
            .to_socket_addrs()
            .map_err(|e| TelemetryError::Address(address.to_owned(), e.to_string()))?
            .next()
            .ok_or_else(|| {
                TelemetryError::Address(address.to_owned(), "resolves to nothing".into())
            })?;
        let shared = Arc::new(Shared::default());
        let stop = Arc::new(AtomicBool::new(false));
        let reader = {
            let (shared, stop) = (shared.clone(), stop.clone());
            std::thread::Builder::new()
                .name("telemetry".into())
                .spawn(move || read_forever(resolved, &shared, &stop))
                .expect("spawn the telemetry reader")
        };
        Ok(Self {
            address: address.to_owned(),
            shared,
            stop,
            reader: Some(reader),
        })
    }

    /// The newest frame so far, if any.
    pub fn latest(&self) -> Option<Received> {
        *lock(&self.shared.latest)
    }

    /// Times the feed was (re)connected.
    pub fn connections(&self) -> u64 {
        self.shared.connections.load(Ordering::Relaxed)
    }

    /// Frames refused so far because no car could send them ([`Telemetry::implausible`]).
    pub fn rejected(&self) -> u64 {
        self.shared.rejected.load(Ordering::Relaxed)
    }

    /// The first frame newer than `sequence` (0: any frame), waiting at most `timeout`.
    pub fn wait_newer(&self, sequence: u64, timeout: Duration) -> Result<Received, TelemetryError> {
        let started = Instant::now();
        let guard = lock(&self.shared.latest);
        let (guard, _) = self
            .shared
            .arrived
            .wait_timeout_while(guard, timeout, |latest| {
                latest.is_none_or(|r| r.sequence <= sequence)
            })
            .unwrap_or_else(|e| e.into_inner());
        match *guard {
            Some(received) if received.sequence > sequence => Ok(received),
            _ => Err(TelemetryError::Silent {
                address: self.address.clone(),
                seconds: started.elapsed().as_secs_f64(),
                state: match (
                    self.shared.connected.load(Ordering::Relaxed),
                    lock(&self.shared.rejection).clone(),
                ) {
                    (false, _) => "cannot connect".into(),
                    (true, None) => "connected, but no frames".into(),
                    (true, Some(why)) => format!(
                        "connected, but {} frames were refused, the newest because {why}",
                        self.rejected()
                    ),
                },
            }),
        }
    }
}

impl Drop for TelemetryClient {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(reader) = self.reader.take() {
            let _ = reader.join();
        }
    }
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(|e| e.into_inner())
}

fn read_forever(address: std::net::SocketAddr, shared: &Shared, stop: &AtomicBool) {
    let mut backoff = FIRST_BACKOFF;
    let mut sequence = 0;
    while !stop.load(Ordering::Relaxed) {
        match TcpStream::connect_timeout(&address, Duration::from_secs(1)) {
            Ok(stream) => {
                shared.connected.store(true, Ordering::Relaxed);
                shared.connections.fetch_add(1, Ordering::Relaxed);
                tracing::info!(%address, "telemetry connected");
                backoff = FIRST_BACKOFF;
                read_frames(stream, shared, stop, &mut sequence);
                shared.connected.store(false, Ordering::Relaxed);
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                tracing::warn!(%address, "telemetry connection lost; reconnecting");
            }
            Err(e) => tracing::debug!(%address, "telemetry connect failed: {e}"),
        }
        let until = Instant::now() + backoff;
        while Instant::now() < until && !stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(10));
        }
        backoff = (backoff * 2).min(MAX_BACKOFF);
    }
}

/// Reads until the connection ends or `stop`; publishes the newest whole frame of each read.
/// The first bytes tell the kind of frame: rtrl's extended frames start with its magic, plain
/// frames never do.
fn read_frames(mut stream: TcpStream, shared: &Shared, stop: &AtomicBool, sequence: &mut u64) {
    if stream.set_read_timeout(Some(READ_POLL)).is_err() {
        return;
    }
    // Ask for extended frames; a plain plugin never reads this.
    let _ = stream.write_all(&EXTENDED_REQUEST);
    let mut buffer = [0u8; 64 * EXTENDED_BYTES];
    // Bytes of a frame not yet complete, carried to the next read.
    let mut pending = 0;
    let mut frame_bytes = None;
    while !stop.load(Ordering::Relaxed) {
        let read = match stream.read(&mut buffer[pending..]) {
            Ok(0) => return,
            Ok(read) => read,
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => continue,
            Err(_) => return,
        };
        let received_at = Instant::now();
        let filled = pending + read;
        let size = match frame_bytes {
            Some(size) => size,
            None if filled < EXTENDED_MAGIC.len() => {
                pending = filled;
                continue;
            }
            None => {
                let extended = buffer[..EXTENDED_MAGIC.len()] == EXTENDED_MAGIC;
                *frame_bytes.insert(if extended {
                    EXTENDED_BYTES
                } else {
                    FRAME_BYTES
                })
            }
        };
        let whole = filled / size;
        if whole > 0 {
            let newest = &buffer[(whole - 1) * size..whole * size];
            let decoded = if size == EXTENDED_BYTES {
                let Some((telemetry, time)) =
                    Telemetry::from_extended_bytes(newest.try_into().expect("one frame"))
                else {
                    tracing::warn!("telemetry stream out of step; reconnecting");
                    return;
                };
                (telemetry, Some(time))
            } else {
                (
                    Telemetry::from_plain_bytes(newest.try_into().expect("one frame")),
                    None,
                )
            };
            if let Some(why) = decoded.0.implausible() {
                // Not published: no observation, reward or path point is made of it.
                if shared.rejected.fetch_add(1, Ordering::Relaxed) == 0 {
                    tracing::warn!("refused a telemetry frame: {why}");
                }
                *lock(&shared.rejection) = Some(why);
            } else {
                *lock(&shared.rejection) = None;
                *sequence += whole as u64;
                *lock(&shared.latest) = Some(Received {
                    telemetry: decoded.0,
                    game_time_ms: decoded.1,
                    sequence: *sequence,
                    received_at,
                });
                shared.arrived.notify_all();
            }
        }
        pending = filled - whole * size;
        buffer.copy_within(whole * size..filled, 0);
    }
}

#[cfg(test)]
mod tests {
    use std::net::TcpListener;

    use super::*;

    fn frame(x: f32) -> [u8; FRAME_BYTES] {
        Telemetry {
            x,
            speed: 2.0 * x,
            ..Telemetry::default()
        }
        .to_plain_bytes()
    }

    #[test]
    fn frames_no_car_sends_are_refused_and_a_feed_of_only_those_says_why() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let client = TelemetryClient::connect(&listener.local_addr().unwrap().to_string()).unwrap();
        let (mut server, _) = listener.accept().unwrap();
        let bad = [
            Telemetry {
                x: f32::NAN,
                ..Telemetry::default()
            },
            Telemetry {
                gas: 7.0,
                ..Telemetry::default()
            },
        ];
        for frame in bad {
            server.write_all(&frame.to_plain_bytes()).unwrap();
            std::thread::sleep(Duration::from_millis(50));
        }
        let err = client
            .wait_newer(0, Duration::from_millis(300))
            .unwrap_err();
        assert!(
            err.to_string()
                .contains("2 frames were refused, the newest because gas = 7 lies outside [0, 1]"),
            "{err}"
        );
        assert_eq!((client.rejected(), client.latest()), (2, None));
        server.write_all(&frame(1.0)).unwrap();
        let good = client.wait_newer(0, Duration::from_secs(5)).unwrap();
        assert_eq!((good.sequence, good.telemetry.x), (1, 1.0));
    }

    #[test]
    fn frames_split_anyhow_by_tcp_arrive_whole_and_newest() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let client = TelemetryClient::connect(&listener.local_addr().unwrap().to_string()).unwrap();
        let (mut server, _) = listener.accept().unwrap();
        server.set_nodelay(true).unwrap();
        // Three frames cut at odd places: 10, 50, 5, then the rest.
        let bytes: Vec<u8> = [frame(1.0), frame(2.0), frame(3.0)].concat();
        let mut last = 0;
        for cut in [10, 60, 65, bytes.len()] {
            server.write_all(&bytes[last..cut]).unwrap();
            last = cut;
            std::thread::sleep(Duration::from_millis(30));
        }
        let received = client.wait_newer(2, Duration::from_secs(5)).unwrap();
        assert_eq!(received.sequence, 3);
        assert_eq!(received.telemetry.x, 3.0);
        assert!((received.telemetry.speed - 6.0).abs() < 1e-5);
        assert!(received.age() < Duration::from_secs(5));
    }

    #[test]
    fn one_byte_writes_and_many_frames_in_one_write_both_frame_right() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let client = TelemetryClient::connect(&listener.local_addr().unwrap().to_string()).unwrap();
        let (mut server, _) = listener.accept().unwrap();
        server.set_nodelay(true).unwrap();
        for byte in frame(1.0) {
            server.write_all(&[byte]).unwrap();
            server.flush().unwrap();
            std::thread::sleep(Duration::from_millis(2));
        }
        let one = client.wait_newer(0, Duration::from_secs(5)).unwrap();
        assert_eq!(
            (one.sequence, one.telemetry.x, one.game_time_ms),
            (1, 1.0, None)
        );
        // Five frames in one write: all counted, the newest kept.
        let five: Vec<u8> = (2..7).flat_map(|k| frame(k as f32)).collect();
        server.write_all(&five).unwrap();
        let newest = client.wait_newer(5, Duration::from_secs(5)).unwrap();
        assert_eq!((newest.sequence, newest.telemetry.x), (6, 6.0));
    }

    #[test]
    fn extended_frames_carry_the_game_time_when_asked_for() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let client = TelemetryClient::connect(&listener.local_addr().unwrap().to_string()).unwrap();
        let (mut server, _) = listener.accept().unwrap();
        let mut request = [0; 8];
        server.read_exact(&mut request).unwrap();
        assert_eq!(request, EXTENDED_REQUEST);
        let telemetry = Telemetry::from_plain_bytes(&frame(4.0));
        let bytes = [
            telemetry.to_extended_bytes(1000),
            telemetry.to_extended_bytes(1016),
        ]
        .concat();
        server.write_all(&bytes[..30]).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        server.write_all(&bytes[30..]).unwrap();
        let received = client.wait_newer(1, Duration::from_secs(5)).unwrap();
        assert_eq!(
            (received.telemetry.x, received.game_time_ms),
            (4.0, Some(1016))
        );
    }

    #[test]
    fn a_restarted_server_is_reconnected() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let address = listener.local_addr().unwrap();
        let client = TelemetryClient::connect(&address.to_string()).unwrap();
        let (mut first, _) = listener.accept().unwrap();
        first.write_all(&frame(1.0)).unwrap();
        let one = client.wait_newer(0, Duration::from_secs(5)).unwrap();
        // The game quits: connection and listening socket gone. It comes back on the same port.
        drop(first);
        drop(listener);
        std::thread::sleep(Duration::from_millis(300));
        let listener = TcpListener::bind(address).unwrap();
        let (mut second, _) = listener.accept().unwrap();
        second.write_all(&frame(7.0)).unwrap();
        let two = client
            .wait_newer(one.sequence, Duration::from_secs(5))
            .unwrap();
        assert_eq!(two.telemetry.x, 7.0);
        assert_eq!(client.connections(), 2);
    }

    #[test]
    fn a_silent_feed_is_a_clear_error_not_a_hang() {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let address = listener.local_addr().unwrap().to_string();
        let client = TelemetryClient::connect(&address).unwrap();
        let (_quiet, _) = listener.accept().unwrap();
        let err = client
            .wait_newer(0, Duration::from_millis(300))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("is the plugin loaded and the game on a map?"),
            "{err}"
        );
        assert!(err.contains("connected, but no frames"), "{err}");
        drop(listener);
        let nobody = TelemetryClient::connect("127.0.0.1:1").unwrap();
        let err = nobody
            .wait_newer(0, Duration::from_millis(200))
            .unwrap_err()
            .to_string();
        assert!(err.contains("cannot connect"), "{err}");
    }
}
