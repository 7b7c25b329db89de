"""The import graph between panoptes' rooms (``python -m panoptes.tools.imports``): no cycles, no new
upward imports; and the tool itself flags what it should."""

from __future__ import annotations

from panoptes.tools.imports import analyse, default_roots, main

# Upward imports still in the tree, each with the reason it stays for now. A new one fails the test.
KNOWN_UPWARD: set[str] = set()


def test_the_house_has_no_cycles_and_no_new_upward_imports():
    roots = default_roots()
    assert [r.name for r in roots] == ["panoptes", "panoptes_hw"]  # the drivers are checked too
    report = analyse(*roots)
    assert report["cycles"] == [] and report["module_cycles"] == [] and report["core_imports_hw"] == []
    assert set(report["upward"]) <= KNOWN_UPWARD, set(report["upward"]) - KNOWN_UPWARD
    assert report["unplaced"] == []
    assert "data -> policy" not in report["edges"] and "data -> encoders" not in report["edges"]
    assert "panoptes_hw.cameras -> panoptes_hw.twin" not in report["edges"]  # the twin registers its source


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


def test_the_tool_holds_the_drivers_to_their_layers_and_the_core_to_none_of_them(tmp_path, capsys):
    core, hw = tmp_path / "panoptes", tmp_path / "panoptes_hw"
    for folder in (core / "data", core / "sim", hw / "cameras", hw / "twin"):
        folder.mkdir(parents=True)
        (folder / "__init__.py").write_text("")
    (core / "data" / "shards.py").write_text("def f():\n    from panoptes_hw.cameras import rig\n")
    (hw / "cameras" / "capture.py").write_text("from panoptes.sim import env\nfrom panoptes_hw.twin import cams\n")
    (hw / "twin" / "cams.py").write_text("from ..cameras import shm\n")
    (hw / "robotics.py").write_text("from panoptes import errors\n")
    report = analyse(core, hw)
    assert report["core_imports_hw"] == ["panoptes.data.shards -> panoptes_hw.cameras (lazy)"]
    # cameras sit in the registry's layer: the simulator and the twin are above them
    assert report["upward"] == [
        "panoptes_hw.cameras.capture -> panoptes.sim",
        "panoptes_hw.cameras.capture -> panoptes_hw.twin",
    ]
    assert report["cycles"] == [["panoptes_hw.cameras", "panoptes_hw.twin"]]
    assert report["unplaced"] == ["panoptes_hw.robotics"]
    assert main(["--root", str(core), "--root", str(hw)]) == 1
    assert "panoptes.data.shards -> panoptes_hw.cameras (lazy)" in capsys.readouterr().out
