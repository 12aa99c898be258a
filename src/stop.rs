//! The one stop flag of every command that runs until stopped.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;

static STOP: AtomicBool = AtomicBool::new(false);

/// The one stop flag of every command that runs until stopped: raised by Ctrl-C and
/// SIGTERM (the handler is installed by the first call), so that the command ends its loop,
/// releases keys and saves what it must. On Windows a closed console, a logoff or a shutdown
/// raise it too, and let go of every key at once: the system ends the process as soon as the
/// handler returns. Commands that never call it keep the default signal behaviour.
pub fn stop_flag() -> anyhow::Result<&'static AtomicBool> {
    static HANDLER: OnceLock<Result<(), String>> = OnceLock::new();
    HANDLER
        .get_or_init(|| {
            ctrlc::set_handler(|| STOP.store(true, Ordering::Relaxed))
                .map_err(|e| e.to_string())?;
            #[cfg(windows)]
            console::let_go_when_windows_ends_the_process().map_err(|e| e.to_string())?;
            Ok(())
        })
        .clone()
        .map_err(anyhow::Error::msg)
        .context("installing the Ctrl-C / SIGTERM handler")?;
    Ok(&STOP)
}

/// The console handler of the events after which Windows ends the process: ctrlc's handler
/// raises the flag and returns at once, and the process would be gone before its loop let go
/// of a key. This one lets go of every key rtrl may hold on the handler's own thread
/// (`control::keyboard::release_every_key_anywhere`, tested on a live window in
/// `tests/live.rs`), then returns.
#[cfg(windows)]
mod console {
    use std::sync::atomic::Ordering;

    use windows_sys::Win32::System::Console::{
        CTRL_CLOSE_EVENT, CTRL_LOGOFF_EVENT, CTRL_SHUTDOWN_EVENT, SetConsoleCtrlHandler,
    };
    use windows_sys::core::BOOL;

    pub(super) unsafe extern "system" fn on_event(event: u32) -> BOOL {
        match event {
            CTRL_CLOSE_EVENT | CTRL_LOGOFF_EVENT | CTRL_SHUTDOWN_EVENT => {
                super::STOP.store(true, Ordering::Relaxed);
                if let Err(error) = control::keyboard::release_every_key_anywhere() {
                    eprintln!("letting go of the keys as Windows ends rtrl: {error}");
                }
                1
            }
            // Ctrl-C and Ctrl-Break: ctrlc's handler, then the command's own way out.
            _ => 0,
        }
    }

    /// Installs it after ctrlc's (the last installed is asked first).
    pub fn let_go_when_windows_ends_the_process() -> std::io::Result<()> {
        // SAFETY: a function of the handler's signature, installed once and never removed.
        if unsafe { SetConsoleCtrlHandler(Some(on_event), 1) } == 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(())
    }
}

/// Run under Wine by `./x test` (the Windows program's unit tests): the handler as Windows calls
/// it. (Wine reports no key state for scan-code input to a process without a window, so that
/// the keys go up is shown where it can be seen: `tests/live.rs` on the sim window, by the same
/// release; here, that the release's SendInput calls succeed on Windows' code path.)
#[cfg(all(test, windows))]
mod tests {
    use windows_sys::Win32::System::Console::{CTRL_C_EVENT, CTRL_CLOSE_EVENT};

    use super::*;

    #[test]
    fn a_closed_console_raises_the_stop_flag_and_lets_go_of_every_key() {
        // SAFETY: the handler, called as Windows calls it.
        assert_eq!(
            unsafe { console::on_event(CTRL_C_EVENT) },
            0,
            "Ctrl-C is ctrlc's"
        );
        assert!(!STOP.load(Ordering::Relaxed));
        assert_eq!(unsafe { console::on_event(CTRL_CLOSE_EVENT) }, 1);
        assert!(STOP.load(Ordering::Relaxed));
        control::keyboard::release_every_key_anywhere().expect("SendInput takes every key-up");
    }
}
