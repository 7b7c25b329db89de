"""The names of the dicts that cross room boundaries: batches, observations, stats, shard records.

One place states which keys each dict holds, with shapes and dtypes; everything else imports the
names from here instead of repeating string literals (``tests/test_keys.py`` checks that no module
slides back to literals, and that the real datasets and the observer build exactly these keys).

Style: plain ``Final[str]`` constants, not a ``StrEnum``. The values are written to disk (shard
``meta.json``, sidecars, the manifest's stats, feature-cache file names) and into checkpoints (the
normaliser stats, loaded with ``weights_only``), so they must stay exact ``str`` objects: an enum
member pickled into a checkpoint would be a new class to load, and ``repr``/f-strings of it differ.
Type checkers read a ``Final`` string constant as its literal, so ``batch[ACTION]`` is checked
against the ``TypedDict``s below as if it were ``batch["action"]``.

The TypedDicts describe; they are not enforced at run time (they are plain dicts). Tensor and array
types are named in comments: B batch, T_o observation steps, T_p predicted steps, N_cam cameras (in
the observation variant's order), H x W image size, J joints (``robot.n_joints``), F feature width,
L episode length, V feature variants (1 + jittered copies). Joints and actions are model radians.

Names that belong to outside formats (LeRobot's ``observation.state``, the release checkpoint's
normaliser keys, robot layout YAML fields) are not here: they live beside the code that speaks them.

This module sits at the bottom of the house and imports nothing from panoptes (nor torch or numpy
at run time). No ``from __future__ import annotations``: a TypedDict must see ``NotRequired``
itself, not a string, to know which keys are optional; only the tensor types are quoted.
"""

from typing import TYPE_CHECKING, Any, Final, NotRequired, TypedDict

if TYPE_CHECKING:  # only for the annotations below; importing this module costs nothing
    import numpy as np
    import torch

# ---- batch and observation keys (contracts.md "Batch / observation dicts") ------------------------------
IMAGES: Final = "images"  # uint8 RGB frames (..., T_o, N_cam, H, W, 3)
FEATURES: Final = "features"  # encoder features (..., T_o, N_cam, F), in place of IMAGES (feature cache)
CAMERA_VALID: Final = "camera_valid"  # bool (..., T_o, N_cam); False = the camera failed at that step
JOINTS: Final = "joints"  # follower joints (..., T_o, J), raw model radians
ACTION: Final = "action"  # target joints (..., T_p, J), raw model radians
EPISODE: Final = "episode"  # training batches: which episode of the dataset each window is from
T: Final = "t"  # training batches: the step each window ends its observations at
LOADER_STATS: Final = "_stats"  # a worker's corruption counts, riding on its batches; WindowLoader pops it

OBSERVATION_KEYS: Final = (IMAGES, FEATURES)  # a batch or observation holds exactly one of them

# ---- normaliser statistics (panoptes.data.statistics.NormalizerStats, checkpoints' "stats") -------------
POSE: Final = "pose"  # camera pose (3 position + 6-D rotation), shared over cameras
STATS_KEYS: Final = (JOINTS, ACTION, POSE)  # in this order

# ---- compute_loss output --------------------------------------------------------------------------------
LOSS: Final = "loss"
BLINK_RATE: Final = "blink_rate"

# ---- the shard format (panoptes.data.schema): <key>.meta.json and <episode>.json sidecars ----------------
# JOINTS and ACTION are meta fields too (one step's (J,) lists), and JOINTS is the sidecar's (L, J).
META_EPISODE: Final = "episode"  # the episode id (str); same value as EPISODE, another meaning
META_INDEX: Final = "index"
META_TIMESTAMP: Final = "timestamp"
CAM_TIMESTAMP: Final = "cam_timestamp"
CAM_VALID: Final = "cam_valid"
SIDECAR_ENTRY: Final = "entry"

# ---- the feature cache: one <name>.npy per array in each episode folder (panoptes.data.features) --------
META_OK: Final = "meta_ok"
IMAGES_OK: Final = "images_ok"
CACHED_STEP_ARRAYS: Final = (JOINTS, ACTION, CAMERA_VALID, META_OK, IMAGES_OK)  # besides FEATURES


class ImageBatch(TypedDict):
    """A training batch of decoded images (``data.windows.ImageWindows`` through ``WindowLoader``);
    what ``WholeBodyPolicy.compute_loss`` takes. Inside a worker it also carries ``LOADER_STATS``."""

    images: "torch.Tensor"  # uint8 (B, T_o, N_cam, H, W, 3) RGB
    camera_valid: "torch.Tensor"  # bool (B, T_o, N_cam)
    joints: "torch.Tensor"  # float32 (B, T_o, J)
    action: "torch.Tensor"  # float32 (B, T_p, J)
    episode: "torch.Tensor"  # int64 (B,): index into the dataset's episodes
    t: "torch.Tensor"  # int64 (B,): the window's step


class FeatureBatch(TypedDict):
    """A training batch from the feature cache (``data.feature_dataset.FeatureWindows``): ``features``
    in place of ``images``, everything else as ``ImageBatch``."""

    features: "torch.Tensor"  # float32 (B, T_o, N_cam, F) (float16 on disk)
    camera_valid: "torch.Tensor"  # bool (B, T_o, N_cam)
    joints: "torch.Tensor"  # float32 (B, T_o, J)
    action: "torch.Tensor"  # float32 (B, T_p, J)
    episode: "torch.Tensor"  # int64 (B,)
    t: "torch.Tensor"  # int64 (B,)


Batch = ImageBatch | FeatureBatch


class RuntimeObservation(TypedDict):
    """What ``runtime.observer.ObservationAssembler.observation()`` builds (numpy, B = 1) and
    ``runtime.runner.policy_input`` turns into a ``PolicyObservation``."""

    images: "np.ndarray"  # uint8 (B, T_o, N_cam, H, W, 3); a failed camera's frame is black
    camera_valid: "np.ndarray"  # bool (B, T_o, N_cam); all True under blink mode "black"
    joints: "np.ndarray"  # float32 (B, T_o, J)


class PolicyObservation(TypedDict):
    """What a policy's ``predict_action`` / ``observation_memory`` read: ``images`` or ``features``
    (``features`` wins when both are there), ``camera_valid`` (all valid when absent) and ``joints``.
    A training batch is one too (its ``action``, ``episode`` and ``t`` are not read)."""

    images: NotRequired["torch.Tensor"]  # uint8 (B, T_o, N_cam, H, W, 3)
    features: NotRequired["torch.Tensor"]  # float (B, T_o, N_cam, F)
    camera_valid: NotRequired["torch.Tensor"]  # bool (B, T_o, N_cam)
    joints: "torch.Tensor"  # float (B, T_o, J)


class LossOutput(TypedDict):
    """``WholeBodyPolicy.compute_loss``'s result."""

    loss: "torch.Tensor"  # scalar, with grad
    blink_rate: "torch.Tensor"  # scalar, detached: the fraction of camera-steps blink dropped


class RangeDict(TypedDict):
    min: list[float]
    max: list[float]


class StatsDict(TypedDict):
    """``NormalizerStats.to_dict()``: the plain layout checkpoints store (keys ``STATS_KEYS``)."""

    joints: RangeDict  # J values each
    action: RangeDict  # J
    pose: RangeDict  # 9


class StepMeta(TypedDict):
    """One sample's ``meta.json`` in a shard (``data.writer`` writes it, ``data.reader`` and
    ``data.validate`` read it); camera lists are in the manifest's recorded-camera order."""

    episode: str  # the episode id
    index: int  # the step, 0..L-1
    timestamp: float  # seconds
    joints: list[float]  # (J,) follower
    action: list[float]  # (J,) leader / expert target
    cam_timestamp: list[float]  # (N_recorded,) capture times
    cam_valid: list[bool]  # (N_recorded,)


class Sidecar(TypedDict):
    """``<episode>.json`` beside each shard: its manifest entry and every step's joints (for stats)."""

    entry: dict[str, Any]  # ``data.writer.EpisodeEntry`` fields
    joints: list[list[float]]  # (L, J)


class CachedSteps(TypedDict):
    """The small per-step arrays of one feature-cache episode (``<name>.npy`` files, kept in RAM by
    ``FeatureWindows``); ``features.npy`` beside them is float16 (L, N_cam, V, F), memory-mapped."""

    joints: "np.ndarray"  # float32 (L, J)
    action: "np.ndarray"  # float32 (L, J)
    camera_valid: "np.ndarray"  # bool (L, N_cam)
    meta_ok: "np.ndarray"  # bool (L,)
    images_ok: "np.ndarray"  # bool (L,)
