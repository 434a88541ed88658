"""Reference trajectories of a learned skill in a new scene (Algorithm 1, lines 9–10).

1. The skill's components are mapped to the world with the frames of the observed scene and
   multiplied over frames (:meth:`tptorch.skill.Skill.world_components`).
2. The most likely HSMM state sequence for the skill's expected duration (the sum of the states'
   mean durations, at 50 Hz) comes from an observation-free explicit-duration Viterbi that must
   end in the last state.
3. Linear-quadratic tracking of that sequence of Gaussians: a double integrator in the tangent
   space of the robot manifold R^3 × S^3 × R at the start state ξ_0 (component means by the log
   map, precisions by parallel transport), tracking cost = each step's component precision,
   a small control cost, and the start state pinned. The solution is mapped back with exp; its
   velocities are the velocity feed-forward.

The tangent space at ξ_0 is one chart for the whole motion: accurate while the hand turns by well
under π during a skill, which holds for every demonstrated skill here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping, Optional

import torch
from torch import Tensor

from ..manifolds import ROBOT
from .lqt import double_integrator, lqt


@dataclass
class Reference:
    """``states (T, 8)``, ``velocities (T, 7)`` (tangent, world frame), ``state_sequence (T,)``
    (HSMM states; the value K marks the final settling towards the effect model's end pose),
    the world means ``(K[+1], 8)`` it tracked, and ``rate_hz``."""

    states: Tensor
    velocities: Tensor
    state_sequence: Tensor
    component_means: Tensor
    rate_hz: float

    @property
    def duration_s(self) -> float:
        return self.states.shape[0] / self.rate_hz


def expected_horizon(skill, rate_hz: float = 50.0, scale: float = 1.0) -> int:
    """Sum of the states' mean durations (steps at ``rate_hz``), at least one step per state."""
    d = skill.dynamics.duration_mean.clamp_min(1.0)
    return int(round(float(d.sum()) * scale))


def keep_above(z: Tensor, low: Tensor, rate_hz: float = 50.0, approach_s: float = 0.25) -> Tensor:
    """Heights ``z (T,)`` raised to the floor ``low (T,)``, with descents braked towards it.

    Output ``z'_0 = max(z_0, low_0)`` and ``z'_t = max(z_t, low_t, min(z'_{t-1}, low_t + k (z'_{t-1} - low_t)))``
    with ``k = exp(-1 / (rate_hz approach_s))``: rising or level stretches are kept as they are
    (where above the floor), a descent sinks per step by at most the fraction ``1 - k`` of its
    height above the floor, i.e. it approaches the floor no faster than an exponential of time
    constant ``approach_s`` (``approach_s = 0``: plain clamping)."""
    if approach_s < 0:
        raise ValueError(f"floor_approach_s: expected a time constant >= 0 s, got {approach_s}")
    keep = math.exp(-1.0 / (rate_hz * approach_s)) if approach_s > 0 else 0.0
    z_in, lows = z.tolist(), low.tolist()
    out = [max(z_in[0], lows[0])]
    for t in range(1, len(z_in)):
        prev = out[-1]
        braked = lows[t] + (prev - lows[t]) * keep if prev > lows[t] else lows[t]
        out.append(max(z_in[t], min(prev, braked), lows[t]))
    return torch.tensor(out, dtype=z.dtype)


def reference_trajectory(
    skill,
    robot: Tensor,
    objects: Mapping[str, Tensor],
    free: Optional[Mapping[str, Tensor]] = None,
    *,
    rate_hz: float = 50.0,
    horizon: Optional[int] = None,
    control_cost: float = 1e-5,
    velocity_cost: float = 1e-3,
    settle_s: float = 0.5,
    floor: Optional[Callable[[Tensor], Tensor]] = None,
    floor_approach_s: float = 0.25,
) -> Reference:
    """The skill's reference in the scene ``robot (8,)``, ``objects {name: (7,)}``, ``free {name: (7,)}``.

    ``control_cost`` weighs accelerations (tangent units per s², squared) against the components'
    precisions; ``velocity_cost`` pulls the last state to rest. The last component's mean is the
    average of the final motion segment (e.g. the middle of a lift), so the reference continues
    for ``settle_s`` towards where the demonstrations ended: the skill's robot-effect Gaussian
    in this scene (when the skill has one).

    ``floor`` keeps the reference above the surfaces that support objects: called with the
    (T, 8) reference states it returns the lowest allowed TCP height (T,) of each (the robot
    harness knows the hand's geometry and the surfaces, e.g.
    :meth:`tptorch.sim.SimEnv.reference_floor`); states below it are raised to it, and a descent
    towards it is braked: per step the reference may sink at most by the fraction
    ``1 - exp(-dt / floor_approach_s)`` of its height above the floor (at most height /
    ``floor_approach_s`` m/s), so a compliant controller arriving at a grasp just above a surface
    does not overshoot into it. The vertical velocity is re-derived from the new heights. Why: a
    skill learned from demonstrations that never touch a surface can still place a component's
    mean below it (a product of frames far from the demonstrated scenes), or switch to a grasp
    component at speed; tracking either with a stiff controller presses the fingers into the table.
    """
    robot = torch.as_tensor(robot, dtype=torch.float64)
    objects = {k: torch.as_tensor(v, dtype=torch.float64)[None] for k, v in objects.items()}
    free = {k: torch.as_tensor(v, dtype=torch.float64)[None] for k, v in (free or {}).items()}
    with torch.no_grad():
        world = skill.world_components(robot[None], objects, free)  # batch (1, K)
        means, precisions = world.mean[0], world.precision[0]  # (K, 8), (K, 7, 7)
        K = means.shape[0]
        T = expected_horizon(skill, rate_hz) if horizon is None else int(horizon)
        T = max(T, K)
        states = skill.trajectory.most_likely_states(T, final_state=K - 1)
        if bool((states < 0).any()):
            raise ValueError(f"horizon: no state sequence of {T} steps reaches the last state of skill {skill.name!r}")
        n_settle = int(round(settle_s * rate_hz)) if hasattr(skill, "robot_effect") else 0
        if n_settle > 0:
            # One more "component": the final pose (effect model) with the last gripper value.
            frames = skill.frames(robot[None], objects, free, validate=False)
            end = skill.robot_effect.world("robot", frames)
            end_mean = torch.cat([end.mean[0], skill.final_gripper.reshape(1)])
            end_prec = precisions[-1].clone()
            end_prec[:6, :6] = end.precision[0]
            end_prec[:6, 6] = 0.0
            end_prec[6, :6] = 0.0
            means = torch.cat([means, end_mean[None]])
            precisions = torch.cat([precisions, end_prec[None]])
            states = torch.cat([states, torch.full((n_settle,), K, dtype=states.dtype)])
            T = T + n_settle
            K = K + 1
    x0 = robot
    # Tangent chart at the start: targets and precisions of every step's component.
    targets = ROBOT.log(x0.expand(K, 8), means)  # (K, 7)
    prec = ROBOT.transport_bilinear(means, x0.expand(K, 8), precisions)  # (K, 7, 7)
    D = ROBOT.dim
    A, B = double_integrator(D, 1.0 / rate_hz)
    Q = torch.zeros(T, 2 * D, 2 * D, dtype=torch.float64)
    Q[:, :D, :D] = prec[states]
    Q[-1, D:, D:] = velocity_cost * torch.eye(D, dtype=torch.float64) * prec[states[-1]].diagonal().mean()
    z_target = torch.zeros(T, 2 * D, dtype=torch.float64)
    z_target[:, :D] = targets[states]
    R = control_cost * torch.eye(D, dtype=torch.float64) * prec.diagonal(dim1=-2, dim2=-1).mean()
    z, _ = lqt(A, B, Q, z_target, R, torch.zeros(2 * D, dtype=torch.float64))
    xs = ROBOT.exp(x0.expand(T, 8), z[:, :D])
    # canonical quaternion hemisphere, continuous along the path
    q = xs[:, 3:7]
    sign = torch.where((q[1:] * q[:-1]).sum(-1) < 0, -1.0, 1.0)
    sign = torch.cat([torch.ones(1, dtype=q.dtype), torch.cumprod(sign, 0)])
    xs = torch.cat([xs[:, :3], q * sign[:, None], xs[:, 7:]], -1)
    vel = z[:, D:]
    if floor is not None:
        low = torch.as_tensor(floor(xs), dtype=xs.dtype).reshape(-1)
        if low.shape[0] != xs.shape[0]:
            raise ValueError(f"floor: expected {xs.shape[0]} heights (one per reference state), got {tuple(low.shape)}")
        z_new = keep_above(xs[:, 2], low, rate_hz, floor_approach_s)
        if bool((z_new != xs[:, 2]).any()):
            xs = xs.clone()
            xs[:, 2] = z_new
            vel = vel.clone()
            vel[:, 2] = torch.gradient(xs[:, 2], spacing=1.0 / rate_hz)[0]
    return Reference(xs, vel, states, means, rate_hz)
