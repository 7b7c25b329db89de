"""An out-of-tree encoder package, installed with pip, is found through its entry point and built by name."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import torch

from panoptes import catalogue
from panoptes.config import EncoderConfig
from panoptes.encoders import VisionEncoder, build_encoder

PLUGIN = Path(__file__).resolve().parents[1] / "plugins" / "panoptes-example-encoder"
NAME = "example-fourier-cnn"


def test_example_encoder_plugin_installs_and_builds_by_name(tmp_path, monkeypatch):
    source = tmp_path / "src"  # build from a copy: an in-tree build leaves build/ and egg-info behind
    shutil.copytree(PLUGIN, source)
    target = tmp_path / "site"
    pip = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--no-index"]
    done = subprocess.run([*pip, "--target", str(target), str(source)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr

    # Restore the registry and the import system afterwards: the plugin exists for this test only.
    assert NAME not in catalogue.encoders  # the registry looks at the entry points once, lazily
    monkeypatch.setattr(catalogue.encoders, "_entries", dict(catalogue.encoders._entries))
    monkeypatch.syspath_prepend(str(target))
    monkeypatch.delitem(sys.modules, "panoptes_example_encoder", raising=False)
    assert NAME not in catalogue.encoders  # installed, but not looked for yet
    catalogue.encoders.reload_plugins()
    assert NAME in catalogue.encoders.names()

    enc = build_encoder(EncoderConfig(name=NAME, weights="random"))  # frozen by default, as every encoder
    assert isinstance(enc, VisionEncoder) and type(enc.backbone).__module__ == "panoptes_example_encoder"
    images = torch.randint(0, 256, (3, 20, 30, 3), dtype=torch.uint8)
    features = enc.encode(images)
    assert features.shape == (3, enc.spec.feature_dim) and torch.isfinite(features).all()
    assert enc.frozen and not any(p.requires_grad for p in enc.parameters())
    sys.modules.pop("panoptes_example_encoder", None)
