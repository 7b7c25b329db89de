"""The policy server: a real `panoptes serve` process on the loopback, answering the real client."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pytest

from panoptes.errors import PolicyUnavailable
from panoptes.keys import CAMERA_VALID, IMAGES, JOINTS
from panoptes.robot import get_robot
from panoptes.serve import protocol
from panoptes.serve.client import ClientConfig, PolicyServerError, RemotePolicy
from panoptes.serve.codec import encode_jpeg
from serve_fixtures import NECK, TOKEN, serve_process, tiny_checkpoint

SIDE = 16


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return tiny_checkpoint(tmp_path_factory.mktemp("serve") / "tiny.ckpt")


@pytest.fixture(scope="module")
def token_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("token") / "token"
    path.write_text(TOKEN + "\n")
    return path


@pytest.fixture(scope="module")
def server(checkpoint, token_file):
    with serve_process(checkpoint, token_file) as (proc, address, errors):
        yield proc, address, errors
    assert proc.returncode == 143  # SIGTERM: stopped as asked, and said what it served
    assert any("stopped by SIGTERM: served" in line for line in errors), errors


def observation(steps: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        IMAGES: rng.integers(0, 256, (1, steps, len(NECK), SIDE, SIDE, 3), dtype=np.uint8),
        CAMERA_VALID: np.ones((1, steps, len(NECK)), bool),
        JOINTS: np.zeros((1, steps, 9), np.float32),
    }


def client(address: str, token: str = TOKEN, **kw) -> RemotePolicy:
    return RemotePolicy(ClientConfig(address=address, token=token, **kw), get_robot("robopanoptes"))


def test_the_proto_file_is_the_declared_messages():
    proto = Path(protocol.__file__).with_name(protocol.PROTO_FILE).read_text()
    assert proto == protocol.render_proto(), "policy_server.proto is stale: write protocol.render_proto() into it"
    request = protocol.messages()["ChunkRequest"](request_id=7)
    request.observation.jpeg.append(b"\xff\xd8")
    assert protocol.messages()["ChunkRequest"].FromString(request.SerializeToString()) == request


def test_a_served_checkpoint_answers_chunks_with_timing_and_prefetch(server):
    _, address, _ = server
    with client(address) as policy:
        assert policy.camera_names == NECK and (policy.T_o, policy.T_p, policy.T_a) == (2, 16, 8)
        assert policy.variant == "tiny-served" and policy.blink_mode in ("mask", "black")
        obs = observation()
        policy.prefetch({k: v[:, -1:] for k, v in obs.items()})  # the runner's schedule: newest step ahead
        actions = policy.predict_action(obs)
        assert actions.shape == (1, 16, 9) and np.isfinite(actions).all()
        limits = get_robot("robopanoptes").joint_limits
        assert (actions >= limits[:, 0] - 0.05).all() and (actions <= limits[:, 1] + 0.05).all()
        s = policy.stats
        assert s.chunks == 1 and s.prefetches == 1
        assert 0 < s.inference_s[0] <= s.server_s[0] <= s.round_trip_s[0]
        # the newest step went with the prefetch: the chunk re-sent its JPEG bytes, not a new encoding
        assert policy.encode_stats.frames_encoded == 2 * len(NECK) and policy.encode_stats.frames_reused == len(NECK)
        assert s.request_bytes[0] > 2 * len(NECK) * 100  # the frames are in it


def test_requests_without_the_token_are_refused_and_the_server_keeps_serving(server):
    import grpc

    _, address, errors = server
    with pytest.raises(PolicyServerError, match=f"policy server {address} refused the token"):
        client(address, token="not-the-token")
    with grpc.insecure_channel(address) as channel:  # no token at all, straight through gRPC
        spec = channel.unary_unary(protocol.method_path("Spec"), request_serializer=lambda m: m.SerializeToString())
        with pytest.raises(grpc.RpcError) as e:
            spec(protocol.messages()["SpecRequest"](), timeout=10)
        assert e.value.code() is grpc.StatusCode.UNAUTHENTICATED
    with client(address) as policy:
        assert policy.predict_action(observation()).shape == (1, 16, 9)
    assert any("no token" in line for line in errors) and any("wrong token" in line for line in errors)


def _bad(kind: str):
    M = protocol.messages()
    request = M["ChunkRequest"](request_id=1)
    o = request.observation
    steps, names, h, w = 2, list(NECK), SIDE, SIDE
    frame = encode_jpeg(np.zeros((h, w, 3), np.uint8))
    frames = [frame] * (steps * len(NECK))
    joints = [0.0] * (steps * 9)
    if kind == "cameras":
        names = ["head_tip", *NECK[1:]]
    elif kind == "steps":
        steps = 3
    elif kind == "joints":
        joints = joints[:-1]
    elif kind == "nan":
        joints[3] = float("nan")
    elif kind == "size":
        frames[5] = encode_jpeg(np.zeros((h, w + 8, 3), np.uint8))
    elif kind == "grey":  # an 8-bit single-channel JPEG: the wrong dtype for the policy's RGB frames
        import cv2

        frames[0] = cv2.imencode(".jpg", np.zeros((h, w), np.uint8))[1].tobytes()
    elif kind == "png":
        import cv2

        frames[0] = cv2.imencode(".png", np.zeros((h, w, 3), np.uint8))[1].tobytes()
    o.steps, o.height, o.width = steps, h, w
    o.camera_names.extend(names)
    o.jpeg.extend(frames)
    o.camera_valid.extend([True] * (2 * len(NECK)))
    o.joints.extend(joints)
    return request


BAD = {
    "cameras": "the policy takes ['head_front'",
    "steps": "steps=3: this call takes 2 observation steps",
    "joints": "joints has 17 values, expected 18",
    "nan": "NaN",
    "size": "frame 5 (head_back) is 16x24",
    "grey": "8-bit 3-channel colour JPEG",
    "png": "not JPEG data",
}


def test_bad_requests_are_refused_in_one_line_and_the_server_keeps_serving(server):
    import grpc

    _, address, _ = server
    M = protocol.messages()
    with grpc.insecure_channel(address) as channel:
        chunk = channel.unary_unary(
            protocol.method_path("Chunk"), request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=M["ChunkReply"].FromString,
        )  # fmt: skip
        metadata = ((protocol.TOKEN_METADATA, TOKEN),)
        for kind, reason in BAD.items():
            with pytest.raises(grpc.RpcError) as e:
                chunk(_bad(kind), timeout=10, metadata=metadata)
            assert e.value.code() is grpc.StatusCode.INVALID_ARGUMENT, kind
            assert reason in e.value.details() and "\n" not in e.value.details(), (kind, e.value.details())
    with client(address) as policy:  # still serving, and the client names the server in a refusal
        assert policy.predict_action(observation(seed=1)).shape == (1, 16, 9)
        with pytest.raises(PolicyServerError, match=f"policy server {address} refused the observation: steps=1"):
            policy.predict_action(observation(steps=1))


def test_a_dead_or_silent_server_raises_within_the_deadline_naming_it():
    with socket.socket() as s:  # a port nothing listens on: refused at once
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.monotonic()
    with pytest.raises(PolicyUnavailable, match=f"policy server 127.0.0.1:{port} is not reachable"):
        client(f"127.0.0.1:{port}", connect_timeout_s=5.0)
    assert time.monotonic() - start < 5.0
    with socket.socket() as silent:  # accepts TCP connections and never speaks: only the deadline ends it
        silent.bind(("127.0.0.1", 0))
        silent.listen(4)
        address = f"127.0.0.1:{silent.getsockname()[1]}"
        start = time.monotonic()
        with pytest.raises(PolicyUnavailable, match=f"policy server {address} gave no spec answer within 0.5 s"):
            client(address, connect_timeout_s=0.5)
        assert time.monotonic() - start < 3.0


def test_sim_eval_through_the_server_runs_the_same_schedule_as_local(server, checkpoint, token_file, tmp_path):
    from panoptes.sim.evaluate import EvalConfig, evaluate

    _, address, _ = server
    common = dict(task="sweep-easy", episodes=1, width=SIDE, height=SIDE, task_overrides={"episode_seconds": 1.0},
                  sheets=False, videos=False, progress=False)  # fmt: skip
    local = evaluate(str(checkpoint), EvalConfig(**common, out_dir=str(tmp_path / "local")))
    remote = evaluate(None, EvalConfig(**common, out_dir=str(tmp_path / "remote"), policy_server=address,
                                       token_file=str(token_file)))  # fmt: skip
    assert remote["policy"] == f"policy-server {address}" and remote["variant"] == local["variant"] == "tiny-served"
    assert remote["blink_mode"] == local["blink_mode"] and 0.0 <= remote["score_mean"] <= 1.0
    a, b = local["episodes"][0]["stats"], remote["episodes"][0]["stats"]
    assert (a["chunks"], a["ticks"], a["prefetches"]) == (b["chunks"], b["ticks"], b["prefetches"]) == (2, 30, 1)
    assert b["mean_inference_s"] > 0


class Tap:
    """The simulated robot's joint sink, noting every target it is sent."""

    def __init__(self, env) -> None:
        self.env, self.sent = env, []

    def command_joints(self, target: np.ndarray) -> None:
        self.sent.append(np.asarray(target, dtype=float).copy())
        self.env.command_joints(target)


@pytest.mark.parametrize("asynchronous", [False, True], ids=["sync", "async"])
def test_a_server_killed_mid_episode_leaves_the_follower_held_where_it_is(checkpoint, token_file, asynchronous):
    from panoptes.runtime.observer import ObservationAssembler
    from panoptes.runtime.runner import ChunkRunner, RunnerConfig
    from panoptes.sim.env import SimConfig, SimRobot
    from panoptes.sim.tasks import get_task

    robot = get_robot("robopanoptes")
    env = SimRobot(get_task("sweep-easy"), SimConfig(width=SIDE, height=SIDE, cameras=tuple(NECK)), robot)
    with serve_process(checkpoint, token_file) as (proc, address, _), env:
        env.reset(0)
        policy = client(address)
        tap = Tap(env)
        assembler = ObservationAssembler(env, env, policy.camera_names, policy.T_o, env.clock)
        runner = ChunkRunner(policy, assembler, tap, env.clock, robot.joint_limits,
                             RunnerConfig(control_hz=env.config.control_hz, action_hz=env.config.obs_hz,
                                          asynchronous=asynchronous))  # fmt: skip

        def kill_after_first_chunk() -> bool:
            if runner.stats.chunks >= 1 and proc.poll() is None:
                proc.kill()
                proc.wait()
            return False

        with pytest.raises(PolicyUnavailable, match=f"policy server {address} is not reachable") as e:
            runner.run(5.0, stop=kill_after_first_chunk)
        assert runner.stats.held == str(e.value) and runner.stats.chunks == 1
        held = np.clip(env.read_joints().position, robot.joint_limits[:, 0], robot.joint_limits[:, 1])
        np.testing.assert_allclose(tap.sent[-1], held, atol=1e-9)  # the last target: where the follower was
        assert runner.stats.ticks < 5.0 * env.config.control_hz  # it stopped, not ran on


def test_the_commands_refuse_a_missing_token_and_a_missing_or_double_policy(capsys, monkeypatch, tmp_path):
    from panoptes.cli.main import main

    monkeypatch.delenv(protocol.TOKEN_ENV, raising=False)
    assert main(["serve", "--checkpoint", str(tmp_path / "any.ckpt")]) == 2
    assert f"no token: give --token-file FILE or set {protocol.TOKEN_ENV}" in capsys.readouterr().err
    assert main(["serve", "--checkpoint", "x.ckpt", "--token-file", str(tmp_path / "none")]) == 2
    assert f"token file {tmp_path / 'none'} does not exist" in capsys.readouterr().err
    for argv in ([], ["--checkpoint", "x.ckpt", "--policy-server", "127.0.0.1:1"]):
        assert main(["sim", "eval", *argv]) == 2
        assert "give --checkpoint CKPT or --policy-server HOST:PORT (one of them)" in capsys.readouterr().err
    assert main(["sim", "eval", "--policy-server", "nowhere", "--episodes", "1"]) == 2
    assert "policy server 'nowhere': give HOST:PORT" in capsys.readouterr().err


def test_only_loopback_addresses_count_as_local():
    from panoptes.serve.server import is_loopback

    assert all(is_loopback(h) for h in ("127.0.0.1", "127.0.0.2", "::1", "[::1]", "localhost"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "192.168.1.20", "gpu-machine"))
