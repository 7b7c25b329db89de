"""A run that dies can be continued: SIGKILL mid-epoch, resume, same steps, same EMA, same MLflow run;
SIGTERM/SIGINT save, say so and exit 143/130; two trainings on a new sqlite store at once."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from panoptes.config import load_experiment
from panoptes.data.synthetic import write_synthetic_dataset
from panoptes.robot import get_robot

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
CAMERAS = ["head_tip", "head_front", "head_back", "head_left", "head_right"]
TINY = [
    "encoder.name=tiny-cnn",
    "encoder.weights=random",
    "observation.variant=neck",
    "policy.n_layers=1",
    "policy.d_model=32",
    "policy.n_heads=2",
    "policy.d_ff=64",
    "policy.image_dim=16",
    "diffusion.inference_steps=2",
    "data.batch_size=2",
    "data.num_workers=0",
    "train.max_epochs=100",
    "train.max_steps=9",
    "train.progress_bar=false",
    "train.log_every_n_steps=1",
    "train.limit_val_batches=1",
    "train.checkpoint_every_n_steps=3",
    "optim.warmup_steps=1",
]
# A training script run as its own process; STOP_AT/STOP_SIGNAL make it signal itself after that step.
SCRIPT = textwrap.dedent(
    """
    import os, signal, sys
    import torch
    torch.set_num_threads(2)
    from lightning.pytorch.callbacks import Callback
    from panoptes.guard import run_guarded
    from panoptes.config import load_experiment
    from panoptes.training.fit import train

    class SignalSelf(Callback):
        def on_train_batch_end(self, trainer, *a):
            if trainer.global_step == int(os.environ["STOP_AT"]):
                os.kill(os.getpid(), getattr(signal, os.environ["STOP_SIGNAL"]))

    cfg = load_experiment(sys.argv[1], sys.argv[2:])
    sys.exit(run_guarded(lambda: train(cfg, callbacks=[SignalSelf()]) and 0))
    """
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    write_synthetic_dataset(
        root, get_robot("robopanoptes"), n_episodes=4, steps=12, image_size=32, cameras=CAMERAS, seed=0, val_every=2
    )
    return root


def overrides(tmp_path, dataset, *extra):
    return [*TINY, f"data.path={dataset}", f"output_dir={tmp_path / 'runs'}",
            f"tracking.uri=sqlite:///{tmp_path}/mlflow.db", *extra]  # fmt: skip


def run_script(tmp_path, args, stop_at, sig):
    script = tmp_path / "train_script.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "STOP_AT": str(stop_at), "STOP_SIGNAL": sig}
    return subprocess.run([sys.executable, str(script), str(EXPERIMENTS / "sweep" / "whole_body.yaml"), *args],
                          env=env, capture_output=True, text=True, timeout=240)  # fmt: skip


def ema_state(path):
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def test_sigkill_mid_epoch_then_resume_matches_an_uninterrupted_run(tmp_path, dataset):
    from mlflow.tracking import MlflowClient

    from panoptes.training import tracking
    from panoptes.training.fit import train

    # 4 batches per epoch; resume points every 3 steps and at epoch ends. The kill at step 4 comes
    # before that step's save, so the run resumes from step 3, mid-epoch 0, and 9 steps cross two epochs.
    (tmp_path / "a").mkdir()
    proc = run_script(tmp_path / "a", overrides(tmp_path / "a", dataset), stop_at=4, sig="SIGKILL")
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    (run_dir,) = (tmp_path / "a" / "runs" / "whole_body").iterdir()
    record = json.loads((run_dir / "run.json").read_text())
    ckpt = torch.load(run_dir / "checkpoints" / "resume.ckpt", map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == 3 and ckpt["epoch"] == 0  # saved at step 3, mid-epoch
    assert ckpt["loops"]["fit_loop"]["state_dict"]["combined_loader"] == [{"epoch": 0, "batches_done": 3}]

    uri = f"sqlite:///{tmp_path / 'a'}/mlflow.db"
    client = MlflowClient(tracking_uri=uri)
    assert client.get_run(record["mlflow_run_id"]).info.status == "RUNNING"  # what SIGKILL leaves behind
    assert tracking.sweep_stale_runs(client, "panoptes-sweep") == [record["mlflow_run_id"]]
    assert client.get_run(record["mlflow_run_id"]).info.status == "KILLED"

    cfg = load_experiment(run_dir / "config.yaml")
    resumed = train(cfg, resume=run_dir)
    assert resumed.run_dir == run_dir and resumed.steps == 9
    assert resumed.mlflow_run_id == record["mlflow_run_id"]  # the same MLflow run
    run = client.get_run(record["mlflow_run_id"])
    assert run.info.status == "FINISHED"
    steps = [m.step for m in client.get_metric_history(run.info.run_id, "train/loss_step")]
    assert max(steps) >= 7 and len(client.search_runs([run.info.experiment_id])) == 1

    # The same 9 steps without a kill: the same EMA weights and optimiser state.
    straight = train(load_experiment(EXPERIMENTS / "sweep" / "whole_body.yaml", overrides(tmp_path / "b", dataset)))
    assert straight.steps == 9
    a, b = ema_state(resumed.checkpoint), ema_state(straight.checkpoint)
    assert a.keys() == b.keys()
    worst = max((a[k].float() - b[k].float()).abs().max().item() for k in a if a[k].is_floating_point())
    moved = max(
        (a[k].float() - ckpt["state_dict"][k].float()).abs().max().item() for k in a if a[k].is_floating_point()
    )
    assert worst < 1e-5 < moved, (worst, moved)  # equal, and the resumed steps did change the weights


@pytest.mark.parametrize("sig,code", [("SIGTERM", 143), ("SIGINT", 130)])
def test_signal_saves_says_how_to_continue_and_exits_nonzero(tmp_path, dataset, sig, code):
    from mlflow.tracking import MlflowClient

    proc = run_script(tmp_path, overrides(tmp_path, dataset, "train.checkpoint_every_n_steps=100"), 3, sig)
    assert proc.returncode == code, proc.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs" / "whole_body").iterdir()
    assert f"stopped by {sig}" in proc.stderr
    assert f"kept: checkpoint {run_dir / 'checkpoints' / 'resume.ckpt'} (step 3)" in proc.stderr
    assert f"continue with: panoptes train --resume {run_dir}" in proc.stderr
    assert "Traceback" not in proc.stderr
    record = json.loads((run_dir / "run.json").read_text())
    run = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db").get_run(record["mlflow_run_id"])
    assert run.info.status == "KILLED" and run.data.tags["panoptes.stop_reason"] == sig
    ckpt = torch.load(run_dir / "checkpoints" / "resume.ckpt", map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == 3
    if sig == "SIGTERM":  # continue it from the command line, as the message says (`last`: the newest run)
        from panoptes.cli.main import main

        argv = ["train", "--resume", "last", "--experiment", str(EXPERIMENTS / "sweep" / "whole_body.yaml")]
        assert main([*argv, *overrides(tmp_path, dataset, "train.checkpoint_every_n_steps=100")]) == 0
        assert json.loads((run_dir / "summary.json").read_text())["steps"] == 9
        assert list((tmp_path / "runs" / "whole_body").iterdir()) == [run_dir]
        run = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db").get_run(record["mlflow_run_id"])
        assert run.info.status == "FINISHED"


def test_two_processes_open_a_new_sqlite_store_at_once(tmp_path):
    code = textwrap.dedent(
        """
        import sys
        from panoptes.training.tracking import open_store
        client = open_store(sys.argv[1], "race")
        exp = client.get_experiment_by_name("race")
        run = client.create_run(exp.experiment_id)
        client.set_terminated(run.info.run_id)
        """
    )
    uri = f"sqlite:///{tmp_path}/new/mlflow.db"
    procs = [subprocess.Popen([sys.executable, "-c", code, uri], stderr=subprocess.PIPE, text=True) for _ in range(3)]
    errors = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], errors
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    assert len(client.search_runs([client.get_experiment_by_name("race").experiment_id])) == 3


def test_an_exception_marks_the_mlflow_run_failed_at_once(tmp_path, dataset):
    from lightning.pytorch.callbacks import Callback
    from mlflow.tracking import MlflowClient

    from panoptes.training.fit import train

    class Boom(Callback):
        def on_train_batch_end(self, trainer, *a):
            if trainer.global_step == 2:
                raise RuntimeError("boom at step 2")

    cfg = load_experiment(EXPERIMENTS / "sweep" / "whole_body.yaml", overrides(tmp_path, dataset))
    with pytest.raises(RuntimeError, match="boom"):
        train(cfg, callbacks=[Boom()])
    (run_dir,) = (tmp_path / "runs" / "whole_body").iterdir()
    run = MlflowClient(tracking_uri=cfg.tracking.uri).get_run(
        json.loads((run_dir / "run.json").read_text())["mlflow_run_id"]
    )
    assert run.info.status == "FAILED" and run.data.tags["panoptes.stop_reason"] == "RuntimeError: boom at step 2"


# A training that stops at PAUSE_AT and waits for the file GO: a run that is still being trained.
PAUSED = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path
    import torch
    torch.set_num_threads(1)
    from lightning.pytorch.callbacks import Callback
    from panoptes.guard import run_guarded
    from panoptes.config import load_experiment
    from panoptes.training.fit import train

    class Pause(Callback):
        def on_train_batch_end(self, trainer, *a):
            if trainer.global_step == int(os.environ["PAUSE_AT"]):
                Path(os.environ["PAUSED"]).write_text(str(os.getpid()))
                deadline = time.monotonic() + 200
                while not Path(os.environ["GO"]).exists() and time.monotonic() < deadline:
                    time.sleep(0.05)

    resume = os.environ.get("RESUME") or None
    cfg = load_experiment(Path(resume) / "config.yaml" if resume else sys.argv[1], sys.argv[2:])
    sys.exit(run_guarded(lambda: train(cfg, callbacks=[Pause()], resume=resume) and 0))
    """
)


def start_paused(tmp_path, args, pause_at, resume=None):
    script = tmp_path / "paused_script.py"
    script.write_text(PAUSED)
    for f in ("paused", "go"):
        (tmp_path / f).unlink(missing_ok=True)
    env = {**os.environ, "PAUSE_AT": str(pause_at), "PAUSED": str(tmp_path / "paused"), "GO": str(tmp_path / "go"),
           "RESUME": str(resume or "")}  # fmt: skip
    proc = subprocess.Popen([sys.executable, str(script), str(EXPERIMENTS / "sweep" / "whole_body.yaml"), *args],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 240
    while not (tmp_path / "paused").exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.05)
    return proc


def go_and_finish(tmp_path, proc):
    (tmp_path / "go").write_text("")
    _, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 0, stderr[-3000:]


def test_a_run_is_trained_by_one_process_at_a_time(tmp_path, dataset, capsys):
    """`--resume RUN` while the run still trains, and a second `--resume RUN` while a first one
    trains, are refused naming the other pid, before MLflow is touched; no step is logged twice."""
    from mlflow.tracking import MlflowClient

    from panoptes.cli.main import main

    args = overrides(tmp_path, dataset)
    original = start_paused(tmp_path, args, pause_at=4)
    (run_dir,) = (tmp_path / "runs" / "whole_body").iterdir()
    record = json.loads((run_dir / "run.json").read_text())
    client = MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    logged = len(client.get_metric_history(record["mlflow_run_id"], "train/loss_step"))

    assert main(["train", "--resume", str(run_dir), *args]) == 2
    err = capsys.readouterr().err
    assert f"{run_dir} is being trained by another process (pid {original.pid})" in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) <= 3
    run = client.get_run(record["mlflow_run_id"])  # untouched: not reopened, not swept as stale
    assert run.info.status == "RUNNING"
    assert len(client.get_metric_history(record["mlflow_run_id"], "train/loss_step")) == logged
    go_and_finish(tmp_path, original)

    # Two resumes at once (a longer run): the second is refused with the first one's pid.
    more = [*args, "train.max_steps=12"]
    first = start_paused(tmp_path, more, pause_at=10, resume=run_dir)
    assert main(["train", "--resume", str(run_dir), *more]) == 2
    assert f"(pid {first.pid})" in capsys.readouterr().err
    go_and_finish(tmp_path, first)
    assert json.loads((run_dir / "summary.json").read_text())["steps"] == 12
    steps = [m.step for m in client.get_metric_history(record["mlflow_run_id"], "train/loss_step")]
    assert len(steps) == len(set(steps)) and max(steps) >= 10, steps  # every step logged once
    assert len(client.search_runs([run.info.experiment_id])) == 1


def test_resume_with_a_changed_experiment_file_is_refused_naming_the_keys(tmp_path, dataset, capsys):
    from panoptes.cli.main import main
    from panoptes.training.fit import train

    args = overrides(tmp_path, dataset, "train.max_steps=2")
    done = train(load_experiment(EXPERIMENTS / "sweep" / "whole_body.yaml", args))
    changed = tmp_path / "changed.yaml"
    changed.write_text(f"inherit: {EXPERIMENTS / 'sweep' / 'whole_body.yaml'}\nname: whole_body\noptim: {{lr: 0.5}}\n")
    before = (done.run_dir / "config.yaml").read_text()

    assert main(["train", "--resume", str(done.run_dir), "--experiment", str(changed), *args]) == 2
    err = capsys.readouterr().err
    assert f"{changed} differs from the run's own {done.run_dir / 'config.yaml'} in 1 key(s)" in err, err
    assert f"optim.lr: 0.0003 in the run, 0.5 in {changed}" in err and "key=value" in err
    assert (done.run_dir / "config.yaml").read_text() == before  # nothing was trained or rewritten
    assert main(["train", "--resume", str(done.run_dir), "--profile", str(EXPERIMENTS / "cpu.yaml")]) == 2
    assert "a resumed run keeps its own settings" in capsys.readouterr().err
    # The same file and overrides the run was started with resolve to its settings: accepted.
    same = ["train", "--resume", str(done.run_dir), "--experiment", str(EXPERIMENTS / "sweep" / "whole_body.yaml")]
    assert main([*same, *overrides(tmp_path, dataset, "train.max_steps=3")]) == 0
    assert json.loads((done.run_dir / "summary.json").read_text())["steps"] == 3
