"""The Gymnasium environments are sim eval's benchmark: the same scenes, faults, limits and scores.

Small renders (16x16, one or two cameras) and shortened episodes keep the default tests short; the
full-length expert episodes of every task are marked slow.
"""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import panoptes.gym
from panoptes.errors import UserError
from panoptes.gym import ExpertAgent
from panoptes.gym.spaces import AGENT_POS, CAMERA_POSE, CAMERA_VALID, PIXELS
from panoptes.keys import IMAGES, JOINTS
from panoptes.sim.evaluate import EvalConfig, evaluate

SMALL = {"width": 16, "height": 16, "cameras": ["head_tip"]}
SEEDS = (100_000, 100_001, 100_002)


def quiet_eval(spec, tmp_path, **kw) -> dict:
    cfg = EvalConfig(out_dir=str(tmp_path), sheets=False, videos=False, progress=False, **kw)
    return evaluate(spec, cfg)


def test_import_registers_the_environments_and_loads_no_simulator():
    code = (
        "import sys, gymnasium, panoptes.gym\n"
        "ids = sorted(i for i in gymnasium.registry if i.startswith('panoptes/'))\n"
        "print(ids, [m for m in ('torch', 'mujoco', 'pytorch_kinematics') if m in sys.modules])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == str(sorted(panoptes.gym.ENVIRONMENTS)) + " []"
    assert set(panoptes.gym.ENVIRONMENTS) == {
        "panoptes/Sweep-v0", "panoptes/SweepEasy-v0", "panoptes/Unbox-v0", "panoptes/Stow-v0",
    }  # fmt: skip


@pytest.mark.parametrize("env_id", sorted(panoptes.gym.ENVIRONMENTS))
def test_check_env_passes(env_id):
    env = gym.make(env_id, **SMALL, top_down=True, episode_seconds=0.5, render_mode="rgb_array")
    try:
        check_env(env.unwrapped)
        obs, info = env.reset(seed=SEEDS[0])
        assert list(obs[PIXELS]) == ["head_tip", "top_down"] and obs[CAMERA_POSE].shape == (2, 9)
        assert info["eval_seed"] == SEEDS[0] and info["score"] == 0.0
        picture = env.render()
        from panoptes.viz.mosaic import MosaicRenderer

        assert picture.shape == (*MosaicRenderer(env.unwrapped.robot).size[::-1], 3) and picture.dtype == np.uint8
    finally:
        env.close()


class OneActionPolicy:
    """A policy of one action per observation (T_p = T_a = 1): what a Gymnasium agent is to sim eval's
    runner. The action depends on what it sees, so different observations lead to different episodes."""

    T_o, T_p, T_a = 1, 1, 1

    def __init__(self, cameras) -> None:
        self.camera_names = list(cameras)
        self.seen = []

    def act(self, joints, valid, images) -> np.ndarray:
        k = len(self.seen)
        self.seen.append((joints.copy(), valid.astype(bool).copy(), [im.tobytes() for im in images]))
        a = joints.astype(np.float64) + 0.6 * np.sin(0.4 * k + np.arange(len(joints)))
        a[0] += 0.2 * valid.mean() + 0.5 * float(np.mean(images[0])) / 255.0
        return a

    def predict_action(self, obs):  # sim eval's side: torch tensors (1, T_o, ...)
        images = obs[IMAGES][0, -1].numpy()
        valid = obs[CAMERA_VALID][0, -1].numpy()
        joints = obs[JOINTS][0, -1].numpy()
        return self.act(joints, valid, list(images))[None, None]

    def act_on(self, obs) -> np.ndarray:  # the environment's side
        return self.act(obs[AGENT_POS], obs[CAMERA_VALID], [obs[PIXELS][c] for c in self.camera_names])


def test_a_policy_sees_and_scores_in_the_env_what_sim_eval_gives_it(tmp_path):
    cameras = ["head_tip", "head_front"]
    kw = {"task": "sweep-easy", "scenario": "camera-dropout", "width": 16, "height": 16}
    short = {"episode_seconds": 2.0}
    for seed in SEEDS[:2]:
        in_eval = OneActionPolicy(cameras)
        result = quiet_eval(in_eval, tmp_path / str(seed), episodes=1, seed=seed, task_overrides=short, **kw)
        in_env = OneActionPolicy(cameras)
        env = gym.make("panoptes/SweepEasy-v0", scenario=kw["scenario"], width=16, height=16, cameras=cameras,
                       episode_seconds=2.0)  # fmt: skip
        obs, info = env.reset(seed=seed)
        steps, total = 0, 0.0
        while True:
            obs, reward, terminated, truncated, info = env.step(in_env.act_on(obs))
            steps, total = steps + 1, total + reward
            if terminated or truncated:
                break
        env.close()
        assert truncated and not terminated and steps == 20  # 2 s at 10 Hz
        assert len(in_env.seen) == len(in_eval.seen) == 20
        for (q1, v1, im1), (q2, v2, im2) in zip(in_env.seen, in_eval.seen, strict=True):
            assert np.array_equal(q1, q2) and np.array_equal(v1, v2) and im1 == im2
        ep = result["episodes"][0]
        assert info["score"] == ep["score"] and total == pytest.approx(ep["score"])
        assert info["faults"]["dropped"] == ep["stats"]["dropped"] > 0  # the scenario's faults, the same ones
        assert info["velocity_limited"] > 0  # the runner's speed limit is in the path


def expert_scores_through_env(env_id: str, seeds, **options) -> list[float]:
    env = gym.make(env_id, **SMALL, **options)
    expert = ExpertAgent(env)
    scores = []
    try:
        for seed in seeds:
            obs, info = expert.reset(seed)
            start, total = info["score"], 0.0
            while True:
                obs, reward, terminated, truncated, info = expert.step()
                total += reward
                if terminated or truncated:
                    break
            assert obs in env.observation_space
            assert total == pytest.approx(info["score"] - start) and info["eval_seed"] == seed
            scores.append(info["score"])
    finally:
        env.close()
    return scores


@pytest.mark.parametrize(("env_id", "seconds"), [("panoptes/SweepEasy-v0", 7.0), ("panoptes/Unbox-v0", 4.0)])
def test_the_expert_scores_in_the_env_what_sim_eval_gives_it(env_id, seconds, tmp_path):
    task = panoptes.gym.ENVIRONMENTS[env_id]
    result = quiet_eval("expert", tmp_path, task=task, episodes=3, seed=SEEDS[0],
                        task_overrides={"episode_seconds": seconds})  # fmt: skip
    expected = [ep["score"] for ep in result["episodes"]]
    assert len(set(expected)) > 1  # the shortened episodes still tell the seeds apart
    assert expert_scores_through_env(env_id, SEEDS, episode_seconds=seconds) == expected


@pytest.mark.slow
@pytest.mark.parametrize("env_id", sorted(panoptes.gym.ENVIRONMENTS))
def test_the_expert_scores_full_episodes_as_in_sim_eval(env_id, tmp_path):
    task = panoptes.gym.ENVIRONMENTS[env_id]
    result = quiet_eval("expert", tmp_path, task=task, episodes=3, seed=SEEDS[0])
    assert expert_scores_through_env(env_id, SEEDS) == [ep["score"] for ep in result["episodes"]]


def test_the_scenario_reaches_the_scene_and_reset_without_a_seed_is_reproducible():
    env = gym.make("panoptes/Sweep-v0", **SMALL, scenario="unseen-colours", episode_seconds=0.3)
    try:
        assert env.unwrapped.sim.task.options.palette == "unseen"
        env.reset(seed=5)
        _, first = env.reset()
        env.reset(seed=5)
        _, again = env.reset()
        assert first["eval_seed"] == again["eval_seed"] >= 100_000  # drawn apart from collection's seeds
    finally:
        env.close()


def test_two_environments_run_vectorised():
    # "module:id" imports panoptes.gym in each spawned worker, which registers the ids there
    envs = gym.vector.AsyncVectorEnv(
        [lambda: gym.make("panoptes.gym:panoptes/SweepEasy-v0", **SMALL, episode_seconds=0.3)] * 2, context="spawn"
    )
    try:
        obs, info = envs.reset(seed=SEEDS[0])
        assert list(info["eval_seed"]) == [SEEDS[0], SEEDS[0] + 1]
        assert obs[PIXELS]["head_tip"].shape == (2, 16, 16, 3) and obs[AGENT_POS].shape == (2, 9)
        envs.action_space.seed(0)
        ended = np.zeros(2, bool)
        for _ in range(3):  # 0.3 s: the third step ends both episodes
            obs, reward, terminated, truncated, info = envs.step(envs.action_space.sample())
            ended |= terminated | truncated
        assert ended.all() and reward.shape == (2,)
    finally:
        envs.close()


def test_bad_choices_are_user_errors_that_name_the_value():
    cases = [
        ({"cameras": ["head_tip", "nose"]}, "nose"),
        ({"width": 4}, "width .* got 4$"),
        ({"scenario": "fog"}, "fog"),
        ({"task_options": {"n_blox": 3}}, "n_blox"),
        ({"blink_mode": "grey"}, "grey"),
        ({"episode_seconds": -1.0}, "got -1.0$"),
    ]
    for options, named in cases:
        with pytest.raises(UserError, match=named):
            gym.make("panoptes/Sweep-v0", **{**SMALL, **options})
    env = gym.make("panoptes/Sweep-v0", **SMALL, episode_seconds=0.3)
    try:
        env.reset(seed=1)
        with pytest.raises(UserError, match="9 finite joint targets"):
            env.step(np.zeros(3))
        with pytest.raises(UserError, match="9 finite joint targets"):
            env.step(np.full(9, np.nan))
    finally:
        env.close()
