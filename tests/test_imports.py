"""The import graph between panoptes' rooms (``python -m panoptes.tools.imports``): no cycles, no new
upward imports; and the tool itself flags what it should."""

from __future__ import annotations

from pathlib import Path

from panoptes.tools.imports import analyse, main

# Upward imports still in the tree, each with the reason it stays for now. A new one fails the test.
KNOWN_UPWARD: set[str] = set()


def test_the_house_has_no_cycles_and_no_new_upward_imports():
    report = analyse(Path(__import__("panoptes").__file__).parent)
    assert report["cycles"] == [] and report["module_cycles"] == []
    assert set(report["upward"]) <= KNOWN_UPWARD, set(report["upward"]) - KNOWN_UPWARD
    assert report["unplaced"] == []
    assert "data -> policy" not in report["edges"] and "data -> encoders" not in report["edges"]


def test_the_tool_flags_upward_lazy_dynamic_imports_and_cycles(tmp_path, capsys):
    root = tmp_path / "panoptes"
    for folder in ("data", "policy", "sim/tasks", "sim/experts"):
        (root / folder).mkdir(parents=True)
        (root / folder / "__init__.py").write_text("")
    (root / "data" / "features.py").write_text(
        "import importlib\n\ndef jitter():\n    return importlib.import_module('panoptes.policy.augment')\n"
    )
    (root / "data" / "datamodule.py").write_text("def enc():\n    from panoptes.policy import model\n")
    (root / "sim" / "tasks" / "a.py").write_text("from panoptes.sim.experts import b\n")
    (root / "sim" / "experts" / "b.py").write_text("from ..tasks import a\n")
    report = analyse(root)
    assert report["upward"] == [
        "panoptes.data.datamodule -> panoptes.policy (lazy)",
        "panoptes.data.features -> panoptes.policy.augment (lazy)",
    ]
    assert report["module_cycles"] == [["sim.experts", "sim.tasks"]]
    assert main(["--root", str(root)]) == 1 and main(["--root", str(root), "--no-fail"]) == 0
    assert "sim.experts <-> sim.tasks" in capsys.readouterr().out
