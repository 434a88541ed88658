"""Reference retrieval: LQT against the batch least-squares solution; references of a trained skill."""

import torch

from tptorch.control import double_integrator, lqt, reference_trajectory
from conftest import random_spd


def test_lqt_equals_batch_least_squares(gen):
    n_dim, T, dt = 2, 12, 0.1
    A, B = double_integrator(n_dim, dt)
    n, m = A.shape[0], B.shape[1]
    Q = torch.zeros(T, n, n)
    Q[:, :n_dim, :n_dim] = random_spd(T, n_dim, gen)
    targets = torch.randn(T, n, generator=gen)
    R = 0.05 * torch.eye(m)
    z0 = torch.randn(n, generator=gen)
    z, u = lqt(A, B, Q, targets, R, z0)
    # batch form: z = Sx z0 + Su u
    Sx = torch.cat([torch.linalg.matrix_power(A, t) for t in range(T)], 0)
    Su = torch.zeros(T * n, (T - 1) * m)
    for t in range(1, T):
        for s in range(t):
            Su[t * n : (t + 1) * n, s * m : (s + 1) * m] = torch.linalg.matrix_power(A, t - 1 - s) @ B
    Qb = torch.block_diag(*Q)
    Rb = torch.block_diag(*[R] * (T - 1))
    rhs = Su.T @ Qb @ (targets.reshape(-1) - Sx @ z0)
    u_ls = torch.linalg.solve(Su.T @ Qb @ Su + Rb, rhs)
    assert torch.allclose(u.reshape(-1), u_ls, atol=1e-8)
    assert torch.allclose(z.reshape(-1), Sx @ z0 + Su @ u_ls, atol=1e-8)


def test_reference_of_trained_skill_tracks_its_components(gen):
    from test_skill import SPEC, make_grasp_demos
    from tptorch.skill import Skill

    demos = make_grasp_demos(9, torch.Generator().manual_seed(0))
    skill, _ = Skill.fit(SPEC, demos, candidates=(5,))
    d = demos[2]
    robot0 = d.robot[0]
    objects = {k: v[0] for k, v in d.objects.items()}
    ref = reference_trajectory(skill, robot0, objects)
    T = ref.states.shape[0]
    assert ref.states.shape == (T, 8) and ref.velocities.shape == (T, 7)
    assert torch.allclose(ref.states[0], robot0, atol=1e-9)
    assert bool((ref.state_sequence[1:] >= ref.state_sequence[:-1]).all())
    # the HSMM sequence ends in the last component, then settles at the final pose (pseudo-state K)
    K = skill.n_components
    assert int(ref.state_sequence[-1]) == K and int(ref.state_sequence[ref.state_sequence < K][-1]) == K - 1
    assert float((ref.states[-1, :3] - d.robot[-1, :3]).norm()) < 0.02
    # the demonstrated grasp point (box position, gripper closing) is reached within a few mm
    grasp = objects["o"][:3]
    closest = (ref.states[:, :3] - grasp).norm(dim=-1).min()
    assert float(closest) < 0.01, float(closest)
    assert float(ref.states[:, 7].min()) < 0.045  # the gripper closes
    # duration near the demonstration's
    settle = int((ref.state_sequence == K).sum())
    assert settle == 25  # 0.5 s at 50 Hz
    assert abs(T - settle - d.length) < 0.35 * d.length


def _trained_grasp():
    from test_skill import SPEC, make_grasp_demos
    from tptorch.skill import Skill

    demos = make_grasp_demos(9, torch.Generator().manual_seed(0))
    skill, _ = Skill.fit(SPEC, demos, candidates=(5,))
    d = demos[2]
    return skill, d.robot[0], {k: v[0] for k, v in d.objects.items()}


class _WithoutEffect:
    """A skill seen without its robot-effect model (as a skill trained without one)."""

    def __init__(self, skill):
        self._skill = skill

    def __getattr__(self, name):
        if name == "robot_effect":
            raise AttributeError(name)
        return getattr(self._skill, name)


def test_reference_horizon_settling_and_final_gripper():
    import copy

    from tptorch.control.reference import expected_horizon

    skill, robot0, objects = _trained_grasp()
    K = skill.n_components
    T0 = expected_horizon(skill, 50.0)
    # an explicit horizon is the HSMM part's length; 0.5 s of settling (25 steps) follows
    for H in (T0 + 17, max(K, T0 - 9)):
        ref = reference_trajectory(skill, robot0, objects, horizon=H)
        assert ref.states.shape[0] == H + 25
        assert int((ref.state_sequence == K).sum()) == 25 and int(ref.state_sequence[H - 1]) == K - 1
    # no settling without the effect model, or with settle_s = 0
    for s, kw in ((_WithoutEffect(skill), {}), (skill, {"settle_s": 0.0})):
        ref = reference_trajectory(s, robot0, objects, **kw)
        assert ref.states.shape[0] == T0 and int(ref.state_sequence.max()) == K - 1
    # the settling pulls the gripper to the skill's final opening with the last component's
    # gripper precision: move that opening and the reference's end follows it
    moved = copy.deepcopy(skill)
    moved.final_gripper = skill.final_gripper + 0.02
    a = reference_trajectory(skill, robot0, objects).states[-1, 7]
    b = reference_trajectory(moved, robot0, objects).states[-1, 7]
    assert abs(float(b - a) - 0.02) < 2e-3, (float(a), float(b))
