"""The scene the sweep matrix runs on (docs/ablations.md) holds the paper's reason for the top-down
baseline to lose: blocks under the shelf board that the static camera above the workspace cannot see.
Checked by casting a ray (MuJoCo's mj_ray) from the camera to every block centre at reset."""

from pathlib import Path

import numpy as np

from panoptes.lab.ablations import parse_args, plan
from panoptes.sim.backend import import_mujoco
from panoptes.sim.env import SimConfig, SimRobot
from panoptes.sim.tasks import get_task


def blocks_seen(env: SimRobot, camera: str) -> dict[str, bool]:
    """Block body name -> whether the first thing on the line from the camera to its centre is that block."""
    mj = import_mujoco()
    m, d = env.model, env.data
    cam = mj.mj_name2id(m, mj.mjtObj.mjOBJ_CAMERA, camera)
    origin = d.cam_xpos[cam].copy()
    seen = {}
    for body in range(m.nbody):
        name = mj.mj_id2name(m, mj.mjtObj.mjOBJ_BODY, body) or ""
        if name.startswith("block"):
            direction = (d.xpos[body] - origin) / np.linalg.norm(d.xpos[body] - origin)
            hit = np.array([-1], np.int32)
            mj.mj_ray(m, d, origin, direction, None, 1, -1, hit)
            seen[name] = bool(hit[0] >= 0 and m.geom_bodyid[hit[0]] == body)
    return seen


def test_the_matrix_scene_hides_the_blocks_under_the_shelf_from_the_top_down_camera():
    assert {c.sim_task for c in plan(parse_args([]), "sweep", Path("d"))} == {"sweep"}
    under = get_task("sweep").options.n_under_shelf
    for task, hidden in (("sweep", under), ("sweep-easy", 0)):
        env = SimRobot(get_task(task), SimConfig(cameras=()))
        for seed in (100_000, 100_001, 100_002):  # the matrix's first evaluation seeds
            env.reset(seed)
            seen = blocks_seen(env, "top_down")
            assert sum(not v for v in seen.values()) == hidden, (task, seed, seen)
            if hidden:  # the hidden ones are exactly the blocks placed under the board
                assert not any(seen[f"block{i}"] for i in range(under))
