"""``PolicyServer``: one loaded policy answering chunk requests over gRPC.

It holds an ``InferenceEngine`` (the same fast path as a local rollout: rolling feature cache, bf16 where
it pays, CUDA graphs on a GPU) and serves ``Spec``, ``Chunk`` and ``Prefetch`` (``protocol.METHODS``).
Every call must carry the shared token; a request that does not fit the policy is refused with
``INVALID_ARGUMENT`` and a one-line reason, and the server goes on serving. It binds to the loopback
address unless told another one.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import logging
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from panoptes.errors import ConfigError, MissingFileError
from panoptes.keys import CAMERA_VALID, IMAGES, JOINTS
from panoptes.serve import protocol
from panoptes.serve.codec import Expected, ObservationRefused, read_observation

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class ServeConfig:
    checkpoint: str
    host: str = "127.0.0.1"
    port: int = protocol.DEFAULT_PORT  # 0: any free port (the bound one is in ``PolicyServer.address``)
    device: str = "auto"  # auto: cuda when there is one
    precision: str = "auto"  # the engine's
    workers: int = 4  # gRPC threads; inference itself is one at a time (the engine's lock)

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port {self.port} is not a TCP port: give 1..65535, or 0 for any free port")
        if self.workers < 1:
            raise ConfigError(f"workers must be >= 1, got {self.workers}")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ConfigError(f"precision {self.precision!r}: choose auto, fp32 or bf16")


def read_token(token_file: str | None, environ: dict[str, str]) -> str:
    """The shared token: the file's first line, else ``$PANOPTES_SERVE_TOKEN``. Neither: an error."""
    if token_file:
        path = Path(token_file)
        if not path.is_file():
            raise MissingFileError(f"token file {path} does not exist: write a secret line into it "
                                   "(e.g. `openssl rand -hex 16 > FILE`) and give the same file to the robot")  # fmt: skip
        lines = path.read_text().splitlines()
        token = lines[0].strip() if lines else ""
        if not token:
            raise ConfigError(f"token file {path} is empty: write a secret line into it")
        return token
    token = environ.get(protocol.TOKEN_ENV, "").strip()
    if not token:
        raise ConfigError(
            f"no token: give --token-file FILE or set {protocol.TOKEN_ENV}; every request must carry it",
            hint="e.g. `openssl rand -hex 16 > token` and use the same file on both machines",
        )
    return token


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class PolicyServer:
    """``start()`` binds and serves in gRPC's threads; ``stop()`` ends it. ``address`` is HOST:PORT."""

    def __init__(self, engine: Any, spec: dict[str, Any], token: str, config: ServeConfig) -> None:
        self.engine = engine
        self.config = config
        self._token = token.encode()
        self._spec_reply = protocol.messages()["PolicySpec"](**spec)
        self._expected = Expected(camera_names=tuple(engine.camera_names), n_joints=engine.n_joints, T_o=engine.T_o)
        self._server = None
        self.address = ""
        self.served = 0
        self.refused = 0

    # ---- lifetime -----------------------------------------------------------------------------------
    def start(self) -> str:
        grpc = protocol.import_grpc()

        options = [
            ("grpc.max_receive_message_length", protocol.MAX_MESSAGE_BYTES),
            ("grpc.max_send_message_length", protocol.MAX_MESSAGE_BYTES),
            ("grpc.so_reuseport", 0),  # a second server on the same port fails instead of sharing it
        ]
        server = grpc.server(futures.ThreadPoolExecutor(max_workers=self.config.workers), options=options,
                             maximum_concurrent_rpcs=4 * self.config.workers)  # fmt: skip
        M = protocol.messages()
        handlers = {}
        for method, (request, reply, _) in protocol.METHODS.items():
            fn = getattr(self, f"_{method.lower()}")
            handlers[method] = grpc.unary_unary_rpc_method_handler(
                self._guarded(fn), request_deserializer=M[request].FromString,
                response_serializer=M[reply].SerializeToString,
            )  # fmt: skip
        server.add_generic_rpc_handlers(
            (grpc.method_handlers_generic_handler(f"{protocol.PACKAGE}.{protocol.SERVICE}", handlers),)
        )
        host = self.config.host
        bind = f"[{host}]" if ":" in host and not host.startswith("[") else host
        try:
            port = server.add_insecure_port(f"{bind}:{self.config.port}")
        except RuntimeError as e:
            raise ConfigError(f"cannot listen on {host}:{self.config.port} ({e}): is another server there?") from e
        if port == 0:
            raise ConfigError(f"cannot listen on {host}:{self.config.port}: the port is taken or the address "
                              "is not this machine's; choose another --port or --host")  # fmt: skip
        server.start()
        self._server = server
        self.address = f"{bind}:{port}"
        return self.address

    def stop(self, grace_s: float = 1.0) -> None:
        if self._server is not None:
            self._server.stop(grace_s).wait()
            self._server = None

    def wait(self, timeout_s: float | None = None) -> bool:
        return self._server.wait_for_termination(timeout_s) if self._server is not None else True

    # ---- calls --------------------------------------------------------------------------------------
    def _guarded(self, fn: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
        grpc = protocol.import_grpc()

        def handle(request: Any, context: Any) -> Any:
            given = dict(context.invocation_metadata()).get(protocol.TOKEN_METADATA, "")
            if not hmac.compare_digest(given.encode() if isinstance(given, str) else given, self._token):
                self.refused += 1
                logger.warning("refused a request from %s: %s token", context.peer(), "no" if not given else "wrong")
                context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or wrong token: give the server's token "
                              f"(--token-file or {protocol.TOKEN_ENV})")  # fmt: skip
            try:
                return fn(request, context)
            except ObservationRefused as e:
                self.refused += 1
                reason = str(e).splitlines()[0]
                logger.warning("refused a request from %s: %s", context.peer(), reason)
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, reason)

        return handle

    def _spec(self, request: Any, context: Any) -> Any:
        return self._spec_reply

    def _chunk(self, request: Any, context: Any) -> Any:
        import torch

        received = time.perf_counter()
        obs = read_observation(request.observation, self._expected, steps=(self._expected.T_o,))
        start = time.perf_counter()
        with torch.inference_mode():
            actions = self.engine.predict_action({k: torch.from_numpy(v) for k, v in obs.items()})
        actions = actions[0].float().cpu().numpy()  # (T_p, J)
        end = time.perf_counter()
        self.served += 1
        return protocol.messages()["ChunkReply"](
            request_id=request.request_id, T_p=actions.shape[0], n_joints=actions.shape[1],
            actions=actions.reshape(-1).tolist(), inference_s=end - start, server_s=end - received,
        )  # fmt: skip

    def _prefetch(self, request: Any, context: Any) -> Any:
        import torch

        received = time.perf_counter()
        obs = read_observation(request.observation, self._expected, steps=tuple(range(1, self._expected.T_o + 1)))
        prefetch = getattr(self.engine, "prefetch", None)
        if prefetch is not None:
            with torch.inference_mode():
                prefetch({k: torch.from_numpy(v) for k, v in obs.items()})
        return protocol.messages()["PrefetchReply"](
            request_id=request.request_id, server_s=time.perf_counter() - received
        )


def load_served_policy(config: ServeConfig) -> tuple[Any, dict[str, Any]]:
    """The checkpoint as an ``InferenceEngine`` on the chosen device, warmed up by one chunk, and its spec."""
    import torch

    from panoptes.policy.inference import InferenceConfig, InferenceEngine
    from panoptes.training.checkpoint import load_policy

    device = config.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    loaded = load_policy(config.checkpoint, map_location=device)
    engine = InferenceEngine(loaded.policy, InferenceConfig(precision=config.precision))
    blink = getattr(getattr(loaded.cfg.blink, "mode", None), "value", "mask")
    spec = {
        "protocol": protocol.PROTOCOL_VERSION, "camera_names": list(engine.camera_names), "T_o": engine.T_o,
        "T_p": engine.T_p, "T_a": engine.T_a, "n_joints": engine.n_joints,
        "description_id": loaded.robot.description_id, "blink_mode": blink, "variant": loaded.cfg.name,
        "device": str(engine.device),
    }  # fmt: skip
    warm_up(engine)
    return engine, spec


def warm_up(engine: Any, side: int = 64) -> None:
    """One chunk on black frames: lazy initialisation and CUDA graph capture happen before the first
    client waits on them. The feature cache is emptied after."""
    import torch

    n, T_o = len(engine.camera_names), engine.T_o
    obs = {
        IMAGES: torch.zeros(1, T_o, n, side, side, 3, dtype=torch.uint8),
        CAMERA_VALID: torch.ones(1, T_o, n, dtype=torch.bool),
        JOINTS: torch.zeros(1, T_o, engine.n_joints),
    }
    with torch.inference_mode():
        engine.predict_action(obs)
    engine.reset()


@contextmanager
def server_process(
    checkpoint: str | Path, token_file: str | Path, *extra: str, start_timeout_s: float = 180.0
) -> Iterator[tuple[subprocess.Popen, str, list[str]]]:
    """``panoptes serve`` in a child process on a free loopback port, for benchmarks and tests: yields
    (the process, its HOST:PORT, its stderr lines so far); SIGTERM at the end (SIGKILL if it lingers)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "panoptes.cli.main", "serve", "--checkpoint", str(checkpoint), "--port", "0",
         "--token-file", str(token_file), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    lines: queue.Queue[str] = queue.Queue()
    errors: list[str] = []
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    threading.Thread(target=lambda: errors.extend(proc.stderr), daemon=True).start()
    try:
        try:
            first = lines.get(timeout=start_timeout_s)
        except queue.Empty:
            raise RuntimeError(
                f"panoptes serve printed no address in {start_timeout_s:g} s: {''.join(errors)}"
            ) from None
        yield proc, json.loads(first)["address"], errors
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
