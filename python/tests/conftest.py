"""Fixtures of the Python package's tests: the `rtrl sim` window on the X display, started
from the rtrl binary of this checkout and killed by PID when the test ends."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def skip(reason: str):
    """Skips the test; where nothing may be skipped (./x python-test: RTRL_NO_SKIP=1), fails."""
    if os.environ.get("RTRL_NO_SKIP"):
        pytest.fail(f"cannot run: {reason}")
    pytest.skip(reason)


def rtrl_binary() -> Path:
    """The rtrl binary: $RTRL_BIN (./x python-test sets it), else the newest build here."""
    if "RTRL_BIN" in os.environ:
        return Path(os.environ["RTRL_BIN"])
    built = [ROOT / "target" / profile / "rtrl" for profile in ("debug", "release")]
    built = [path for path in built if path.exists()]
    if not built:
        skip("no rtrl binary: cargo build --bin rtrl")
    return max(built, key=lambda path: path.stat().st_mtime)


class SimWindow:
    """A running `rtrl sim --port 0` and the telemetry address it printed."""

    def __init__(self, *args: str):
        self.process = subprocess.Popen(
            [str(rtrl_binary()), "sim", "--port", "0", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        line = self.process.stdout.readline()
        _, found, address = line.strip().rpartition("telemetry on ")
        if not found:
            self.stop()
            raise RuntimeError(f"no telemetry address in {line!r}")
        self.address = address
        self.focus()

    def focus(self) -> None:
        deadline = time.monotonic() + 20
        while True:
            found = subprocess.run(
                ["xdotool", "search", "--name", "^rtrl-sim$"], capture_output=True, text=True
            ).stdout.split()
            if found:
                break
            assert time.monotonic() < deadline, "no rtrl-sim window"
            time.sleep(0.1)
        subprocess.run(["xdotool", "windowactivate", "--sync", found[0]], check=True)

    def stop(self) -> None:
        self.process.kill()
        self.process.wait()


@pytest.fixture
def sim_window():
    """The `rtrl sim` window on the oval (needs an X display and xdotool: ./x python-test)."""
    if not os.environ.get("DISPLAY") or shutil.which("xdotool") is None:
        skip("no X display or no xdotool (./x python-test starts Xvfb and openbox)")
    window = SimWindow("--track", "oval")
    yield window
    window.stop()
