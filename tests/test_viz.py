"""The camera mosaic, its H.264 videos (decoded back), the eval videos in MLflow and ``panoptes data view``."""

import json
from pathlib import Path

import numpy as np
import pytest

from panoptes.data.synthetic import write_synthetic_dataset
from panoptes.errors import DataError
from panoptes.robot.description import Camera, Joint, RobotDescription
from panoptes.robot.registry import get_robot
from panoptes.viz.layout import body_groups, mosaic_layout
from panoptes.viz.mosaic import MASKED, MosaicFrame, MosaicRenderer
from panoptes.viz.video import VideoWriter, read_video


def _overlap(a, b) -> bool:
    return a.x < b.x + b.size and b.x < a.x + a.size and a.y < b.y + b.size and b.y < a.y + a.size


@pytest.mark.parametrize("tile", [48, 64])
def test_layout_places_every_camera_once_head_ring_then_links_head_to_base(tile):
    robot = get_robot("robopanoptes")
    L = mosaic_layout(robot, tile=tile)
    names = [t.camera for t in L.tiles]
    assert sorted(names) == sorted(robot.camera_names)  # every camera, once; nothing hard-coded
    for i, a in enumerate(L.tiles):
        assert 0 <= a.x and a.x + a.size <= L.width and 0 <= a.y and a.y + a.size <= L.height
        assert not any(_overlap(a, b) for b in L.tiles[i + 1 :]), a
    assert L.width % 2 == 0 and L.height % 2 == 0
    # head ring: the tip camera (looking along the chain) in the centre, front (+x) right of it,
    # back (-x) left, right (+y) above, left (-y) below, as the top-down camera sees the robot
    tip, front, back = L.tile("head_tip"), L.tile("head_front"), L.tile("head_back")
    right, left = L.tile("head_right"), L.tile("head_left")
    assert front.x > tip.x > back.x and front.y == tip.y == back.y
    assert right.y < tip.y < left.y and right.x == tip.x == left.x
    # then one column per link, from the head down to the base, right of the ring
    links = [link for link, _ in body_groups(robot)][1:]
    assert links == sorted(links, reverse=True) and len(links) == robot.n_joints - 1
    xs = [L.tile(cams[0].name).x for _, cams in body_groups(robot)[1:]]
    assert xs == sorted(xs) and min(xs) > front.x
    for _, cams in body_groups(robot)[1:]:
        assert len({L.tile(c.name).x for c in cams}) == 1  # a link's cameras share its column
    assert L.tile("top_down").x < back.x  # the external view on the left


def test_layout_follows_another_robot_description():
    joints = tuple(Joint(name=f"j{i}", anchor=(0, 0, 0.05 * i), axis=(1, 0, 0)) for i in range(3))
    eye = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    cams = (Camera(name="tip", link=3, position=(0, 0, 0.2), rotation=((-1, 0, 0), (0, 1, 0), (0, 0, -1))),
            Camera(name="l2", link=2, position=(0, 0, 0.1), rotation=eye),
            Camera(name="l1a", link=1, position=(0, 0, 0.05), rotation=eye),
            Camera(name="l1b", link=1, position=(0, 0, 0.05), rotation=eye))  # fmt: skip
    robot = RobotDescription(name="small", joints=joints, cameras=cams)
    L = mosaic_layout(robot, tile=32)
    assert [t.camera for t in L.tiles][:1] == ["tip"] and len(L.tiles) == 4
    assert L.tile("l2").x < L.tile("l1a").x == L.tile("l1b").x
    img = MosaicRenderer(robot, tile=32).render(
        MosaicFrame(
            time=0.0,
            cameras=["l2"],
            images=np.zeros((1, 16, 16, 3), np.uint8),
            masked=np.zeros(1, bool),
            joints=np.zeros(3),
        )  # fmt: skip
    )
    assert img.shape == (L.height, L.width, 3)


def test_mosaic_draws_images_masks_and_joint_strip():
    robot = get_robot("robopanoptes")
    r = MosaicRenderer(robot, tile=48)
    cams = [c.name for c in robot.body_cameras]
    images = np.full((len(cams), 96, 96, 3), 200, np.uint8)
    masked = np.array([c == "link4_side0" for c in cams])
    J = robot.n_joints
    for i in range(60):  # 12 s: the strip shows the last 10
        img = r.render(MosaicFrame(time=0.2 * i, cameras=cams, images=images, masked=masked,
                                   joints=np.full(J, 0.01 * i), target=np.full(J, -0.5), score=0.25))  # fmt: skip
    seen = r.layout.tile("link8_side0")
    hidden = r.layout.tile("link4_side0")
    centre = (seen.y + seen.size // 2 + 5, seen.x + seen.size // 2 + 5)
    assert (img[centre] == 200).all()  # the image, untouched
    assert tuple(img[hidden.y + 1, hidden.x + hidden.size // 2]) == MASKED  # the red frame
    assert img[hidden.y + 30, hidden.x + 5].max() < 100  # darkened
    x, y, w, h = r.layout.strip
    strip = img[y : y + h, x : x + w].reshape(-1, 3).astype(int)
    for colour in ((255, 170, 40), (80, 200, 255)):  # target and measured lines, in every joint's plot
        assert (np.abs(strip - colour).max(axis=1) < 30).sum() >= robot.n_joints * 3


def test_video_frames_decode_back_with_size_count_and_content(tmp_path):
    colours = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 255), (0, 0, 0), (128, 128, 128), (255, 255, 0)]
    path = tmp_path / "v.mp4"
    with VideoWriter(path, fps=10) as v:
        for c in colours:
            v.write(np.full((48, 64, 3), c, np.uint8))
    frames, info = read_video(path)
    assert info["codec"] == "h264" and (info["width"], info["height"]) == (64, 48) and info["fps"] == 10
    assert len(frames) == len(colours)
    for f, c in zip(frames, colours):
        assert f.shape == (48, 64, 3) and np.abs(f.astype(int) - c).max() < 12
    with pytest.raises(ValueError, match="even"):
        VideoWriter(tmp_path / "odd.mp4", 10).write(np.zeros((47, 64, 3), np.uint8))


def test_sim_eval_writes_one_video_per_episode_and_logs_it(tmp_path):
    from panoptes.runtime.runner import HoldPolicy
    from panoptes.sim.evaluate import EvalConfig, evaluate

    cfg = EvalConfig(task="sweep-easy", scenario="camera-dropout", episodes=2, width=32, height=32,
                     task_overrides={"episode_seconds": 1.0}, out_dir=str(tmp_path), sheets=True, sheet_size=48,
                     mlflow_uri=f"sqlite:///{tmp_path}/mlflow.db", variant="tiny")  # fmt: skip
    result = evaluate(HoldPolicy(camera_names=["head_tip", "link1_side0"]), cfg)
    layout = mosaic_layout(get_robot("robopanoptes"))
    for ep in result["episodes"]:
        assert Path(ep["sheet"]).exists()  # the still view stays
        frames, info = read_video(ep["video"])
        assert len(frames) == 10  # 1 s of observations at 10 Hz
        assert (info["width"], info["height"]) == (layout.width, layout.height) and info["codec"] == "h264"
        assert ep["video_s"] > 0
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=cfg.mlflow_uri)
    run = client.search_runs([client.get_experiment_by_name(cfg.experiment).experiment_id])[0]
    logged = [a.path for a in client.list_artifacts(run.info.run_id)]
    assert "episode000_seed100000.mp4" in logged and "episode001_seed100001.mp4" in logged


def test_data_view_writes_the_demo_video(tmp_path, capsys):
    from panoptes.cli.main import build_parser

    robot = get_robot("robopanoptes")
    root = tmp_path / "demos"
    write_synthetic_dataset(root, robot, 2, [6, 9], 32, seed=1, dropout=0.2)
    parser = build_parser()  # `panoptes data view` as the command line has it
    out = tmp_path / "ep.mp4"
    args = parser.parse_args(["data", "view", str(root), "--episode", "1", "--out", str(out)])
    assert args.func(args) == 0
    frames, info = read_video(out)
    assert len(frames) == 9 and info["codec"] == "h264"
    assert "9 frames" in capsys.readouterr().out
    # the masked cameras of some step are drawn masked: the red frame is in the video
    red = [np.all(np.abs(f.astype(int) - MASKED) < 60, axis=-1).sum() for f in frames]
    assert max(red) > 100
    bad = parser.parse_args(["data", "view", str(root), "--episode", "5", "--out", str(out)])
    with pytest.raises(DataError, match="holds 2 episode"):
        bad.func(bad)
    manifest = json.loads((root / "manifest.json").read_text())
    from panoptes.viz.episode import demo_video

    by_id = demo_video(root, manifest["episodes"][0]["id"], tmp_path / "by_id.mp4", robot)  # a recorder's handle
    assert by_id.frames == 6
