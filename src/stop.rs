//! The one stop flag of every command that runs until stopped.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;

/// The one stop flag of every command that runs until stopped: raised by Ctrl-C and
/// SIGTERM (the handler is installed by the first call), so that the command ends its loop,
/// releases keys and saves what it must. Commands that never call it keep the default
/// signal behaviour.
pub fn stop_flag() -> anyhow::Result<&'static AtomicBool> {
    static STOP: AtomicBool = AtomicBool::new(false);
    static HANDLER: OnceLock<Result<(), String>> = OnceLock::new();
    HANDLER
        .get_or_init(|| {
            ctrlc::set_handler(|| STOP.store(true, Ordering::Relaxed)).map_err(|e| e.to_string())
        })
        .clone()
        .map_err(anyhow::Error::msg)
        .context("installing the Ctrl-C / SIGTERM handler")?;
    Ok(&STOP)
}
