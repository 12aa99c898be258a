//! rtrl's environments for Python (`rtrl._rtrl`): the core that `python/rtrl/envs.py` wraps in
//! Gymnasium envs. An env steps with the GIL released, and its observations reach NumPy
//! without a copy: the arrays take over the vectors the env built.

mod settings;

use std::sync::Mutex;
use std::time::Instant;

use env::{
    DelayedEnv, Env, ImageShape, Info, LiveRacing, Observation, PENDULUM_STEPS, Pendulum,
    RealTimeEnv, SimEnv,
};
use numpy::{IntoPyArray, PyArrayMethods, PyReadonlyArray1};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rand::{RngExt, SeedableRng};

use crate::settings::EnvSettings;

pyo3::create_exception!(
    _rtrl,
    EnvError,
    PyRuntimeError,
    "An rtrl env failed: a missing window, a silent telemetry feed, a bad track or path file, \
     an action of the wrong size, a step after the episode's end."
);

fn env_error(error: env::EnvError) -> PyErr {
    EnvError::new_err(error.to_string())
}

type BoxedEnv = Box<dyn Env + Send>;

/// `reset`'s floats, images (or `None`) and info.
type Reset<'py> = (Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyDict>);
/// `step`'s floats, images (or `None`), reward, terminated, truncated and info.
type Stepped<'py> = (
    Bound<'py, PyAny>,
    Bound<'py, PyAny>,
    f64,
    bool,
    bool,
    Bound<'py, PyDict>,
);

/// One env: the synthetic racing world, the pendulum or the live game in the real-time loop,
/// delayed or not.
#[pyclass(module = "rtrl._rtrl")]
struct Core {
    /// `None` once closed (a live env's keys are up and its window let go).
    env: Mutex<Option<BoxedEnv>>,
    /// The shape of the observation's images, if it has any.
    images: Option<ImageShape>,
    /// Seconds per step of the real-time loop (`[real_time] time_step`).
    time_step: f64,
}

/// The world of `Core::new`.
enum World {
    Sim,
    Pendulum,
    Live,
}

impl World {
    fn parse(name: &str) -> PyResult<Self> {
        match name {
            "sim" => Ok(Self::Sim),
            "pendulum" => Ok(Self::Pendulum),
            "live" => Ok(Self::Live),
            _ => Err(PyValueError::new_err(format!(
                "no world {name:?}: sim, pendulum or live"
            ))),
        }
    }
}

#[pymethods]
impl Core {
    /// The env of `world` with the settings of `config` (an rtrl config file's text, called
    /// `config_name` in errors) and `overrides` (a JSON object of config sections) on top;
    /// `delayed` wraps it in random delays (`[delays]`), `None` leaves that to `[train]
    /// delayed`. `seed` seeds what the env draws before its first seeded reset.
    #[new]
    #[pyo3(signature = (world, config, config_name, overrides, delayed, seed))]
    fn new(
        py: Python<'_>,
        world: &str,
        config: &str,
        config_name: &str,
        overrides: &str,
        delayed: Option<bool>,
        seed: u64,
    ) -> PyResult<Self> {
        let world = World::parse(world)?;
        let settings =
            EnvSettings::read(config_name, config, overrides).map_err(PyValueError::new_err)?;
        // Connecting to a live game waits for its feed: without the GIL.
        let env = py
            .detach(|| make(world, &settings, delayed, seed))
            .map_err(env_error)?;
        Ok(Self {
            images: env.observation_space().images,
            time_step: settings.real_time.time_step,
            env: Mutex::new(Some(env)),
        })
    }

    /// The observation's layout: `segments` (name, length) of the floats in order, `images`
    /// (depth, side) or `None`, the action's `action_dim`, and the real-time loop's
    /// `time_step` (seconds; what a live env keeps to).
    fn spec<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let env = self.open()?;
        let space = env.observation_space();
        let spec = PyDict::new(py);
        let segments: Vec<(String, usize)> = space
            .segments
            .iter()
            .map(|segment| (segment.name.clone(), segment.len))
            .collect();
        spec.set_item("segments", segments)?;
        spec.set_item(
            "images",
            space.images.map(|shape| (shape.depth, shape.side)),
        )?;
        spec.set_item("action_dim", env.action_space().dim)?;
        spec.set_item("time_step", self.time_step)?;
        Ok(spec)
    }

    /// A new episode whose random draws (start pose, delays) follow from `seed`: the
    /// observation's floats, its images (or `None`) and the info.
    fn reset<'py>(&mut self, py: Python<'py>, seed: u64) -> PyResult<Reset<'py>> {
        let env = self.open()?;
        let (observation, info) = py.detach(|| env.reset(Some(seed))).map_err(env_error)?;
        let (floats, images) = arrays(py, observation, self.images)?;
        Ok((floats, images, info_dict(py, &info)?))
    }

    /// One time step with `action`: floats, images, reward, terminated, truncated, info.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f32>,
    ) -> PyResult<Stepped<'py>> {
        // A copy: another Python thread may write the array while the GIL is released.
        let action = action.as_slice()?.to_vec();
        let env = self.open()?;
        let step = py.detach(|| env.step(&action)).map_err(env_error)?;
        let (floats, images) = arrays(py, step.observation, self.images)?;
        let info = info_dict(py, &step.info)?;
        Ok((
            floats,
            images,
            step.reward,
            step.terminated,
            step.truncated,
            info,
        ))
    }

    /// Pauses the world after the step in flight and lets go of its controls (a live game:
    /// every key up); the next `step` returns that step's observation.
    fn wait(&mut self, py: Python<'_>) -> PyResult<()> {
        let env = self.open()?;
        py.detach(|| env.pause()).map_err(env_error)
    }

    /// The real-time loop's timing so far as JSON (`None` for a turn-based env).
    fn loop_report(&mut self) -> PyResult<Option<String>> {
        let report = self.open()?.loop_report();
        Ok(report.map(|report| serde_json::to_string(&report).expect("plain numbers")))
    }

    /// Lets go of the env: a live game's keys go up and its window and feed are closed.
    /// Closing twice is harmless; any other call afterwards fails.
    fn close(&mut self, py: Python<'_>) {
        let env = self.env.get_mut().unwrap_or_else(|e| e.into_inner()).take();
        py.detach(|| drop(env));
    }

    /// The Rust baseline of the Python speed benchmark (benches/python_env.py): `steps`
    /// steps with uniform random actions in `[-1, 1]`, resetting when an episode ends, all in
    /// Rust; returns the seconds they took.
    fn time_random_steps(&mut self, py: Python<'_>, steps: usize, seed: u64) -> PyResult<f64> {
        let env = self.open()?;
        let dim = env.action_space().dim;
        py.detach(|| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let started = Instant::now();
            env.reset(Some(seed))?;
            let mut action = vec![0.0; dim];
            for _ in 0..steps {
                action.fill_with(|| rng.random_range(-1.0..=1.0));
                if env.step(&action)?.done() {
                    env.reset(Some(rng.random()))?;
                }
            }
            Ok(started.elapsed().as_secs_f64())
        })
        .map_err(env_error)
    }
}

impl Core {
    fn open(&mut self) -> PyResult<&mut BoxedEnv> {
        self.env
            .get_mut()
            .unwrap_or_else(|e| e.into_inner())
            .as_mut()
            .ok_or_else(|| EnvError::new_err("the env is closed"))
    }
}

fn make(
    world: World,
    settings: &EnvSettings,
    delayed: Option<bool>,
    seed: u64,
) -> Result<BoxedEnv, env::EnvError> {
    let racing = settings.racing();
    let env: BoxedEnv = match world {
        World::Sim => Box::new(SimEnv::new(&settings.sim, &racing, seed)?),
        World::Pendulum => Box::new(Pendulum::new(PENDULUM_STEPS, seed)),
        World::Live => {
            let interface = LiveRacing::connect(&settings.live, &racing, &settings.keyboard)?;
            Box::new(RealTimeEnv::new(interface, racing.timing)?)
        }
    };
    Ok(if delayed.unwrap_or(settings.train.delayed) {
        Box::new(DelayedEnv::new(env, settings.delays.clone(), seed)?)
    } else {
        env
    })
}

/// The observation as NumPy arrays that own its vectors: floats `(n,)` float32, images
/// `(depth, side, side)` uint8 or `None`.
fn arrays(
    py: Python<'_>,
    observation: Observation,
    shape: Option<ImageShape>,
) -> PyResult<(Bound<'_, PyAny>, Bound<'_, PyAny>)> {
    let floats = observation.floats.into_pyarray(py).into_any();
    let images = match (observation.images, shape) {
        (Some(images), Some(shape)) => images
            .into_pyarray(py)
            .reshape([shape.depth, shape.side, shape.side])?
            .into_any(),
        _ => py.None().into_bound(py),
    };
    Ok((floats, images))
}

/// What a step knows besides the reward, as Gymnasium's info: `end` ("finished",
/// "no_progress", "strayed"), `path_index`, `position` (x, y, z metres), `lap_time` (s) and
/// `delays` (ω, α, κ in steps), each only where the env has it.
fn info_dict<'py>(py: Python<'py>, info: &Info) -> PyResult<Bound<'py, PyDict>> {
    let dict = PyDict::new(py);
    if let Some(end) = info.end {
        let name = serde_json::to_value(end).expect("a unit variant");
        dict.set_item("end", name.as_str())?;
    }
    if let Some(index) = info.path_index {
        dict.set_item("path_index", index)?;
    }
    if let Some(position) = info.position {
        dict.set_item("position", position)?;
    }
    if let Some(lap_time) = info.lap_time {
        dict.set_item("lap_time", lap_time)?;
    }
    if let Some(delays) = info.delays {
        let inner = PyDict::new(py);
        inner.set_item("omega", delays.omega)?;
        inner.set_item("alpha", delays.alpha)?;
        inner.set_item("kappa", delays.kappa)?;
        dict.set_item("delays", inner)?;
    }
    Ok(dict)
}

#[pymodule]
fn _rtrl(module: &Bound<'_, PyModule>) -> PyResult<()> {
    // The env's warnings (a timed-out time step) on stderr; RTRL_LOG=info says more.
    let filter = tracing_subscriber::EnvFilter::try_from_env("RTRL_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
    module.add_class::<Core>()?;
    module.add("EnvError", module.py().get_type::<EnvError>())?;
    let tracks: Vec<&str> = tracks::catalogue::BUILT_IN
        .iter()
        .map(|(name, _)| *name)
        .collect();
    module.add("BUILT_IN_TRACKS", tracks)?;
    Ok(())
}
