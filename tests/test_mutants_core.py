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


# -- planning/task.py ---------------------------------------------------------------------------

def test_task_from_dict_reads_every_field_and_the_defaults():
    from tptorch.planning.task import Task, load_task

    t = Task.from_dict({"sequence": ["a", "b"]}, source="here")
    assert (t.name, t.sequence, t.alternatives, t.transitions, t.c_min, t.alpha) == \
        ("here", ("a", "b"), (), (), -10.0, 10.0)
    t = Task.from_dict({"name": "n", "sequence": ("a",), "alternatives": [["b", "c"], ["d"]],
                        "transitions": [["e", "f"]], "decision": {"c_min": "-3.5", "alpha": 2},
                        "description": "ignored"})
    assert (t.name, t.sequence, t.alternatives, t.transitions) == ("n", ("a",), (("b", "c"), ("d",)), (("e", "f"),))
    assert (t.c_min, t.alpha) == (-3.5, 2.0) and isinstance(t.alpha, float)
    assert t.skill_names() == {"a", "b", "c", "d", "e", "f"}
    t.check_skills(["a", "b", "c", "d", "e", "f", "g"])
    with pytest.raises(ValueError, match=r"unknown skill\(s\) \['e', 'f'\]"):
        t.check_skills(["a", "b", "c", "d"])
    # the shipped task files: the paper's a_1 / a'_1 and the insertion macro
    t1 = load_task("configs/tasks/task1.yaml")
    assert (t1.name, t1.sequence) == ("task1", ("grasp_top", "drop"))
    assert t1.alternatives == (("grasp_top", "translate", "grasp_top", "drop"),)
    assert t1.transitions == (("grasp_top", "translate"),) and (t1.c_min, t1.alpha) == (-10.0, 10.0)


@pytest.mark.parametrize("d, field", [
    ([], "expected a mapping"),
    ({"sequence": ["a"], "extra": 1}, "unknown key"),
    ({"name": "x"}, "missing 'sequence'"),
    ({"sequence": ["a"], "decision": [1]}, "decision: expected a mapping"),
    ({"sequence": ["a"], "decision": {"beta": 1}}, "decision: unknown key"),
    ({"sequence": ["a"], "decision": {"alpha": 0}}, "decision.alpha"),
    ({"sequence": ["a"], "decision": {"alpha": -1}}, "decision.alpha"),
    ({"sequence": ["a"], "decision": {"c_min": "nan"}}, "decision.c_min"),
    ({"sequence": ["a"], "alternatives": "ab"}, "alternatives: expected a list"),
    ({"sequence": ["a"], "transitions": {"a": 1}}, "transitions: expected a list"),
    ({"sequence": "ab"}, "t.sequence: expected a non-empty list"),
    ({"sequence": []}, "t.sequence: expected a non-empty list"),
    ({"sequence": ["a", ""]}, "t.sequence: expected skill names"),
    ({"sequence": ["a", 3]}, "t.sequence: expected skill names"),
    ({"sequence": ["a"], "alternatives": [["a"], []]}, r"t.alternatives\[1\]"),
    ({"sequence": ["a"], "transitions": [[1]]}, r"t.transitions\[0\]"),
])
def test_task_from_dict_rejects_bad_fields_by_name(d, field):
    from tptorch.planning.task import Task

    with pytest.raises(ValueError, match=field):
        Task.from_dict(d, source="t")


# -- control/reference.py: keep_above ---------------------------------------------------------

def test_keep_above_clamps_without_braking_and_brakes_exponentially():
    from tptorch.control.reference import keep_above

    z = torch.tensor([0.3, -0.2, 0.1, 0.5, -1.0], dtype=torch.float64)
    low = torch.tensor([0.0, 0.0, 0.2, 0.1, 0.0], dtype=torch.float64)
    torch.testing.assert_close(keep_above(z, low, approach_s=0.0), torch.maximum(z, low), rtol=0, atol=0)
    # A drop from 1 m to far below a floor at 0.25 m: the height above the floor decays as
    # k^t with k = exp(-dt / approach_s), dt = 1 / rate.
    rate, tau, T = 40.0, 0.1, 30
    z = torch.cat([torch.ones(1), torch.full((T - 1,), -5.0)]).double()
    low = torch.full((T,), 0.25, dtype=torch.float64)
    out = keep_above(z, low, rate_hz=rate, approach_s=tau)
    k = np.exp(-1.0 / (rate * tau))
    np.testing.assert_allclose(out.numpy(), 0.25 + 0.75 * k ** np.arange(T), rtol=1e-13)
    assert out.dtype == torch.float64
    # rising or level stretches above the floor are kept as they are; a first value below the
    # floor is raised to it
    z = torch.tensor([-1.0, 0.5, 0.6, 0.6, 0.9], dtype=torch.float64)
    out = keep_above(z, torch.zeros(5, dtype=torch.float64), approach_s=0.25)
    torch.testing.assert_close(out, torch.tensor([0.0, 0.5, 0.6, 0.6, 0.9], dtype=torch.float64), rtol=0, atol=0)
    # float32 stays float32
    assert keep_above(z.float(), torch.zeros(5), approach_s=0.25).dtype == torch.float32
    with pytest.raises(ValueError, match="floor_approach_s"):
        keep_above(z, torch.zeros(5), approach_s=-0.1)


def test_expected_horizon_sums_the_mean_durations_at_least_one_step_each():
    from types import SimpleNamespace

    from tptorch.control.reference import expected_horizon

    skill = SimpleNamespace(dynamics=SimpleNamespace(duration_mean=torch.tensor([0.2, 3.4, 10.0], dtype=torch.float64)))
    assert expected_horizon(skill) == 14           # 1 + 3.4 + 10 = 14.4
    assert expected_horizon(skill, scale=1.5) == 22  # 21.6
    assert expected_horizon(skill, scale=0.1) == 1   # 1.44
