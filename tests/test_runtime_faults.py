"""Camera fault injection: right in distribution, right in what the policy receives."""

import numpy as np
import pytest

from panoptes.interfaces import Frame
from panoptes.runtime.faults import FaultConfig, FaultyFrameSource


class TickingSource:
    """N cameras; every call is the next 10 Hz capture (timestamps advance by 0.1 s)."""

    def __init__(self, n: int = 21, dt: float = 0.1) -> None:
        self.camera_names = [f"cam{i}" for i in range(n)]
        self.t = -dt
        self.dt = dt
        self.seq = -1

    def latest_frames(self):
        self.t += self.dt
        self.seq += 1
        img = np.full((4, 4, 3), self.seq % 256, np.uint8)
        return [Frame(camera=c, timestamp=self.t, image=img, seq=self.seq) for c in self.camera_names]


def test_dropout_fraction_is_five_percent_and_frames_are_marked_failed():
    src = FaultyFrameSource(TickingSource(), FaultConfig(dropout_p=0.05, seed=1))
    failed = 0
    for _ in range(1000):
        for f in src.latest_frames():
            if not f.valid:
                failed += 1
                assert not f.image.any()  # a failed camera delivers no picture
    n = 21 * 1000
    assert src.stats.steps == n
    assert failed == src.stats.dropped
    assert abs(failed / n - 0.05) < 0.006  # binomial sd is 0.0015


def test_latency_draws_cover_the_configured_range_and_serve_stale_frames():
    cfg = FaultConfig(latency_p=0.10, latency_min_s=0.0, latency_max_s=0.5, seed=2)
    src = FaultyFrameSource(TickingSource(), cfg)
    stale = 0
    for step in range(1000):
        for f in src.latest_frames():
            assert f.valid  # late frames still look valid: the policy gets them as they are
            if f.seq != step:
                stale += 1
                assert f.seq < step
    s = src.stats
    assert abs(s.delayed_fraction - 0.10) < 0.01
    d = np.array(s.drawn_delays)
    assert d.min() >= 0.0 and d.max() <= 0.5
    assert d.min() < 0.02 and d.max() > 0.48  # the whole range is used
    assert abs(d.mean() - 0.25) < 0.02
    ages = np.array(s.served_ages)[50:]  # after the history has filled
    drawn = d[-len(ages) :]
    # Served frames are the newest at least `delay` old, at 10 Hz: age in [delay, delay + 0.1).
    assert np.all(ages >= drawn - 1e-9) and np.all(ages < drawn + 0.1 + 1e-9)
    assert stale > 0


def test_no_faults_passes_frames_through():
    src = FaultyFrameSource(TickingSource(3), FaultConfig())
    for step in range(20):
        frames = src.latest_frames()
        assert [f.seq for f in frames] == [step] * 3 and all(f.valid for f in frames)


@pytest.mark.parametrize("bad", [dict(dropout_p=1.5), dict(latency_p=-0.1), dict(latency_min_s=0.6, latency_max_s=0.5)])
def test_bad_fault_configs_raise(bad):
    with pytest.raises(ValueError):
        FaultConfig(**bad)
