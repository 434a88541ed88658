"""Tests of tptorch.skill: spec validation, training on synthetic demonstrations, confidence,
prediction, batching, gradients, save/load and automatic frame choice."""

from __future__ import annotations

import math

import pytest
import torch

# Two cores shared by several test runs: more than one intra-op thread only adds contention.
torch.set_num_threads(1)

from tptorch.data import Demonstration
from tptorch.frames import Frame
from tptorch.manifolds import POSE, ROBOT
from tptorch.manifolds.quaternion import quat_multiply, rotvec_to_quat
from tptorch.skill import Skill, SkillFormatError, SkillSpec, choose_frames, heldout_world_loglik

DOWN = torch.tensor([0.0, 1.0, 0.0, 0.0])  # gripper pointing down: 180° about x


def _yaw(angle):
    return rotvec_to_quat(torch.tensor([0.0, 0.0, float(angle)]))


def _interp(a, b, n):
    s = torch.linspace(0, 1, n)[:, None]
    s = 0.5 - 0.5 * torch.cos(math.pi * s)  # smooth start/stop
    return a + s * (b - a)


def _slerp_like(qa, qb, n):
    """Geodesic interpolation on S^3 via the manifold."""
    from tptorch.manifolds import UnitQuaternion
    S = UnitQuaternion()
    v = S.log(qa, qb)
    s = torch.linspace(0, 1, n)[:, None]
    s = 0.5 - 0.5 * torch.cos(math.pi * s)
    return S.exp(qa.expand(n, 4), s * v)


def make_grasp_demos(M, generator, *, skill="grasp_top", noise=1e-3):
    """Scripted top grasps: start anywhere → above o → down → close → lift (o lifted with the hand).

    The grasp geometry is fixed in o's frame, so a model with frames {o, r} explains it."""
    demos = []
    for m in range(M):
        g = lambda *s: torch.rand(*s, generator=generator)
        o_pos = torch.tensor([0.3, -0.2, 0.01]) + torch.tensor([0.3, 0.4, 0.0]) * g(3)
        o_yaw = (g(1).item() - 0.5) * 1.5
        o_q = _yaw(o_yaw)
        start = torch.tensor([0.3, -0.1, 0.35]) + torch.tensor([0.2, 0.3, 0.1]) * g(3)
        q_start = quat_multiply(_yaw((g(1).item() - 0.5)), DOWN)
        q_grasp = quat_multiply(o_q, DOWN)
        n1, n2, n3, n4 = [int(n) for n in (40 + 20 * g(1).item(), 20 + 8 * g(1).item(), 12, 20 + 8 * g(1).item())]
        above = o_pos + torch.tensor([0.0, 0.0, 0.10])
        lift = o_pos + torch.tensor([0.0, 0.0, 0.12])
        pos = torch.cat([_interp(start, above, n1), _interp(above, o_pos, n2), o_pos.expand(n3, 3),
                         _interp(o_pos, lift, n4)])
        quat = torch.cat([_slerp_like(q_start, q_grasp, n1), q_grasp.expand(n2 + n3 + n4, 4)])
        grip = torch.cat([torch.full((n1 + n2, 1), 0.08), _interp(torch.tensor([0.08]), torch.tensor([0.03]), n3),
                          torch.full((n4, 1), 0.03)])
        pos = pos + noise * torch.randn(pos.shape, generator=generator)
        robot = torch.cat([pos, quat, grip], -1)
        T = robot.shape[0]
        o_traj = torch.cat([o_pos, o_q]).expand(T, 7).clone()
        o_traj[-n4:, :3] = pos[-n4:] - pos[-n4] + o_pos  # lifted with the hand
        b_pose = torch.cat([torch.tensor([0.5, 0.3, 0.0]) + 0.05 * g(3), _yaw(g(1).item())])
        demos.append(Demonstration(skill, robot, {"o": o_traj, "b": b_pose.expand(T, 7).clone()}, 50.0))
    return demos


SPEC = SkillSpec("grasp_top", ("o",), (), ("o", "r"))


@pytest.fixture(scope="module")
def trained():
    gen = torch.Generator().manual_seed(0)
    demos = make_grasp_demos(9, gen)
    skill, report = Skill.fit(SPEC, demos, candidates=(3, 4, 5, 6))
    return skill, report, demos


def _scene(demos):
    robot = torch.stack([d.robot[0] for d in demos])
    objects = {"o": torch.stack([d.objects["o"][0] for d in demos]),
               "b": torch.stack([d.objects["b"][0] for d in demos])}
    return robot, objects
