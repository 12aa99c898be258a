//! `rtrl sim`: the synthetic game in real time. A window titled `rtrl-sim` (or none, headless),
//! physics in fixed steps kept in step with the wall clock, the arrow keys / WASD to drive and
//! Delete / Backspace to respawn (or the autopilot), and the telemetry server.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use control::Action;
use minifb::{InputCallback, Key, Window, WindowOptions};

use crate::autopilot::Autopilot;
use crate::car::CarParams;
use crate::drawing::{draw_hud, draw_text};
use crate::render::{Appearance, Camera, Raster, Renderer};
use crate::server::{ServerError, TelemetryServer};
use crate::track::Track;
use crate::world::{PHYSICS_DT, World};

/// The title live capture looks for.
pub const WINDOW_TITLE: &str = "rtrl-sim";
/// Most physics steps run to catch up in one frame (after a stall the game slows instead).
const MAX_CATCH_UP_STEPS: u64 = 200;

#[derive(Debug, thiserror::Error)]
pub enum GameError {
    #[error(transparent)]
    Server(#[from] ServerError),
    #[error("cannot open the {WINDOW_TITLE} window: {0} (is DISPLAY set to a running X server?)")]
    Window(String),
}

#[derive(Clone, Debug)]
pub struct GameOptions {
    pub width: usize,
    pub height: usize,
    /// Where the telemetry server listens (`127.0.0.1:9000` like the game's plugin).
    pub telemetry_address: String,
    pub autopilot: bool,
    pub headless: bool,
    pub hud: bool,
    pub appearance: Appearance,
    /// Frames (window updates and telemetry frames) per second.
    pub frame_rate: f64,
    /// Simulated seconds per real second (1 is real time; more for quick tests).
    pub time_scale: f64,
    /// Stop after this many real seconds (`None`: until the window closes or `stop`).
    pub duration: Option<Duration>,
}

impl Default for GameOptions {
    fn default() -> Self {
        Self {
            width: 958,
            height: 488,
            telemetry_address: "127.0.0.1:9000".into(),
            autopilot: false,
            headless: false,
            hud: true,
            appearance: Appearance::default(),
            frame_rate: 100.0,
            time_scale: 1.0,
            duration: None,
        }
    }
}

/// What happened in one run of the game.
#[derive(Clone, Debug, Default)]
pub struct GameReport {
    pub frames: u64,
    /// Race time of the last finish, seconds.
    pub finish_time: Option<f64>,
    pub respawns: u64,
}

/// Runs the game until the window closes, Escape, `stop`, or the duration is over. `on_ready`
/// is called once the telemetry server listens, with its address.
pub fn run(
    track: Arc<Track>,
    options: &GameOptions,
    stop: &AtomicBool,
    on_ready: impl FnOnce(std::net::SocketAddr),
) -> Result<GameReport, GameError> {
    let server = TelemetryServer::bind(&options.telemetry_address)?;
    let respawn_pressed = Arc::new(AtomicBool::new(false));
    let mut window = if options.headless {
        None
    } else {
        let mut window = Window::new(
            WINDOW_TITLE,
            options.width,
            options.height,
            WindowOptions::default(),
        )
        .map_err(|e| GameError::Window(e.to_string()))?;
        window.set_target_fps(0);
        window.set_input_callback(Box::new(RespawnPresses(respawn_pressed.clone())));
        Some(window)
    };
    on_ready(server.address());
    let raster = Arc::new(Raster::new(&track));
    let renderer = Renderer::new(
        &track,
        raster,
        options.width,
        options.height,
        Camera::default(),
        options.appearance,
    );
    let mut world = World::new(track, CarParams::default());
    let pilot = options.autopilot.then(|| Autopilot::new(&world));
    let mut rgba = vec![0u8; 4 * options.width * options.height];
    let mut pixels = vec![0u32; options.width * options.height];
    let frame_period = Duration::from_secs_f64(1.0 / options.frame_rate);
    let started = Instant::now();
    let mut physics_steps = 0u64;
    let mut report = GameReport::default();
    let mut respawn_held = false;
    loop {
        let frame_start = Instant::now();
        if stop.load(Ordering::Relaxed) || options.duration.is_some_and(|d| started.elapsed() >= d)
        {
            break;
        }
        let action = match (&window, &pilot) {
            (_, Some(pilot)) => pilot.act(&world),
            (Some(window), None) => {
                if !window.is_open() || window.is_key_down(Key::Escape) {
                    break;
                }
                // A press since the last frame counts even if released already: a tap shorter
                // than a frame (a slow frame under load) still respawns, as in the game.
                let pressed = respawn_pressed.swap(false, Ordering::Relaxed);
                if pressed && !respawn_held {
                    world.reset();
                    report.respawns += 1;
                }
                respawn_held = RESPAWN_KEYS.iter().any(|&key| window.is_key_down(key));
                keyboard_action(window)
            }
            (None, None) => Action::default(),
        };
        // Physics: as many fixed steps as the (scaled) wall clock asks for.
        let due = (started.elapsed().as_secs_f64() * options.time_scale / PHYSICS_DT) as u64;
        for _ in 0..due.saturating_sub(physics_steps).min(MAX_CATCH_UP_STEPS) {
            world.physics_step(action);
        }
        physics_steps = due;
        if let Some(time) = world.finish_time() {
            if report.finish_time.is_none() {
                tracing::info!("finished in {time:.2} s");
            }
            report.finish_time = Some(time);
        }
        server.publish(&world.telemetry(), (world.time() * 1000.0) as u32);
        if let Some(window) = window.as_mut() {
            if !window.is_open() {
                break;
            }
            renderer.render(world.pose(), &mut rgba);
            if options.hud {
                let telemetry = world.telemetry();
                draw_hud(
                    &mut rgba,
                    options.width,
                    f64::from(telemetry.speed),
                    world.time(),
                );
            }
            if let Some(time) = world.finish_time() {
                draw_finish(&mut rgba, options.width, time);
            }
            for (pixel, rgba) in pixels.iter_mut().zip(rgba.chunks_exact(4)) {
                *pixel = u32::from_be_bytes([0, rgba[0], rgba[1], rgba[2]]);
            }
            window
                .update_with_buffer(&pixels, options.width, options.height)
                .map_err(|e| GameError::Window(e.to_string()))?;
        }
        report.frames += 1;
        if let Some(rest) = frame_period.checked_sub(frame_start.elapsed()) {
            std::thread::sleep(rest);
        }
    }
    Ok(report)
}

/// Delete or Backspace respawns.
const RESPAWN_KEYS: [Key; 2] = [Key::Delete, Key::Backspace];

/// Latches every press of a respawn key as the window's events arrive, between frames.
struct RespawnPresses(Arc<AtomicBool>);

impl InputCallback for RespawnPresses {
    fn add_char(&mut self, _: u32) {}

    fn set_key_state(&mut self, key: Key, down: bool) {
        if down && RESPAWN_KEYS.contains(&key) {
            self.0.store(true, Ordering::Relaxed);
        }
    }
}

/// Arrow keys or WASD: gas, brake, left, right (full deflection, like a keyboard in the game).
fn keyboard_action(window: &Window) -> Action {
    let down = |keys: [Key; 2]| keys.iter().any(|&key| window.is_key_down(key));
    let axis = |positive: bool, negative: bool| f32::from(positive) - f32::from(negative);
    Action::new(
        axis(down([Key::Up, Key::W]), false),
        axis(down([Key::Down, Key::S]), false),
        axis(down([Key::Right, Key::D]), down([Key::Left, Key::A])),
    )
}

/// The finish time in large digits in the middle of the frame, on a dark band.
fn draw_finish(rgba: &mut [u8], width: usize, time: f64) {
    let height = rgba.len() / (4 * width);
    let scale = (height / 40).max(2);
    let band = (height / 2 - 4 * scale, height / 2 + 4 * scale);
    for row in band.0..band.1 {
        for pixel in rgba[4 * row * width..4 * (row + 1) * width].chunks_exact_mut(4) {
            pixel.copy_from_slice(&[70, 20, 20, 255]);
        }
    }
    let text = format!("{time:.2}");
    let left = width.saturating_sub(text.len() * 4 * scale) / 2;
    draw_text(
        rgba,
        width,
        (band.0 + 2 * scale, left),
        scale,
        &text,
        [255, 220, 60, 255],
    );
}
