"""The device-to-host clock mapping used for synchronisation."""

from __future__ import annotations

import numpy as np

from capture_service.sources.base import GlobalClock


def simulate(drift_ppm: float, spike_frames: range = range(0)) -> np.ndarray:
    """Errors (ns) of the mapped capture time over 20 s of frames with USB latency jitter."""
    rng = np.random.default_rng(3)
    clock = GlobalClock()
    errors = []
    offset = 5_000_000_000  # device clock started 5 s after the host's epoch... any constant
    for k in range(600):
        t_true = k * 33_333_333
        t_device = round(t_true * (1 + drift_ppm * 1e-6))
        latency = 1_000_000 + rng.exponential(400_000) + (40_000_000 if k in spike_frames else 0)
        t_host = offset + t_true + int(latency)
        errors.append(clock.to_host(t_device, t_host) - (offset + t_true))
    return np.array(errors[60:])


def test_mapping_is_stable_despite_latency_jitter():
    err = simulate(0.0)
    assert err.max() - err.min() < 300_000  # within 0.3 ms of a constant bias
    assert 800_000 < np.median(err) < 1_400_000  # the bias is the minimum latency


def test_mapping_follows_clock_drift():
    err = simulate(40.0)
    # 40 ppm over 20 s would be 0.8 ms if the drift were not tracked
    assert err.max() - err.min() < 400_000


def test_a_second_of_delayed_frames_does_not_move_the_mapping():
    err = simulate(10.0, spike_frames=range(200, 230))
    assert err.max() - err.min() < 400_000


def test_restarted_device_clock_resets_the_mapping():
    clock = GlobalClock()
    for k in range(50):
        clock.to_host(10_000_000_000 + k * 33_000_000, 50_000_000_000 + k * 33_000_000)
    mapped = clock.to_host(1_000_000, 60_000_000_000)  # clock back near zero: a new device session
    assert mapped == 60_000_000_000


def test_early_latency_spike_does_not_tilt_the_mapping():
    """A slow start (first frames delayed while everything loads) must not read as drift."""
    rng = np.random.default_rng(5)
    clock = GlobalClock()
    errors = []
    for k in range(120):
        t_true = k * 33_333_333
        spike = 25_000_000 if k < 15 else 0
        t_host = t_true + 1_000_000 + int(rng.exponential(300_000)) + spike
        errors.append(clock.to_host(t_true, t_host) - t_true)
    assert max(abs(e) for e in errors[15:]) < 5_000_000
