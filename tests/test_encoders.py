"""Every registered encoder builds, encodes and freezes; transforms follow the spec; weights load or explain."""

from __future__ import annotations

import pytest
import torch

from panoptes import catalogue
from panoptes.config import EncoderConfig
from panoptes.encoders import RANDOM_WEIGHTS, EncoderSpec, VisionEncoder, build_encoder
from panoptes.errors import ConfigError

SMALL = 32  # input side for the loop: a ViT-B/16 then sees 2 x 2 patches


def _images(n: int = 2, h: int = 40, w: int = 48, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, h, w, 3), dtype=torch.uint8, generator=g)


@pytest.mark.parametrize("name", catalogue.encoders.names())
def test_every_encoder_encodes_and_freezes(name):
    enc = build_encoder(EncoderConfig(name=name, weights=RANDOM_WEIGHTS, input_size=SMALL, frozen=True))
    assert isinstance(enc, VisionEncoder) and enc.spec.input_size == SMALL
    assert enc.frozen and not any(p.requires_grad for p in enc.parameters())
    enc.train()  # a frozen encoder stays in eval mode (batch-norm statistics, dropout)
    assert not any(m.training for m in enc.modules())

    x = enc.resize(_images())
    assert x.shape == (2, 3, SMALL, SMALL) and x.dtype == torch.float32 and 0 <= x.min() and x.max() <= 1
    features = enc(enc.normalize(x))
    assert features.shape == (2, enc.spec.feature_dim) and torch.isfinite(features).all()
    assert not features.requires_grad
    ident = enc.identity()
    assert ident["name"] == name and ident["input_size"] == SMALL and "random" in ident["weights"]


@pytest.mark.parametrize("name", catalogue.encoders.names())
def test_every_encoder_trains_when_not_frozen(name):
    enc = build_encoder(EncoderConfig(name=name, weights=RANDOM_WEIGHTS, input_size=SMALL, frozen=False))
    enc.train()
    assert enc.training and all(p.requires_grad for p in enc.parameters())
    enc.encode(_images()).square().mean().backward()
    grads = [p.grad for p in enc.parameters()]
    assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)


def test_specs_follow_the_paper_and_the_weights():
    from panoptes.encoders.clip import CLIP_SPEC
    from panoptes.encoders.dino import DINO_SPEC
    from panoptes.encoders.efficientnet_lite import LITE0_SPEC
    from panoptes.encoders.resnet import RESNET34_SPEC

    dims = [s.feature_dim for s in (CLIP_SPEC, DINO_SPEC, RESNET34_SPEC, LITE0_SPEC)]
    assert dims == [768, 768, 512, 1280]
    assert all(
        s.input_size == 224 and s.colour_order == "RGB" for s in (CLIP_SPEC, DINO_SPEC, RESNET34_SPEC, LITE0_SPEC)
    )
    assert CLIP_SPEC.mean == (0.48145466, 0.4578275, 0.40821073) and DINO_SPEC.mean == (0.485, 0.456, 0.406)


def _identity_encoder(colour_order: str = "RGB", size: int = 4) -> VisionEncoder:
    spec = EncoderSpec(
        input_size=size, mean=(0.0, 0.0, 0.0), std=(1.0, 1.0, 1.0), colour_order=colour_order, feature_dim=1
    )
    return VisionEncoder(name="probe", spec=spec, backbone=torch.nn.Identity(), weights_file=None)


def test_resize_takes_the_square_centre():
    img = torch.zeros(1, 4, 8, 3, dtype=torch.uint8)
    img[:, :, :2] = 255  # bands outside the central 4 x 4
    img[:, :, 6:] = 255
    enc = _identity_encoder(size=4)
    assert enc.resize(img).abs().max() == 0
    enc.center_crop = False
    assert enc.resize(img).max() > 0.5


def test_normalize_follows_colour_order_and_statistics():
    x = torch.zeros(1, 3, 2, 2)
    x[:, 0] = 1.0  # pure red, RGB
    assert _identity_encoder("RGB").normalize(x)[0, :, 0, 0].tolist() == [1.0, 0.0, 0.0]
    assert _identity_encoder("BGR").normalize(x)[0, :, 0, 0].tolist() == [0.0, 0.0, 1.0]
    spec = EncoderSpec(input_size=2, mean=(0.5, 0.5, 0.5), std=(0.25, 0.25, 0.25), colour_order="RGB", feature_dim=1)
    enc = VisionEncoder(name="probe", spec=spec, backbone=torch.nn.Identity(), weights_file=None)
    assert enc.normalize(x)[0, :, 0, 0].tolist() == [2.0, -2.0, -2.0]


def test_efficientnet_lite0_packaged_weights_classify_grace_hopper():
    """The renamed PyPI weights, with the encoder's own transforms, see a military uniform (ImageNet 652)."""
    from matplotlib import cbook, image

    from panoptes.encoders.base import read_state_dict
    from panoptes.encoders.efficientnet_lite import lite0_timm_state_dict, packaged_weights

    enc = build_encoder(EncoderConfig(name="efficientnet-lite0"))  # weights: the packaged file
    assert enc.identity()["weights"]["file"].endswith(".pth")
    state = lite0_timm_state_dict(read_state_dict(packaged_weights()))
    photo = torch.from_numpy(image.imread(cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)).copy())
    with torch.no_grad():
        features = enc.encode(photo[None])  # (1, 1280)
    logits = features @ state["classifier.weight"].T + state["classifier.bias"]
    assert logits.argmax().item() == 652


def test_efficientnet_lite0_renaming_matches_every_timm_key():
    import timm

    from panoptes.encoders.base import read_state_dict
    from panoptes.encoders.efficientnet_lite import lite0_timm_state_dict, packaged_weights

    model = timm.create_model("tf_efficientnet_lite0", pretrained=False)  # with its classifier
    model.load_state_dict(lite0_timm_state_dict(read_state_dict(packaged_weights())), strict=True)
    with pytest.raises(KeyError, match="unexpected key"):
        lite0_timm_state_dict({"_blocks.0._se_reduce.weight": torch.zeros(1)})


@pytest.mark.parametrize(
    ("name", "env", "source"),
    [
        ("clip-vit-b16", "PANOPTES_CLIP_WEIGHTS", "timm/vit_base_patch16_clip_224.openai"),
        ("dino-vit-b16", "PANOPTES_DINO_WEIGHTS", "timm/vit_base_patch16_224.dino"),
    ],
)
def test_missing_pretrained_weights_are_explained(name, env, source, monkeypatch, tmp_path):
    monkeypatch.delenv(env, raising=False)
    with pytest.raises(FileNotFoundError) as err:
        build_encoder(EncoderConfig(name=name))
    message = str(err.value)
    assert env in message and source in message and "encoder.weights" in message
    missing = tmp_path / "nope.safetensors"
    monkeypatch.setenv(env, str(missing))  # read at build time, not import time
    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        build_encoder(EncoderConfig(name=name))


def test_wrong_weights_file_is_refused(monkeypatch, tmp_path):
    from panoptes.encoders.tiny import tiny_cnn_backbone

    wrong = tmp_path / "tiny.pt"
    torch.save(tiny_cnn_backbone().state_dict(), wrong)
    monkeypatch.setenv("PANOPTES_CLIP_WEIGHTS", str(wrong))
    with pytest.raises(ConfigError, match=r"tiny.pt do not fit VisionTransformer: \d+ layer\(s\) missing"):
        build_encoder(EncoderConfig(name="clip-vit-b16", input_size=SMALL))


def test_tiny_weights_round_trip_and_identity(tmp_path):
    a = build_encoder(EncoderConfig(name="tiny-cnn", weights=RANDOM_WEIGHTS))
    b = build_encoder(EncoderConfig(name="tiny-cnn", weights=RANDOM_WEIGHTS))
    assert a.identity() != b.identity()  # two random inits are two different feature extractors
    path = tmp_path / "tiny.pt"
    torch.save(a.backbone.state_dict(), path)
    c = build_encoder(EncoderConfig(name="tiny-cnn", weights=str(path)))
    images = _images()
    assert torch.equal(a.encode(images), c.encode(images))
    assert c.identity()["weights"] == {
        "file": str(path),
        "size": path.stat().st_size,
        "mtime_ns": path.stat().st_mtime_ns,
    }


def test_unknown_encoder_lists_the_known_ones():
    with pytest.raises(KeyError, match="tiny-cnn"):
        build_encoder(EncoderConfig(name="vit-huge"))


@pytest.mark.slow
def test_clip_loads_openclip_layout_exactly(tmp_path):
    """An OpenCLIP state dict (random values) loads into our timm tower and gives OpenCLIP's class token."""
    import open_clip

    reference = open_clip.create_model("ViT-B-16-quickgelu", pretrained=None).eval()
    path = tmp_path / "open_clip_pytorch_model.bin"
    torch.save({k: v for k, v in reference.state_dict().items() if k.startswith("visual.")}, path)
    enc = build_encoder(EncoderConfig(name="clip-vit-b16", weights=str(path)))
    reference.visual.proj = None  # the 768-d class token after ln_post, before CLIP's projection
    x = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        torch.testing.assert_close(enc(x), reference.visual(x), rtol=1e-4, atol=1e-4)
