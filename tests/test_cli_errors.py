"""What a person sees when something they gave is wrong: one or two lines, no traceback, exit 2;
a bug keeps its traceback and says it is one."""

import argparse
from pathlib import Path

import pytest
import torch

from panoptes.cli import main as cli
from panoptes.errors import UserError

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
WHOLE_BODY = str(EXPERIMENTS / "sweep" / "whole_body.yaml")


def run(capsys, *argv):
    code = cli.main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def assert_user_error(code, err, *needles):
    lines = err.strip().splitlines()
    assert code == 2 and 1 <= len(lines) <= 2, err
    assert lines[0].startswith("error: ") and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)


def test_config_errors_are_one_or_two_lines(capsys, tmp_path):
    code, _, err = run(capsys, "describe", "--experiment", WHOLE_BODY, "foo.bar=1")
    assert_user_error(code, err, "unknown key(s) ['foo']", "valid keys")
    code, _, err = run(capsys, "describe", "--experiment", WHOLE_BODY, "encoder.name=nope")
    assert_user_error(code, err, "unknown encoder 'nope'", "tiny-cnn")
    code, _, err = run(capsys, "describe", "--experiment", str(tmp_path / "missing.yaml"))
    assert_user_error(code, err, f"experiment file {tmp_path / 'missing.yaml'} does not exist")
    code, _, err = run(capsys, "train")
    assert_user_error(code, err, "needs --experiment")


@pytest.mark.parametrize("text", ["", "# a comment only\n\n# another\n"], ids=["empty", "comments"])
def test_empty_experiment_file_is_refused(capsys, tmp_path, text):
    path = tmp_path / "exp.yaml"
    path.write_text(text)
    code, out, err = run(capsys, "describe", "--experiment", str(path))
    assert_user_error(code, err, f"experiment file {path} is empty")
    assert out == ""  # not the full paper config


def test_yaml_syntax_error_names_file_and_line(capsys, tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text(f"inherit: {WHOLE_BODY}\npolicy:\n  T_a: [1\n")
    code, _, err = run(capsys, "describe", "--experiment", str(path))
    assert_user_error(code, err, f"{path}:", "YAML syntax error", "line 3")
    assert "<unicode string>" not in err


def test_bad_checkpoint_files_say_not_a_panoptes_checkpoint(capsys, tmp_path):
    real = tmp_path / "real.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(1000)}}, real)
    files = {
        "empty.ckpt": b"",
        "text.ckpt": b"not a checkpoint\n",
        "config.yaml": b"inherit: ../base.yaml\ntask: sweep\n",
        "truncated.ckpt": real.read_bytes()[:1500],
    }
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    cases = [*files, "real.ckpt"]
    for name in cases:
        path = tmp_path / name
        code, _, err = run(capsys, "sim", "eval", "--checkpoint", str(path), "--episodes", "1", "--no-sheets")
        assert_user_error(code, err, f"not a panoptes checkpoint: {path} (")
        assert "weights_only=False" not in err
    code, _, err = run(capsys, "sim", "eval", "--checkpoint", str(tmp_path / "none.ckpt"), "--episodes", "1")
    assert_user_error(code, err, f"checkpoint {tmp_path / 'none.ckpt'} does not exist")


def test_report_refuses_a_store_that_does_not_exist(capsys, tmp_path):
    code, _, err = run(
        capsys, "report", "--mlflow-uri", f"sqlite:///{tmp_path}/typo/mlflow.db", "--out", str(tmp_path / "r")
    )
    assert_user_error(code, err, "no MLflow store at", "does not exist")
    assert not (tmp_path / "typo").exists()  # no folder, no empty database


def test_fk_accepts_negative_joint_values(capsys):
    code, out, err = run(capsys, "fk", "--joints", "-0.5,0,0,0,0,0,0,0,-0.25")
    assert code == 0, err
    assert out.splitlines()[0].split()[1] == "head_tip"


def test_version_and_list_with_scenarios(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0
    import panoptes

    assert capsys.readouterr().out.strip() == f"panoptes {panoptes.__version__}"
    code, out, _ = run(capsys, "list")
    assert code == 0 and "scenarios: " in out and "camera-dropout" in out


def test_every_builtin_option_has_help_and_help_shows_defaults(capsys):
    parser = cli.build_parser()
    builtin = set()
    for name in cli.BUILTIN_COMMANDS:  # the groups this package registers (plugins check their own)
        sub = argparse.ArgumentParser().add_subparsers()
        __import__(name, fromlist=["register"]).register(sub)
        builtin |= set(sub.choices)
    missing = []

    def walk(p, where):
        p.format_help()  # a literal % in a help text would break --help under ArgumentDefaultsHelpFormatter
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for n, sp in a.choices.items():
                    if where != "panoptes" or n in builtin:
                        walk(sp, f"{where} {n}")
            elif not isinstance(a, argparse._HelpAction | argparse._VersionAction) and not a.help:
                missing.append(f"{where} {a.option_strings or a.dest}")

    walk(parser, "panoptes")
    assert missing == []
    with pytest.raises(SystemExit):
        cli.main(["sim", "eval", "--help"])
    assert "(default: 100000)" in capsys.readouterr().out


def test_bugs_keep_the_traceback_and_say_so(capsys):
    code = cli.run_guarded(lambda: {}["missing"])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" in err and "KeyError" in err and "This is a bug in panoptes" in err


def test_debug_shows_the_traceback_of_user_errors(capsys, monkeypatch, tmp_path):
    path = tmp_path / "empty.yaml"
    path.write_text("")
    code, _, err = run(capsys, "--debug", "describe", "--experiment", str(path))
    assert code == 2 and "Traceback" in err and f"error: experiment file {path} is empty" in err
    monkeypatch.setenv("PANOPTES_DEBUG", "1")
    code, _, err = run(capsys, "describe", "--experiment", str(path))
    assert code == 2 and "Traceback" in err


def test_a_command_group_that_fails_to_import_fails_loudly(monkeypatch):
    monkeypatch.setattr(cli, "BUILTIN_COMMANDS", (*cli.BUILTIN_COMMANDS, "panoptes.cli.no_such_group"))
    with pytest.raises(ModuleNotFoundError, match="no_such_group"):
        cli.build_parser()


def test_user_error_base_is_importable_for_other_packages():
    from panoptes.registry import RegistryError
    from panoptes.training.checkpoint import CheckpointError

    assert issubclass(RegistryError, UserError) and issubclass(RegistryError, KeyError)
    assert issubclass(CheckpointError, UserError) and issubclass(CheckpointError, ValueError)


def test_hardware_faults_are_user_errors():
    from panoptes_hw.cameras.rig import CameraDeviceMissing, CameraStartError
    from panoptes_hw.dynamixel.errors import CommunicationError, DynamixelError

    assert all(issubclass(c, UserError) for c in (DynamixelError, CameraDeviceMissing, CameraStartError))
    e = CommunicationError("no reply from servo 3 on /dev/ttyUSB0", servo_ids=(3,), result=-3001, attempts=3)
    assert str(e) == "no reply from servo 3 on /dev/ttyUSB0" and e.attempts == 3
    code = __import__("panoptes.guard", fromlist=["run_guarded"]).run_guarded(lambda: (_ for _ in ()).throw(e))
    assert code == 2


def test_override_that_is_not_yaml_is_one_line(capsys):
    code, _, err = run(capsys, "describe", "--experiment", WHOLE_BODY, "policy.T_a=[1")
    assert_user_error(code, err, "override 'policy.T_a=[1': the value is not valid YAML")
    assert "<unicode string>" not in err
