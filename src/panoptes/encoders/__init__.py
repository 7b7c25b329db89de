"""Vision encoders: registry ``panoptes.catalogue.encoders``, one module per family.

``build_encoder(cfg)`` builds one by name; the interface is ``base.VisionEncoder`` / ``base.EncoderSpec``.
"""

from panoptes.encoders.base import RANDOM_WEIGHTS, EncoderSpec, VisionEncoder, build_encoder

__all__ = ["RANDOM_WEIGHTS", "EncoderSpec", "VisionEncoder", "build_encoder"]
