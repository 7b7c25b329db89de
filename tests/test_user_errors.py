"""Bad input through the real command line: for each row, ``error: ...`` in one or two lines at the end
of stderr, exit 2, no traceback, and the file or value at fault named.

Full and read-only disks are real: a tiny tmpfs (``mount -t tmpfs -o size=...``) and a tmpfs mounted
read-only, which need root (chmod does not stop root); a small /dev/shm is a tmpfs mounted over it in a
private mount namespace (``unshare -m``). Those rows are skipped where mounting is not allowed.
"""

from __future__ import annotations

import os
import pickle
import sqlite3
import subprocess
import sys
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from panoptes.data.synthetic import write_synthetic_dataset
from panoptes.robot import get_robot

EXPERIMENT = str(Path(__file__).resolve().parents[1] / "experiments" / "sweep" / "whole_body.yaml")
CAMERAS = ["head_tip", "head_front", "head_back", "head_left", "head_right"]
TINY = ["encoder.name=tiny-cnn", "encoder.weights=random", "observation.variant=neck", "policy.n_layers=1",
        "policy.d_model=32", "policy.n_heads=2", "policy.d_ff=64", "policy.image_dim=16",
        "diffusion.inference_steps=2", "data.batch_size=2", "data.num_workers=0", "train.max_epochs=1",
        "train.max_steps=2", "train.progress_bar=false", "train.limit_val_batches=1", "optim.warmup_steps=1"]  # fmt: skip
FAST_SIM = ["--task", "sweep-easy", "--size", "16", "--set", "episode_seconds=0.3", "--no-progress"]


def cli(*argv: str, cwd: Path, wrap: list[str] | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [*(wrap or []), sys.executable, "-m", "panoptes.cli.main", *argv]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def can_mount(tmp: Path) -> bool:
    probe = tmp / "probe"
    probe.mkdir(exist_ok=True)
    ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(probe)], capture_output=True)
    if ok.returncode == 0:
        subprocess.run(["umount", str(probe)], check=True)
    return ok.returncode == 0


@pytest.fixture(scope="module")
def place(tmp_path_factory):
    """Inputs shared by the rows: a small dataset, a damaged copy, a trained run."""
    root = tmp_path_factory.mktemp("user_errors")
    data = root / "data"
    write_synthetic_dataset(data, get_robot("robopanoptes"), n_episodes=4, steps=12, image_size=32,
                            cameras=CAMERAS, seed=0, val_every=2)  # fmt: skip
    mounts: list[Path] = []
    yield {"root": root, "data": data, "mounts": mounts}
    for m in reversed(mounts):
        subprocess.run(["umount", "-l", str(m)], capture_output=True)


def train_args(place, *extra: str) -> list[str]:
    root = place["root"]
    return ["train", "--experiment", EXPERIMENT, *TINY, f"data.path={place['data']}",
            f"output_dir={root / 'runs'}", f"tracking.uri=sqlite:///{root}/mlflow.db", *extra]  # fmt: skip


def mount_tmpfs(place, name: str, options: str) -> Path:
    if not can_mount(place["root"]):
        pytest.skip("mounting a tmpfs needs root (CAP_SYS_ADMIN)")
    where = place["root"] / name
    where.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], check=True)
    place["mounts"].append(where)
    return where


def trained_run(place) -> Path:
    """A copy of one trained run, fresh for each caller (a refused resume may still touch its folder)."""
    import shutil

    if "run" not in place:
        out = place["root"] / "trained"  # a folder of its own: the other rows leave runs without checkpoints
        r = cli(*train_args(place, f"output_dir={out}"), cwd=place["root"])
        assert r.returncode == 0, r.stderr
        (place["run"],) = (out / "whole_body").iterdir()
    place["copies"] = place.get("copies", 0) + 1
    copy = place["root"] / "run-copies" / f"{place['run'].name}-{place['copies']}"
    shutil.copytree(place["run"], copy)
    return copy


# ---- the rows: each returns (argv, the strings the error must name), preparing what it needs ----------


def corrupt_jpeg(place):
    bad = place["root"] / "bad-jpeg"
    if not bad.exists():
        import shutil

        shutil.copytree(place["data"], bad)
        blob = bytearray((bad / "ep000000.tar").read_bytes())
        at = blob.find(b"\xff\xd8\xff", 2048)
        blob[at : at + 300] = b"\x00" * 300
        (bad / "ep000000.tar").write_bytes(bytes(blob))
    return bad


class Malicious:
    """Unpickling it would call ``fn(*args)`` (which creates a file): it must be refused, and not run."""

    def __init__(self, fn, *args) -> None:
        self.fn, self.args = fn, args

    def __reduce__(self):
        return (self.fn, self.args)


def payloads(marker: Path) -> dict[str, Malicious]:
    return {
        "os.system": Malicious(os.system, f"touch {marker}"),
        "eval": Malicious(eval, f"__import__('os').system('touch {marker}')"),
        "exec": Malicious(exec, f"import pathlib; pathlib.Path({str(marker)!r}).touch()"),
        "subprocess": Malicious(subprocess.call, ["touch", str(marker)]),
    }


def row_describe_folder(p):
    return ["describe", "--experiment", str(p["root"])], [str(p["root"]), "folder"]


def row_bad_lr(p):
    return ["describe", "--experiment", EXPERIMENT, "optim.lr=-1"], ["optim.lr", "-1"]


def row_collect_unknown_option(p):
    return ["sim", "collect", "--out", str(p["root"] / "c1"), *FAST_SIM, "--set", "bogus=1"], ["bogus", "sweep-easy"]


def row_collect_out_is_a_file(p):
    f = p["root"] / "a-file"
    f.write_text("x")
    return ["sim", "collect", "--out", str(f), *FAST_SIM], [str(f)]


def row_collect_negative_episodes(p):
    return ["sim", "collect", "--out", str(p["root"] / "c2"), *FAST_SIM, "--episodes", "-1"], ["--episodes", "-1"]


def row_validate_no_manifest(p):
    d = p["root"] / "no-manifest"
    d.mkdir()
    return ["data", "validate", str(d)], [str(d), "manifest.json"]


def row_validate_random_tars(p):
    d = p["root"] / "random-tars"
    d.mkdir()
    (d / "ep000000.tar").write_bytes(os.urandom(4096))
    return ["data", "validate", str(d)], [str(d)]


def row_zarr_not_a_zip(p):
    f = p["root"] / "noise.zarr.zip"
    f.write_bytes(os.urandom(3000))
    return ["data", "import", "robopanoptes-zarr", str(f), "--out", str(p["root"] / "z1")], [str(f), "zip"]


def row_zarr_truncated(p):
    f = p["root"] / "cut.zarr.zip"
    with zipfile.ZipFile(f, "w") as z:
        z.writestr(".zgroup", '{"zarr_format": 2}')
        z.writestr("data/joint_pos/0.0", os.urandom(20000))
    f.write_bytes(f.read_bytes()[:9000])
    return ["data", "import", "robopanoptes-zarr", str(f), "--out", str(p["root"] / "z2")], [str(f)]


def row_zarr_corrupt_chunk(p):
    from release_fixtures import make_release_episodes, write_release_zarr

    good = write_release_zarr(
        p["root"] / "good.zarr.zip", make_release_episodes(get_robot("robopanoptes"), [14, 10, 8])
    )
    bad = p["root"] / "garbled.zarr.zip"
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(bad, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            if info.filename == "data/camera7_rgb/20.0.0.0":  # episode 1 (rows 14..23), its step 6
                data = b"\x00garbage" + data[8:]
            zout.writestr(info, data)
    argv = ["data", "import", "robopanoptes-zarr", str(bad), "--out", str(p["root"] / "z3"), "--obs-hz", "30"]
    return argv, [str(bad), "episode 1 step 6", "camera7_rgb"]


def row_checkpoint_import_not_a_checkpoint(p):
    f = p["root"] / "noise.ckpt"
    f.write_bytes(os.urandom(3000))
    return ["checkpoint", "import", "robopanoptes", str(f), "--out", str(p["root"] / "o.ckpt")], [str(f)]


def malicious_row(kind: str):
    def row(p):
        f, marker = p["root"] / f"evil-{kind}.ckpt", p["root"] / "pwned"
        torch.save({"state_dicts": payloads(marker)[kind]}, f, pickle_module=pickle)
        return ["checkpoint", "import", "robopanoptes", str(f), "--out", str(p["root"] / "o2.ckpt")], [str(f)]

    return row


def row_lerobot_import_missing(p):
    return ["data", "import", "lerobot", "/nonexistent", "--out", str(p["root"] / "l1")], ["/nonexistent"]


def row_lerobot_export_existing(p):
    out = p["root"] / "exists"
    out.mkdir(exist_ok=True)
    return ["data", "export", "lerobot", str(p["data"]), "--out", str(out)], [str(out), "--out"]


def row_encoder_weights_random_bytes(p):
    f = p["root"] / "noise.pt"
    f.write_bytes(os.urandom(3000))
    return train_args(p, f"encoder.weights={f}"), [str(f), "weights file"]


def row_corrupt_jpeg_in_a_worker(p):
    bad = corrupt_jpeg(p)
    return train_args(p, f"data.path={bad}", "data.num_workers=1"), [str(bad / "ep000000.tar"), "head_front"]


def row_read_only_output_dir(p):
    ro = mount_tmpfs(p, "ro", "size=64k,ro")
    return train_args(p, f"output_dir={ro / 'runs'}"), [str(ro / "runs"), "read-only"]


def row_full_disk_checkpoint(p):
    full = mount_tmpfs(p, "full", "size=200k")
    return train_args(p, f"output_dir={full / 'runs'}"), [str(full / "runs"), "no space left"]


def row_full_disk_collect(p):
    full = mount_tmpfs(p, "full-sim", "size=120k")
    argv = ["sim", "collect", "--out", str(full / "d"), "--task", "sweep-easy", "--size", "64", "--set",
            "episode_seconds=2", "--no-progress", "--episodes", "3"]  # fmt: skip
    return argv, [str(full / "d"), "no space left"]


def row_resume_with_another_width(p):
    run = trained_run(p)
    return ["train", "--resume", str(run), "policy.d_model=64", "policy.image_dim=16"], ["layer policy.", "32]", "64]"]


def row_eval_checkpoint_of_other_shapes(p):
    ckpt = next((trained_run(p) / "checkpoints").glob("last.ckpt"))
    other = p["root"] / "other-shapes.ckpt"
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    state["panoptes"]["config"]["policy"]["d_ff"] = 48
    torch.save(state, other)
    argv = ["sim", "eval", "--checkpoint", str(other), "--episodes", "1", "--no-sheets", "--mlflow-uri", "",
            "--out", str(p["root"] / "eval")]  # fmt: skip
    return argv, [str(other), "layer ", "[64", "[48"]


def row_small_dev_shm(p):
    if not can_mount(p["root"]):
        pytest.skip("mounting a tmpfs needs root (CAP_SYS_ADMIN)")
    return train_args(p, "data.num_workers=1"), ["shared memory", "data.num_workers=0"]


@pytest.mark.slow  # sqlite's busy timeout times the retries: about a minute
def row_mlflow_store_locked(p):
    db = p["root"] / "locked.db"
    sqlite3.connect(db).execute("create table t (x)").connection.commit()
    return train_args(p, f"tracking.uri=sqlite:///{db}"), [str(db), "locked"]


@dataclass(frozen=True)
class Row:
    make: Callable
    wrap: Callable | None = None  # prefix of the command (a private mount namespace)


def _small_shm_wrap(_):
    return ["unshare", "-m", "sh", "-c", 'mount -t tmpfs -o size=64k tmpfs /dev/shm && exec "$@"', "sh"]


ROWS = {
    "describe a folder": Row(row_describe_folder),
    "optim.lr=-1": Row(row_bad_lr),
    "collect --set bogus=1": Row(row_collect_unknown_option),
    "collect --out a file": Row(row_collect_out_is_a_file),
    "collect --episodes -1": Row(row_collect_negative_episodes),
    "validate without manifest": Row(row_validate_no_manifest),
    "validate random tars": Row(row_validate_random_tars),
    "zarr import of a non-zip": Row(row_zarr_not_a_zip),
    "zarr import of a truncated zip": Row(row_zarr_truncated),
    "zarr import of a corrupt chunk": Row(row_zarr_corrupt_chunk),
    "checkpoint import of noise": Row(row_checkpoint_import_not_a_checkpoint),
    **{f"checkpoint import of a malicious pickle ({k})": Row(malicious_row(k)) for k in payloads(Path("x"))},
    "lerobot import of a missing root": Row(row_lerobot_import_missing),
    "lerobot export onto a folder": Row(row_lerobot_export_existing),
    "encoder.weights=random bytes": Row(row_encoder_weights_random_bytes),
    "corrupt JPEG in a loader worker": Row(row_corrupt_jpeg_in_a_worker),
    "read-only output_dir": Row(row_read_only_output_dir),
    "disk full at a checkpoint": Row(row_full_disk_checkpoint),
    "disk full in sim collect": Row(row_full_disk_collect),
    "resume with another d_model": Row(row_resume_with_another_width),
    "sim eval of other shapes": Row(row_eval_checkpoint_of_other_shapes),
    "small /dev/shm with loader workers": Row(row_small_dev_shm, wrap=_small_shm_wrap),
    "MLflow store locked": Row(row_mlflow_store_locked),
}


@pytest.mark.parametrize("name", [pytest.param(n, marks=getattr(r.make, "pytestmark", [])) for n, r in ROWS.items()])
def test_bad_input_is_one_or_two_lines_and_exit_2(place, name):
    row = ROWS[name]
    argv, needles = row.make(place)
    locker = None
    if name == "MLflow store locked":
        locker = sqlite3.connect(place["root"] / "locked.db", isolation_level=None)
        locker.execute("BEGIN EXCLUSIVE")
    try:
        r = cli(*argv, cwd=place["root"], wrap=row.wrap(place) if row.wrap else None)
    finally:
        if locker is not None:
            locker.close()
    err = r.stderr
    lines = err.strip().splitlines()
    at = next((i for i, line in enumerate(lines) if line.startswith("error: ")), None)
    assert r.returncode == 2, err[-3000:]
    assert at is not None and len(lines) - at <= 2, err[-3000:]  # the error and its hint end stderr
    assert "Traceback" not in err and "weights_only" not in err, err[-3000:]
    for needle in needles:
        assert needle in "\n".join(lines[at:]), (needle, lines[at:])
    if name.startswith("checkpoint import of a malicious pickle"):
        assert not (place["root"] / "pwned").exists()  # refused without running it
    if name.startswith("disk full"):
        assert not [p for p in (place["root"]).rglob("*.tmp")], "a temporary file was left behind"


def test_stdout_closed_by_its_reader_ends_quietly(place):
    """``panoptes data info DIR | head -1``: the reader went away; no traceback, no "bug"."""
    read, write = os.pipe()
    os.close(read)
    env = {**os.environ}
    r = subprocess.run([sys.executable, "-m", "panoptes.cli.main", "data", "info", str(place["data"])], stdout=write,
                       stderr=subprocess.PIPE, text=True, env=env, timeout=120)  # fmt: skip
    os.close(write)
    assert r.returncode == 141 and r.stderr == "", r.stderr


def test_a_truncated_resume_point_falls_back_to_the_intact_last_checkpoint(place):
    run = trained_run(place)
    resume_ckpt = run / "checkpoints" / "resume.ckpt"
    whole = (run / "checkpoints" / "last.ckpt").read_bytes()
    resume_ckpt.write_bytes(whole[: len(whole) // 2])  # a resume point cut short, and the newest file
    r = cli("train", "--resume", str(run), cwd=place["root"])
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"{resume_ckpt} is truncated or damaged" in r.stderr, r.stderr[-3000:]
    assert "resuming from the intact last.ckpt instead" in r.stderr


def test_a_refused_resume_keeps_the_runs_own_settings(place):
    """``--resume RUN policy.d_model=64`` is refused at the checkpoint; the run's config.yaml is as it
    was, so the same run resumes afterwards without the override."""
    run = trained_run(place)
    before = (run / "config.yaml").read_text()
    refused = cli("train", "--resume", str(run), "policy.d_model=64", "policy.image_dim=16", cwd=place["root"])
    assert refused.returncode == 2, refused.stderr[-3000:]
    assert (run / "config.yaml").read_text() == before
    again = cli("train", "--resume", str(run), cwd=place["root"])
    assert again.returncode == 0, again.stderr[-3000:]
