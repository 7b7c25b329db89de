"""Batched forward kinematics: joint angles -> camera poses in the base frame.

Built on pytorch-kinematics from the URDF that ``panoptes.robot.urdf`` emits, so the geometry has one
source. A pose is 3 + 6 numbers: the position (metres) and the 6-D rotation of Zhou et al. (2019),
the first two columns of the rotation matrix, **column-major**: ``[R00, R10, R20, R01, R11, R21]``
(the paper's wording; the authors' release interleaved them as ``[R00, R01, R10, R11, R20, R21]``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from panoptes.robot.description import RobotDescription
from panoptes.robot.urdf import to_urdf

POSE_DIM = 9


def rotation_to_6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): first column, then second column."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def rotation_from_6d(r6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3), Gram-Schmidt on the two stored columns."""
    a, b = r6[..., :3], r6[..., 3:]
    x = torch.nn.functional.normalize(a, dim=-1)
    y = torch.nn.functional.normalize(b - (x * b).sum(-1, keepdim=True) * x, dim=-1)
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


class CameraKinematics(torch.nn.Module):
    """``forward(joints (..., J)) -> poses (..., N_cam, 9)`` for the chosen cameras, in their order.

    An ``nn.Module`` without parameters so it moves with ``.to(device)`` alongside the policy.
    """

    def __init__(self, desc: RobotDescription, cameras: Sequence[str] | None = None) -> None:
        super().__init__()
        import pytorch_kinematics as pk

        self.description_id = desc.description_id
        self.n_joints = desc.n_joints
        self.camera_names = list(cameras) if cameras is not None else [c.name for c in desc.cameras]
        for name in self.camera_names:
            desc.camera(name)  # raises with the known names
        self._chain = pk.build_chain_from_urdf(to_urdf(desc))
        chain_joints = self._chain.get_joint_parameter_names()
        if chain_joints != desc.joint_names:
            raise RuntimeError(f"URDF joint order {chain_joints} differs from the description {desc.joint_names}")
        self._frames = [f"cam_{n}" for n in self.camera_names]
        self._frame_indices = self._chain.get_frame_indices(*self._frames)

    def _apply(self, fn, recurse=True):  # keep the chain on the module's device and dtype
        super()._apply(fn, recurse)
        probe = fn(torch.zeros(1))
        self._chain = self._chain.to(dtype=probe.dtype, device=probe.device)
        return self

    def matrices(self, joints: torch.Tensor) -> torch.Tensor:
        """(..., J) -> (..., N_cam, 4, 4) homogeneous camera frames in the base frame."""
        if joints.shape[-1] != self.n_joints:
            raise ValueError(
                f"expected {self.n_joints} joint angles in the last dimension, got shape {tuple(joints.shape)}"
            )
        lead = joints.shape[:-1]
        flat = joints.reshape(-1, self.n_joints)
        if flat.dtype != self._chain.dtype or flat.device != self._chain.device:
            self._chain = self._chain.to(dtype=flat.dtype, device=flat.device)
        fk = self._chain.forward_kinematics(flat, frame_indices=self._frame_indices)
        mats = torch.stack([fk[f].get_matrix() for f in self._frames], dim=1)  # (B*, N_cam, 4, 4)
        return mats.reshape(*lead, len(self._frames), 4, 4)

    def forward(self, joints: torch.Tensor) -> torch.Tensor:
        """(..., J) -> (..., N_cam, 3 + 6)."""
        m = self.matrices(joints)
        return torch.cat([m[..., :3, 3], rotation_to_6d(m[..., :3, :3])], dim=-1)
