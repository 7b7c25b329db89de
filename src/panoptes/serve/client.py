"""``RemotePolicy``: a policy server seen as the runner's ``ChunkPolicy``.

It has what the runner uses of a local ``InferenceEngine`` (``camera_names``, ``T_o``, ``T_p``, ``T_a``,
``predict_action(obs)`` and ``prefetch(obs)``), so the runner's schedule, its prefetch and its latency
accounting run unchanged: the chunk time the runner measures is the round trip.

Every call has a deadline; a server that is slow, gone or answering nonsense raises
``PolicyServerError`` (a ``panoptes.errors.PolicyUnavailable``), which the runner turns into holding
the follower where it is and stopping. Every action of a chunk is checked against the robot's joint
limits (this side's robot description, not the server's word) before the runner may send it on.
"""

from __future__ import annotations

import itertools
import os
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from panoptes.errors import ConfigError, PolicyUnavailable
from panoptes.robot.description import RobotDescription
from panoptes.serve import protocol
from panoptes.serve.codec import FrameEncoder, fill_observation


class PolicyServerError(PolicyUnavailable):
    """The policy server gave no usable answer; the message names it."""


def check_address(address: str) -> None:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"policy server {address!r}: give HOST:PORT, e.g. 127.0.0.1:{protocol.DEFAULT_PORT}")


@dataclass(frozen=True, kw_only=True)
class ClientConfig:
    address: str  # HOST:PORT
    token: str
    timeout_s: float = 3.0  # a chunk (or prefetch) not answered by then: hold and stop
    connect_timeout_s: float = 10.0  # the first call (Spec)
    jpeg_quality: int = 90
    # An action this far outside a joint's limits is refused (the runner clamps smaller excursions,
    # as it does a local policy's); a server that sends more is not trusted with the servos.
    limit_margin_rad: float = 0.05

    def __post_init__(self) -> None:
        check_address(self.address)
        if not self.token:
            raise ConfigError(
                f"no token for policy server {self.address}: give its token file or set {protocol.TOKEN_ENV}"
            )
        if self.timeout_s <= 0 or self.connect_timeout_s <= 0:
            raise ConfigError(f"timeouts must be > 0 s, got {self.timeout_s} and {self.connect_timeout_s}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")
        if self.limit_margin_rad < 0:
            raise ConfigError(f"limit_margin_rad must be >= 0, got {self.limit_margin_rad}")


@dataclass
class ClientStats:
    chunks: int = 0
    prefetches: int = 0
    request_bytes: deque[int] = field(default_factory=lambda: deque(maxlen=10_000))  # per chunk request
    round_trip_s: deque[float] = field(default_factory=lambda: deque(maxlen=10_000))  # per chunk, as sent
    server_s: deque[float] = field(default_factory=lambda: deque(maxlen=10_000))  # per chunk, the server's
    inference_s: deque[float] = field(default_factory=lambda: deque(maxlen=10_000))  # per chunk, the policy's


class RemotePolicy:
    """The policy behind ``config.address``, for ``robot`` (whose joint limits every action is checked
    against). Connecting asks the server for its spec and checks that it fits the robot."""

    def __init__(self, config: ClientConfig, robot: RobotDescription) -> None:
        grpc = protocol.import_grpc()

        self.config = config
        self.address = config.address
        self.robot = robot
        self.limits = np.asarray(robot.joint_limits, dtype=np.float64)
        self.stats = ClientStats()
        self._ids = itertools.count(1)
        self._channel = grpc.insecure_channel(
            config.address,
            options=[("grpc.max_receive_message_length", protocol.MAX_MESSAGE_BYTES),
                     ("grpc.max_send_message_length", protocol.MAX_MESSAGE_BYTES)],
        )  # fmt: skip
        M = protocol.messages()
        self._calls = {
            method: self._channel.unary_unary(
                protocol.method_path(method),
                request_serializer=M[request].SerializeToString,
                response_deserializer=M[reply].FromString,
            )  # fmt: skip
            for method, (request, reply, _) in protocol.METHODS.items()
        }
        spec = self._call("Spec", M["SpecRequest"](), config.connect_timeout_s)
        self.spec = spec
        self._check_spec(spec)
        self.camera_names = list(spec.camera_names)
        self.T_o, self.T_p, self.T_a, self.n_joints = spec.T_o, spec.T_p, spec.T_a, spec.n_joints
        self.blink_mode = spec.blink_mode or "mask"
        self.variant = spec.variant
        self._encoder = FrameEncoder(len(self.camera_names), quality=config.jpeg_quality, keep=self.T_o + 1)

    @classmethod
    def connect(
        cls, address: str, robot: RobotDescription, *, token_file: str | None = None, **options: Any
    ) -> RemotePolicy:
        from panoptes.serve.server import read_token

        check_address(address)  # before the token: the first thing wrong is said first
        return cls(ClientConfig(address=address, token=read_token(token_file, dict(os.environ)), **options), robot)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def encode_stats(self):
        return self._encoder.stats

    # ---- the ChunkPolicy interface ------------------------------------------------------------------
    def predict_action(self, obs: dict[str, Any]) -> np.ndarray:
        """(1, T_p, J) model radians from the server, every action within the joint limits (+ margin)."""
        request = self._request(obs)
        size = request.ByteSize()
        start = time.perf_counter()
        reply = self._call("Chunk", request, self.config.timeout_s)
        self.stats.round_trip_s.append(time.perf_counter() - start)
        self.stats.request_bytes.append(size)
        self.stats.server_s.append(reply.server_s)
        self.stats.inference_s.append(reply.inference_s)
        self.stats.chunks += 1
        return self._checked(reply)[None]

    def prefetch(self, obs: dict[str, Any]) -> None:
        """Hand the server a step a later chunk will use (the runner calls this ahead of the chunk)."""
        self._call("Prefetch", self._request(obs), self.config.timeout_s)
        self.stats.prefetches += 1

    # ---- inside ---------------------------------------------------------------------------------------
    def _request(self, obs: dict[str, Any]) -> Any:
        request = protocol.messages()["ChunkRequest"](request_id=next(self._ids), sent_unix_s=time.time())
        fill_observation(request.observation, obs, self.camera_names, self._encoder)
        return request

    def _call(self, method: str, request: Any, timeout_s: float) -> Any:
        grpc = protocol.import_grpc()

        try:
            return self._calls[method](
                request, timeout=timeout_s, metadata=((protocol.TOKEN_METADATA, self.config.token),)
            )
        except grpc.RpcError as e:
            raise PolicyServerError(self._explain(method, e, timeout_s)) from None

    def _explain(self, method: str, e: Any, timeout_s: float) -> str:
        grpc = protocol.import_grpc()

        code, details = e.code(), (e.details() or "").splitlines()[0] if e.details() else ""
        where = f"policy server {self.address}"
        if code is grpc.StatusCode.DEADLINE_EXCEEDED:
            return f"{where} gave no {method.lower()} answer within {timeout_s:g} s: holding the follower where it is"
        if code is grpc.StatusCode.UNAVAILABLE:
            return (f"{where} is not reachable ({details or 'unavailable'}): holding the follower where it is; "
                    f"is `panoptes serve` running there?")  # fmt: skip
        if code is grpc.StatusCode.UNAUTHENTICATED:
            return f"{where} refused the token: give the server's token (--token-file, or ${protocol.TOKEN_ENV})"
        if code is grpc.StatusCode.INVALID_ARGUMENT:
            return f"{where} refused the observation: {details}"
        return f"{where} failed the {method} call ({code.name}: {details})"

    def _check_spec(self, spec: Any) -> None:
        where = f"policy server {self.address}"
        if spec.protocol != protocol.PROTOCOL_VERSION:
            raise PolicyServerError(f"{where} speaks protocol {spec.protocol}, this client {protocol.PROTOCOL_VERSION}: "
                                    "run the same panoptes version on both machines")  # fmt: skip
        if spec.description_id != self.robot.description_id:
            raise PolicyServerError(f"{where} serves a policy for robot {spec.description_id}, but this robot is "
                                    f"{self.robot.description_id}: serve a checkpoint trained for this robot")  # fmt: skip
        missing = [c for c in spec.camera_names if c not in self.robot.camera_names]
        if missing or spec.n_joints != self.robot.n_joints or not 1 <= spec.T_a <= spec.T_p:
            raise PolicyServerError(f"{where} serves a policy this robot cannot run (cameras missing here: {missing}, "
                                    f"{spec.n_joints} joints against {self.robot.n_joints}, T_a={spec.T_a}, T_p={spec.T_p})")  # fmt: skip

    def _checked(self, reply: Any) -> np.ndarray:
        where = f"policy server {self.address}"
        J = self.robot.n_joints
        if (reply.T_p, reply.n_joints) != (self.T_p, J) or len(reply.actions) != self.T_p * J:
            raise PolicyServerError(f"{where} sent a chunk of {reply.T_p}x{reply.n_joints} ({len(reply.actions)} values), "
                                    f"expected {self.T_p}x{J}: not sent to the servos")  # fmt: skip
        actions = np.asarray(reply.actions, dtype=np.float64).reshape(self.T_p, J)
        if not np.isfinite(actions).all():
            raise PolicyServerError(f"{where} sent NaN or infinite actions: not sent to the servos")
        m = self.config.limit_margin_rad
        lo, hi = self.limits[:, 0] - m, self.limits[:, 1] + m
        bad = np.argwhere((actions < lo) | (actions > hi))
        if len(bad):
            t, j = bad[0]
            raise PolicyServerError(
                f"{where} sent action {t} joint {self.robot.joint_names[j]} = {actions[t, j]:.3f} rad, outside its "
                f"limits [{self.limits[j, 0]:.3f}, {self.limits[j, 1]:.3f}]: not sent to the servos"
            )
        return actions
