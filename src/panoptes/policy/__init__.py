"""The whole-body visuomotor policy: tokens, diffusion transformer, normaliser, blink and jitter."""
