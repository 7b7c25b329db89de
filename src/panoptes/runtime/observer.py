"""Observation assembly: from a FrameSource and a JointSource, sampled at the observation rate, the
last T_o steps as the policy's observation dict.

A camera whose frame is invalid, or older than ``max_frame_age_s`` (a frozen capture process), or
whose sequence number has not moved for ``max_frame_age_s``, counts as failed at that step. How a
failed camera reaches the policy is the blink mode it was trained with: ``mask`` sets
``camera_valid=False`` (attention mask), ``black`` sends a black image marked valid.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from panoptes.interfaces import Clock, Frame, FrameSource, JointSource
from panoptes.keys import CAMERA_VALID, IMAGES, JOINTS, RuntimeObservation


@dataclass(frozen=True, kw_only=True)
class ObservationStep:
    time: float
    images: np.ndarray  # (N_cam, H, W, 3) uint8
    camera_valid: np.ndarray  # (N_cam,) bool: what the policy is told (all True in blink mode black)
    masked: np.ndarray  # (N_cam,) bool: the cameras this step counted as failed, in either blink mode
    joints: np.ndarray  # (J,)
    frame_age: np.ndarray  # (N_cam,) seconds


class ObservationAssembler:
    def __init__(
        self,
        frames: FrameSource,
        joints: JointSource,
        cameras: Sequence[str],
        T_o: int,
        clock: Clock,
        blink_mode: str = "mask",
        max_frame_age_s: float = 1.0,
    ) -> None:
        if T_o < 1:
            raise ValueError(f"T_o must be >= 1, got {T_o}")
        if blink_mode not in ("mask", "black"):
            raise ValueError(f"blink_mode must be 'mask' or 'black', got {blink_mode!r}")
        available = list(frames.camera_names)
        missing = [c for c in cameras if c not in available]
        if missing:
            raise KeyError(f"the frame source has no camera(s) {missing}; it has {available}")
        self.frames = frames
        self.joints = joints
        self.cameras = list(cameras)
        self._index = [available.index(c) for c in self.cameras]
        self.T_o = T_o
        self.clock = clock
        self.blink_mode = blink_mode
        self.max_frame_age_s = max_frame_age_s
        self.history: deque[ObservationStep] = deque(maxlen=T_o)
        self._last_seq: dict[str, tuple[int, float]] = {}  # camera -> (seq, time it last changed)

    def reset(self) -> None:
        self.history.clear()
        self._last_seq.clear()

    def sample(self) -> ObservationStep:
        now = self.clock.now()
        frames = self.frames.latest_frames()
        chosen: list[Frame] = [frames[i] for i in self._index]
        state = self.joints.read_joints()
        valid = np.ones(len(chosen), dtype=bool)
        age = np.zeros(len(chosen))
        images = []
        for k, f in enumerate(chosen):
            age[k] = now - f.timestamp
            ok = f.valid and age[k] <= self.max_frame_age_s
            if f.seq >= 0:
                seq, since = self._last_seq.get(f.camera, (f.seq, now))
                if f.seq != seq:
                    since = now
                self._last_seq[f.camera] = (f.seq, since)
                ok = ok and (now - since) <= self.max_frame_age_s
            valid[k] = ok
            images.append(f.image if ok else np.zeros_like(f.image))
        step = ObservationStep(
            time=now,
            images=np.stack(images) if images else np.zeros((0, 1, 1, 3), np.uint8),
            camera_valid=valid if self.blink_mode == "mask" else np.ones_like(valid),
            masked=~valid,
            joints=np.asarray(state.position, dtype=np.float32),
            frame_age=age,
        )
        self.history.append(step)
        return step

    def observation(self) -> RuntimeObservation:
        """``images`` (1, T_o, N, H, W, 3) uint8, ``camera_valid`` (1, T_o, N), ``joints`` (1, T_o, J);
        fewer than T_o samples so far are padded by repeating the oldest, as in training."""
        if not self.history:
            raise RuntimeError("no observation sampled yet; call sample() first")
        steps = list(self.history)
        steps = [steps[0]] * (self.T_o - len(steps)) + steps
        return {
            IMAGES: np.stack([s.images for s in steps])[None],
            CAMERA_VALID: np.stack([s.camera_valid for s in steps])[None],
            JOINTS: np.stack([s.joints for s in steps])[None].astype(np.float32),
        }
