"""Free task parameters as optimisation variables.

A free parameter (translate's destination ``d``) is a pose of an object lying flat, so it is
parametrised by ``v = (x, y, z, yaw)``: position (m) and rotation about the world z axis (rad).
``pose_from_vector`` maps ``(..., 4) → (..., 7)`` differentiably.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

#: Names of the free-parameter coordinates, in order.
COORDINATES = ("x", "y", "z", "yaw")


@dataclass(frozen=True)
class FreeSlot:
    """A free parameter of the skill at position ``step`` of a sequence, e.g. (1, "d")."""

    step: int
    name: str

    @property
    def key(self) -> str:
        return f"{self.name}@{self.step}"


def pose_from_vector(v: Tensor) -> Tensor:
    """``(x, y, z, yaw) (..., 4)`` → pose ``(..., 7)`` with quaternion (cos(yaw/2), 0, 0, sin(yaw/2))."""
    half = 0.5 * v[..., 3:4]
    zero = torch.zeros_like(half)
    return torch.cat([v[..., :3], torch.cos(half), zero, zero, torch.sin(half)], -1)


def vector_from_pose(pose: Tensor) -> Tensor:
    """Pose ``(..., 7)`` → ``(x, y, z, yaw) (..., 4)``; yaw of the rotation's z component (tilts dropped)."""
    # heading of the rotated x axis: well defined also for small tilts
    w, x, y, z = pose[..., 3:7].unbind(-1)
    yaw = torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return torch.cat([pose[..., :3], yaw.unsqueeze(-1)], -1)
