import os

# Headless MuJoCo on the CPU (EGL with Mesa's software driver); set before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
# Tests must not reach for the network or a user's tracking server.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.pop("MLFLOW_TRACKING_URI", None)

import torch  # noqa: E402

torch.set_num_threads(2)
