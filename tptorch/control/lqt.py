"""Finite-horizon linear-quadratic tracking (LQT) by a backward Riccati recursion.

Minimises  Σ_{t=0}^{T-1} (z_t − z̄_t)ᵀ Q_t (z_t − z̄_t) + Σ_{t=0}^{T-2} u_tᵀ R u_t
subject to z_{t+1} = A z_t + B u_t from a given z_0. With the value function
V_t(z) = zᵀ P_t z − 2 zᵀ p_t + const:

    K_t = (R + Bᵀ P_{t+1} B)⁻¹ Bᵀ P_{t+1} A
    P_t = Q_t + Aᵀ P_{t+1} (A − B K_t),        p_t = Q_t z̄_t + (A − B K_t)ᵀ p_{t+1}
    u_t = −K_t z_t + (R + Bᵀ P_{t+1} B)⁻¹ Bᵀ p_{t+1}.
"""

from __future__ import annotations

import torch
from torch import Tensor


def double_integrator(dim: int, dt: float, dtype=torch.float64) -> tuple[Tensor, Tensor]:
    """``A (2d, 2d)``, ``B (2d, d)`` of a discrete double integrator: state (x, ẋ), input ẍ."""
    I = torch.eye(dim, dtype=dtype)
    Z = torch.zeros(dim, dim, dtype=dtype)
    A = torch.cat([torch.cat([I, dt * I], 1), torch.cat([Z, I], 1)], 0)
    B = torch.cat([0.5 * dt * dt * I, dt * I], 0)
    return A, B


def lqt(A: Tensor, B: Tensor, Q: Tensor, targets: Tensor, R: Tensor, z0: Tensor) -> tuple[Tensor, Tensor]:
    """Optimal states ``(T, n)`` and inputs ``(T-1, m)`` of the LQT problem above.

    ``Q (T, n, n)`` positive semi-definite, ``targets (T, n)``, ``R (m, m)`` positive definite,
    ``z0 (n,)``.
    """
    T, n = targets.shape
    if Q.shape != (T, n, n):
        raise ValueError(f"Q: expected shape ({T}, {n}, {n}), got {tuple(Q.shape)}")
    P = Q[-1]
    p = Q[-1] @ targets[-1]
    gains, offsets = [None] * (T - 1), [None] * (T - 1)
    for t in range(T - 2, -1, -1):
        S = R + B.T @ P @ B
        K = torch.linalg.solve(S, B.T @ P @ A)
        k = torch.linalg.solve(S, B.T @ p)
        gains[t], offsets[t] = K, k
        Acl = A - B @ K
        P = Q[t] + A.T @ P @ Acl
        P = 0.5 * (P + P.T)
        p = Q[t] @ targets[t] + Acl.T @ p
    z = [z0]
    u = []
    for t in range(T - 1):
        ut = -gains[t] @ z[-1] + offsets[t]
        u.append(ut)
        z.append(A @ z[-1] + B @ ut)
    return torch.stack(z), torch.stack(u) if u else z0.new_zeros(0, B.shape[1])
