"""The observation assembler: windows, padding, camera health, blink modes."""

import numpy as np
import pytest

from panoptes.interfaces import Frame, JointState
from panoptes.runtime.observer import ObservationAssembler


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)


class Robot:
    """Frames whose validity, timestamps and sequence numbers the test controls."""

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self.camera_names = ["a", "b", "c"]
        self.valid = {"a": True, "b": True, "c": True}
        self.frozen: set[str] = set()
        self.seq = 0

    def latest_frames(self):
        self.seq += 1
        out = []
        for i, c in enumerate(self.camera_names):
            seq = 1 if c in self.frozen else self.seq
            ts = 0.0 if c in self.frozen else self.clock.t
            out.append(Frame(camera=c, timestamp=ts, image=np.full((2, 2, 3), 10 * (i + 1), np.uint8),
                             valid=self.valid[c], seq=seq))  # fmt: skip
        return out

    def read_joints(self):
        return JointState(timestamp=self.clock.t, position=np.array([self.clock.t, -self.clock.t]))


def make(blink="mask", cameras=("c", "a"), T_o=2):
    clock = Clock()
    robot = Robot(clock)
    return clock, robot, ObservationAssembler(robot, robot, cameras, T_o, clock, blink_mode=blink, max_frame_age_s=0.5)


def test_window_is_padded_then_slides_and_keeps_camera_order():
    clock, robot, obs = make(T_o=3)
    obs.sample()
    o = obs.observation()
    assert o["images"].shape == (1, 3, 2, 2, 2, 3) and o["joints"].shape == (1, 3, 2)
    assert np.all(o["joints"][0, :, 0] == 0.0)  # padded by repeating the first step
    assert o["images"][0, 0, 0, 0, 0, 0] == 30 and o["images"][0, 0, 1, 0, 0, 0] == 10  # "c" then "a"
    for t in (0.1, 0.2, 0.3):
        clock.t = t
        obs.sample()
    np.testing.assert_allclose(obs.observation()["joints"][0, :, 0], [0.1, 0.2, 0.3])


def test_invalid_camera_is_masked_or_blacked():
    for blink, valid_flag in (("mask", False), ("black", True)):
        clock, robot, obs = make(blink=blink)
        robot.valid["a"] = False
        obs.sample()
        o = obs.observation()
        assert o["camera_valid"][0, -1].tolist() == [True, valid_flag]
        assert not o["images"][0, -1, 1].any() and o["images"][0, -1, 0].all()


def test_the_step_marks_masked_only_the_cameras_the_runtime_failed():
    """In both blink modes ``masked`` is the runtime's own decision: a failed camera is masked, a valid
    camera whose picture is all black (lying face down on the table) is not."""
    for blink in ("mask", "black"):
        clock, robot, obs = make(blink=blink, cameras=("a", "b", "c"))
        robot.valid["a"] = False

        def latest_frames(frames_of=robot.latest_frames):
            frames = frames_of()
            frames[1] = Frame(camera="b", timestamp=frames[1].timestamp, image=np.zeros((2, 2, 3), np.uint8),
                              valid=True, seq=frames[1].seq)  # fmt: skip
            return frames

        robot.latest_frames = latest_frames
        step = obs.sample()
        assert step.masked.tolist() == [True, False, False], blink
        assert not step.images[1].any()  # b really is black, and still not masked


def test_frozen_camera_becomes_invalid_after_max_age():
    clock, robot, obs = make()
    robot.frozen.add("a")
    obs.sample()
    assert obs.observation()["camera_valid"][0, -1].tolist() == [True, True]
    clock.t = 0.6  # its frame is now 0.6 s old, beyond max_frame_age_s = 0.5
    obs.sample()
    assert obs.observation()["camera_valid"][0, -1].tolist() == [True, False]


def test_unknown_camera_and_empty_window_raise():
    clock = Clock()
    robot = Robot(clock)
    with pytest.raises(KeyError, match="no camera"):
        ObservationAssembler(robot, robot, ["zzz"], 2, clock)
    with pytest.raises(RuntimeError, match="sample"):
        ObservationAssembler(robot, robot, ["a"], 2, clock).observation()
