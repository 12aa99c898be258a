"""The live env from Python on the real `rtrl sim` window under Xvfb: window capture, key
presses and telemetry over loopback in the real-time loop at 20 Hz, and every key let go on
Ctrl-C and on an uncaught exception."""

from __future__ import annotations

import signal
import socket
import struct
import subprocess
import sys
import textwrap
import time

import numpy as np
from gymnasium.utils.env_checker import check_env

import rtrl

BEAMS, HISTORY = 19, 4


def follow_the_gap(floats: np.ndarray, max_speed_kmh: float = 50.0) -> np.ndarray:
    """Steers toward the longest beam of the newest scan, gas below max_speed while the road
    ahead is open (as rtrl's env::follow_the_gap)."""
    speed = floats[0] * 1000.0
    newest = floats[1 + (HISTORY - 1) * BEAMS : 1 + HISTORY * BEAMS]
    centre = (BEAMS - 1) / 2
    steer = np.clip((centre - int(np.argmax(newest))) / (centre / 3), -1, 1)
    gas = 1.0 if speed < max_speed_kmh and newest[BEAMS // 2] > 0.25 else 0.0
    return np.array([gas, 0.0, steer], np.float32)


def live_env(sim_window, **kwargs):
    live = {"telemetry": sim_window.address, "telemetry_timeout": 3.0, "track": "oval"}
    return rtrl.make("live-sim", live=live, **kwargs)


def test_the_live_env_drives_the_sim_window_at_20_hz_without_a_timeout(sim_window):
    with live_env(sim_window) as env:
        # The checker's pauses between steps time steps out; they only restart the clock.
        check_env(env, skip_render_check=True)
    env = live_env(sim_window)
    assert env.metadata["render_fps"] == 20.0
    assert env.observation_space.shape == (83,)
    observation, info = env.reset(seed=0)
    first, total, steps = info["path_index"], 0.0, 0
    while steps < 200:
        observation, reward, terminated, truncated, info = env.step(follow_the_gap(observation))
        total += reward
        steps += 1
        if terminated or truncated:
            observation, info = env.reset()
    env.wait()
    report = env.benchmarks()
    env.close()
    assert report["timeouts"] == 0, report
    assert abs(report["mean_period_ms"] - 50.0) < 1.0, report
    assert report["steps"] >= 200, report
    assert total > 2.0, f"the car drove along the path: reward {total}, path {first}…{info}"


def telemetry(address: str) -> socket.socket:
    host, port = address.rsplit(":", 1)
    stream = socket.create_connection((host, int(port)), timeout=5)
    return stream


def newest_controls(stream: socket.socket) -> tuple[float, float, float]:
    """Gas, brake and steer of the newest 44-byte telemetry frame (after 150 ms of frames)."""
    frame, started = None, time.monotonic()
    while frame is None or time.monotonic() - started < 0.15:
        data = b""
        while len(data) < 44:
            data += stream.recv(44 - len(data))
        frame = struct.unpack("<11f", data)
    _speed, _distance, _x, _y, _z, steer, gas, brake, *_ = frame
    return gas, brake, steer


DRIVER = """
import sys, time
import numpy as np
import rtrl
env = rtrl.make("live-sim", live={{"telemetry": "{address}", "telemetry_timeout": 3.0, "track": "oval"}})
env.reset(seed=0)
print("driving", flush=True)
try:
    for step in range(10_000):
        env.step(np.array([1.0, 0.0, 0.3], np.float32))
        if step == 100 and "{end}" == "raise":
            raise RuntimeError("a bug in the training script")
except KeyboardInterrupt:
    print("interrupted", flush=True)
    time.sleep(30)  # the env stays open: the keys must be up all the same
"""


def start_driver(address: str, end: str) -> subprocess.Popen:
    script = textwrap.dedent(DRIVER.format(address=address, end=end))
    driver = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert driver.stdout.readline().strip() == "driving", driver.stderr.read()
    return driver


def wait_for_gas(stream: socket.socket) -> None:
    deadline = time.monotonic() + 10
    while newest_controls(stream)[0] != 1.0:
        assert time.monotonic() < deadline, "the driver never pressed gas"


def test_ctrl_c_lets_every_key_go_while_the_env_stays_open(sim_window):
    stream = telemetry(sim_window.address)
    driver = start_driver(sim_window.address, "interrupt")
    try:
        wait_for_gas(stream)
        driver.send_signal(signal.SIGINT)
        assert driver.stdout.readline().strip() == "interrupted"
        time.sleep(0.2)
        assert newest_controls(stream) == (0.0, 0.0, 0.0)
        assert driver.poll() is None, "the script still runs, its env open"
    finally:
        driver.kill()
        driver.wait()


def test_a_script_that_dies_of_an_exception_lets_every_key_go(sim_window):
    stream = telemetry(sim_window.address)
    driver = start_driver(sim_window.address, "raise")
    try:
        wait_for_gas(stream)
        _, stderr = driver.communicate(timeout=30)
        assert "a bug in the training script" in stderr
        time.sleep(0.2)
        assert newest_controls(stream) == (0.0, 0.0, 0.0)
    finally:
        driver.kill()
        driver.wait()


def test_sigterm_lets_every_key_go_and_ends_the_script_as_sigterm_does(sim_window):
    stream = telemetry(sim_window.address)
    driver = start_driver(sim_window.address, "terminate")
    try:
        wait_for_gas(stream)
        driver.send_signal(signal.SIGTERM)
        assert driver.wait(timeout=10) == -signal.SIGTERM
        time.sleep(0.2)
        assert newest_controls(stream) == (0.0, 0.0, 0.0)
    finally:
        driver.kill()
        driver.wait()
