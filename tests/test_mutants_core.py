"""Tests written to kill mutants that survived scripts/mutation.sh in frames, gaussian, skill,
planning, control and models (see docs/testing.md, "Mutation testing").

Every expected value is computed a second way: scipy's Rotation, 4×4 homogeneous matrices in
numpy, closed forms.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tptorch.frames import Frame


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    q = Rotation.random(n, random_state=seed).as_quat()  # x y z w
    q = np.concatenate([q[:, 3:], q[:, :3]], -1)         # w x y z
    return np.concatenate([rng.normal(size=(n, 3)), q], -1)


def _homogeneous(pose):
    T = np.eye(4)
    q = pose[3:]
    T[:3, :3] = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    T[:3, 3] = pose[:3]
    return T


def test_frame_inverse_compose_and_points_match_homogeneous_matrices():
    a, b = _poses(4, 1), _poses(4, 2)
    Fa, Fb = Frame.from_pose(torch.tensor(a)), Frame.from_pose(torch.tensor(b))
    p = np.random.default_rng(3).normal(size=(4, 3))
    inv, comp = Fa.inverse(), Fa.compose(Fb)
    world = Fa.apply_points(torch.tensor(p))
    for i in range(4):
        Ta, Tb = _homogeneous(a[i]), _homogeneous(b[i])
        Ti = np.linalg.inv(Ta)
        np.testing.assert_allclose(inv.position[i].numpy(), Ti[:3, 3], atol=1e-12)
        np.testing.assert_allclose(inv.rotation_matrix[i].numpy(), Ti[:3, :3], atol=1e-12)
        Tc = Ta @ Tb
        np.testing.assert_allclose(comp.position[i].numpy(), Tc[:3, 3], atol=1e-12)
        np.testing.assert_allclose(comp.rotation_matrix[i].numpy(), Tc[:3, :3], atol=1e-12)
        np.testing.assert_allclose(world[i].numpy(), Ta[:3, :3] @ p[i] + Ta[:3, 3], atol=1e-12)
