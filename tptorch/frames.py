"""Task parameters: coordinate frames built from poses, or affine maps of R^n.

Two kinds of frame, with the same interface (``apply``, ``apply_inverse``, ``apply_gaussian``,
``apply_inverse_gaussian``, ``inverse``, ``compose``, batching):

- :class:`Frame` — a rigid frame of 3-D space, acting on points, quaternions, poses and robot
  states (below);
- :class:`LinearFrame` (``Frame.from_matrix(A, b)``) — ``x ↦ A x + b`` on R^n for any n, A
  invertible: a 2-D rigid frame, a frame with time as an extra untouched coordinate
  (``A = blockdiag(1, R)``, ``b = (0, t)``), a scaling. It acts on ``Euclidean(n)`` data only;
  ``Σ ↦ A Σ Aᵀ``.

A frame applied to data of the wrong manifold raises an error naming the frame and the data.

A :class:`Frame` with position ``t (..., 3)`` and orientation ``a (..., 4)`` (unit quaternion,
w-x-y-z) maps local coordinates to the world:

- a point ``p`` to ``R(a) p + t``;
- a pose ``(p, q)`` to ``(R(a) p + t, a ⊗ q)``;
- a robot state ``(p, q, g)`` likewise, the gripper opening ``g`` untouched;
- a Gaussian by mapping its mean and rotating its covariance: tangent vectors of positions and of
  orientations (world-frame rotation vectors, see :mod:`tptorch.manifolds.quaternion`) both turn
  by ``R(a)``, so ``Σ ↦ A Σ Aᵀ`` with ``A = blockdiag(R, R[, 1])``. A frame only rotates a
  Gaussian, so its precision is rotated too instead of being re-factorised.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from .gaussian import Gaussian
from .manifolds import Euclidean, Manifold, Product, UnitQuaternion
from .manifolds.base import broadcast_shapes, check_trailing
from .manifolds.quaternion import quat_conjugate, quat_multiply, quat_to_matrix
from .settings import NUMERICS

_POSE_SIZES = {3: "point", 4: "quaternion", 7: "pose", 8: "robot state"}


class Frame:
    """A batch of rigid frames. ``position (..., 3)``, ``rotation (..., 4)`` (unit, w-x-y-z)."""

    def __init__(self, position: Tensor, rotation: Tensor, *, validate: bool = True):
        if validate:
            check_trailing(position, 3, "position", "frame origins")
            if not bool(torch.isfinite(position).all()):
                raise ValueError("position: contains NaN or inf")
            UnitQuaternion().check_point(rotation, "rotation")
        self.position = position
        self.rotation = rotation
        self._matrix: Optional[Tensor] = None
        self._batch_shape: Optional[torch.Size] = None

    @classmethod
    def from_pose(cls, pose: Tensor, *, validate: bool = True) -> "Frame":
        """The frame attached to a pose ``(..., 7)`` (position, quaternion w-x-y-z)."""
        if validate:
            check_trailing(pose, 7, "pose", "poses (x, y, z, qw, qx, qy, qz)")
        return cls(pose[..., :3], pose[..., 3:7], validate=validate)

    @classmethod
    def identity(cls, batch_shape=(), dtype=torch.float64, device=None) -> "Frame":
        p = torch.zeros(*batch_shape, 3, dtype=dtype, device=device)
        q = torch.zeros(*batch_shape, 4, dtype=dtype, device=device)
        q[..., 0] = 1.0
        return cls(p, q, validate=False)

    @property
    def batch_shape(self) -> torch.Size:
        if self._batch_shape is None:
            self._batch_shape = broadcast_shapes(self.position.shape[:-1], self.rotation.shape[:-1])
        return self._batch_shape

    @property
    def rotation_matrix(self) -> Tensor:
        """``R(a)``, ``(..., 3, 3)`` (cached)."""
        if self._matrix is None:
            self._matrix = quat_to_matrix(self.rotation)
        return self._matrix

    def to_pose(self) -> Tensor:
        """The frame as a pose ``(..., 7)``."""
        p, q = torch.broadcast_tensors(self.position[..., :1], self.rotation[..., :1])
        b = p.shape[:-1]
        return torch.cat([self.position.expand(*b, 3), self.rotation.expand(*b, 4)], -1)

    def __getitem__(self, index) -> "Frame":
        b = self.batch_shape
        return Frame(self.position.expand(*b, 3)[index], self.rotation.expand(*b, 4)[index], validate=False)

    def __repr__(self) -> str:
        return f"Frame(batch_shape={tuple(self.batch_shape)})"

    # -- algebra ------------------------------------------------------------------------------
    def inverse(self) -> "Frame":
        """The frame mapping world coordinates to this frame's local ones."""
        inv = quat_conjugate(self.rotation)
        t = -(self.rotation_matrix.transpose(-1, -2) @ self.position.unsqueeze(-1)).squeeze(-1)
        return Frame(t, inv, validate=False)

    def compose(self, other: "Frame") -> "Frame":
        """``self ∘ other``: first ``other``'s local-to-parent map, then this one's."""
        t = (self.rotation_matrix @ other.position.unsqueeze(-1)).squeeze(-1) + self.position
        return Frame(t, quat_multiply(self.rotation, other.rotation), validate=False)

    __matmul__ = compose

    # -- acting on points, poses and states ---------------------------------------------------
    def apply_points(self, p: Tensor) -> Tensor:
        """Local points ``(..., 3)`` → world points."""
        return (self.rotation_matrix @ p.unsqueeze(-1)).squeeze(-1) + self.position

    def apply(self, x: Tensor, manifold: Optional[Manifold] = None) -> Tensor:
        """Local coordinates → world, for points (3), quaternions (4), poses (7), robot states (8).

        ``manifold`` (optional) names what ``x`` is; a manifold a pose frame cannot act on (e.g.
        ``Euclidean(2)`` or ``Euclidean(4)``) raises. Without it the trailing size decides, and a
        4-vector must be a unit quaternion: (x, y, vx, vy) data raise instead of being rotated as
        one (use :meth:`Frame.from_matrix` for R^n).
        """
        n = x.shape[-1]
        if manifold is not None:
            _check_pose_manifold(self, manifold)
            check_trailing(x, manifold.ambient_dim, "x", f"points of {manifold}")
        if n not in _POSE_SIZES:
            raise ValueError(
                f"x: a pose {self!r} acts on trailing size 3 (point), 4 (quaternion), 7 (pose) or 8 "
                f"(robot state), got shape {tuple(x.shape)}; for R^n data use Frame.from_matrix(A, b)"
            )
        if n == 4 and manifold is None:
            dev = float((x.norm(dim=-1) - 1).abs().amax()) if x.numel() else 0.0
            if dev > NUMERICS.quaternion_tolerance:
                raise ValueError(
                    f"x: a pose {self!r} treats 4-vectors as unit quaternions (S^3), but |x| deviates from 1 "
                    f"by {dev:.3g}; for data on Euclidean(4) use Frame.from_matrix(A, b)"
                )
        if n == 3:
            return self.apply_points(x)
        if n == 4:
            return quat_multiply(self.rotation, x)
        pos = self.apply_points(x[..., :3])
        quat = quat_multiply(self.rotation, x[..., 3:7])
        parts = [pos, quat]
        if n == 8:
            parts.append(x[..., 7:].expand(*pos.shape[:-1], 1))
        return torch.cat(parts, -1)

    def apply_inverse(self, x: Tensor, manifold: Optional[Manifold] = None) -> Tensor:
        """World coordinates → this frame's local coordinates (inverse of :meth:`apply`)."""
        return self.inverse().apply(x, manifold)

    @classmethod
    def from_matrix(cls, A: Tensor, b: Optional[Tensor] = None, *, validate: bool = True) -> "LinearFrame":
        """The affine frame ``x ↦ A x + b`` of R^n: ``A (..., n, n)`` invertible, ``b (..., n)``
        (default 0). See :class:`LinearFrame`."""
        return LinearFrame(A, b, validate=validate)

    def unsqueeze(self, dim: int = -1) -> "Frame":
        """The same frames with a batch dimension of size 1 inserted at ``dim`` (< 0 counts from
        the end of the batch shape), e.g. to broadcast against a batch of K components."""
        b = self.batch_shape
        d = dim if dim >= 0 else len(b) + 1 + dim
        return Frame(self.position.expand(*b, 3).unsqueeze(d), self.rotation.expand(*b, 4).unsqueeze(d),
                     validate=False)

    def tangent_map(self, manifold: Manifold) -> Tensor:
        """The linear map of tangent vectors of ``manifold`` under this frame, ``(..., D, D)``.

        Positions (the first ``Euclidean(3)`` factor) and orientations rotate by ``R``; other
        Euclidean factors (the gripper) are left alone.
        """
        R = self.rotation_matrix
        D = manifold.dim
        A = torch.eye(D, dtype=R.dtype, device=R.device).expand(*R.shape[:-2], D, D).clone()
        for s in _rotated_starts(manifold).tolist():
            A[..., s : s + 3, s : s + 3] = R
        return A

    def apply_gaussian(self, g: Gaussian) -> Gaussian:
        """A Gaussian in local coordinates → the same Gaussian in the world."""
        # Rotate the precision when it is known or cheap to get (a local model seen from more
        # frames than it has entries): products and densities need only the precision, and the
        # covariance stays lazy. Otherwise rotate the covariance.
        use_cov = _maps_covariance(self, g)
        fast = self._apply_gaussian_compiled(g, g._cov if use_cov else g.precision, use_cov)
        if fast is not None:
            return fast
        mean = self.apply(g.mean, g.manifold)  # raises unless a pose frame can act on g.manifold
        if use_cov:
            return Gaussian(g.manifold, mean, self._rotate(g.manifold, g._cov, g.batch_shape), validate=False)
        precision = self._rotate(g.manifold, g.precision, g.batch_shape)
        return Gaussian(g.manifold, mean, None, precision=precision, validate=False)

    def _apply_gaussian_compiled(self, g: Gaussian, X: Tensor, is_cov: bool) -> Optional[Gaussian]:
        """:meth:`apply_gaussian` on poses and robot states by one compiled call
        (:func:`tptorch._kernels.frame_gaussians`: the mean and the matrix ``X``, covariance or
        precision, together), or None where the kernels do not apply (another manifold, autograd,
        not float64 on the CPU). On a single scene the torch path's three dozen small tensor
        operations, not arithmetic, were its cost."""
        from . import _kernels

        if not g.manifold.pose_layout or not _kernels.usable(g.mean, X, self.position, self.rotation):
            return None
        out_batch = broadcast_shapes(g.batch_shape, self.batch_shape)
        mean = torch.empty(*out_batch, g.manifold.ambient_dim, dtype=torch.float64)
        matrix = torch.empty(*out_batch, g.manifold.dim, g.manifold.dim, dtype=torch.float64)
        self._map_into(g, X, mean, matrix)
        if is_cov:
            return Gaussian(g.manifold, mean, matrix, validate=False)
        return Gaussian(g.manifold, mean, None, precision=matrix, validate=False)

    def _map_into(self, g: Gaussian, X: Tensor, mean: Tensor, matrix: Tensor) -> None:
        """The compiled map of :meth:`_apply_gaussian_compiled`, written into the contiguous
        ``mean (*batch, A)`` and ``matrix (*batch, D, D)``, whose batch the frame's and the
        Gaussian's broadcast to."""
        from . import _kernels

        A, D = g.manifold.ambient_dim, g.manifold.dim
        out_batch = mean.shape[:-1]
        n = out_batch.numel()

        def flat(t: Tensor, trailing: int):
            """(rows of ``t`` as a numpy array, each output entry's row)."""
            k = t.dim() - trailing
            rows = t.detach().contiguous().numpy().reshape(-1, *t.shape[k:])
            return rows, _kernels.broadcast_index(t.shape[:k], out_batch, rows.shape[0])

        position, t_index = flat(self.position, 1)
        rotation, q_index = flat(self.rotation, 1)
        x, x_index = flat(g.mean, 1)
        P, p_index = flat(X, 2)
        _kernels.frame_gaussians(position, t_index, rotation, q_index, x, x_index, P, p_index,
                                 _rotated_starts(g.manifold), mean.view(n, A).numpy(),
                                 matrix.view(n, D, D).numpy())

    def _rotate(self, manifold: Manifold, X: Tensor, batch) -> Tensor:
        """``A X Aᵀ`` for matrices ``X (..., D, D)`` of a Gaussian of batch shape ``batch``."""
        from . import _kernels

        R = self.rotation_matrix
        if _kernels.usable(X, R):
            D = X.shape[-1]
            out_batch = broadcast_shapes(batch, self.batch_shape)
            X = X.expand(*batch, D, D)
            R = R.expand(*self.batch_shape, 3, 3)
            x_index = torch.arange(batch.numel()).reshape(batch).expand(out_batch).reshape(-1)
            r_index = torch.arange(self.batch_shape.numel()).reshape(self.batch_shape).expand(out_batch).reshape(-1)
            out = torch.empty(*out_batch, D, D, dtype=X.dtype)
            _kernels.rotate_matrices(X.reshape(-1, D, D).contiguous().numpy(), x_index.numpy(),
                                     R.reshape(-1, 3, 3).contiguous().numpy(), r_index.numpy(),
                                     _rotated_starts(manifold), out.reshape(-1, D, D).numpy())
            return out
        A = self.tangent_map(manifold)
        return A @ X @ A.transpose(-1, -2)

    def apply_inverse_gaussian(self, g: Gaussian) -> Gaussian:
        """A Gaussian in world coordinates → the same Gaussian in this frame's coordinates."""
        return self.inverse().apply_gaussian(g)


def mapped_product(pairs, *, iterations: Optional[int] = None) -> Gaussian:
    """The product of local Gaussians, each mapped to the world by its frame:
    ``product(*(frame.apply_gaussian(g) for frame, g in pairs), iterations=iterations)``, as a
    TP-GMM component or a precondition's target is placed in a scene (``pairs``: a sequence of
    (:class:`Frame`, :class:`~tptorch.gaussian.Gaussian`)).

    Where the compiled kernels serve every factor (poses or robot states, float64 on the CPU, no
    autograd) and :meth:`Frame.apply_gaussian` would map each precision (not a covariance), the
    frames write the mapped means and precisions straight into the product's stacked input; no
    factor tensors are built and stacked, and the result is the same to the bit."""
    from . import _kernels
    from .gaussian import _compiled_product, product

    pairs = list(pairs)
    if len(pairs) >= 2:
        M = pairs[0][1].manifold
        fused = M.pose_layout and all(
            type(f) is Frame and g.manifold is M and not _maps_covariance(f, g) for f, g in pairs)
        if fused and _kernels.usable(*[t for f, g in pairs for t in (g.mean, g.precision, f.position, f.rotation)]):
            batch = broadcast_shapes(*[b for f, g in pairs for b in (g.batch_shape, f.batch_shape)])
            means = torch.empty(len(pairs), *batch, M.ambient_dim, dtype=torch.float64)
            precisions = torch.empty(len(pairs), *batch, M.dim, M.dim, dtype=torch.float64)
            for p, (f, g) in enumerate(pairs):
                f._map_into(g, g.precision, means[p], precisions[p])
            return _compiled_product(M, M.kernel_layout[:4], means, precisions, batch, iterations, None, None)
    return product(*[f.apply_gaussian(g) for f, g in pairs], iterations=iterations)


def _maps_covariance(frame: "Frame", g: Gaussian) -> bool:
    """Whether :meth:`Frame.apply_gaussian` maps ``g``'s covariance rather than its precision."""
    return g._precision is None and g._cov is not None and g.batch_shape.numel() >= frame.batch_shape.numel()


def _check_pose_manifold(frame: "Frame", manifold: Manifold) -> None:
    """Raise unless a pose frame can act on ``manifold`` (R^3, S^3, R^3 × S^3 [× R^n])."""
    try:
        _rotated_starts(manifold)
    except ValueError:
        raise ValueError(
            f"manifold: a pose {frame!r} (rigid frame of 3-D space) cannot act on data on {manifold}; it acts on "
            f"Euclidean(3), S^3, poses and robot states. For R^n data use Frame.from_matrix(A, b)"
        ) from None


def _rotated_starts(manifold: Manifold):
    """Tangent offsets of the 3 × 3 blocks a frame rotates (see :meth:`Frame.tangent_map`)."""
    import numpy as np

    key = repr(manifold)
    if key not in _STARTS:
        if isinstance(manifold, UnitQuaternion) or (isinstance(manifold, Euclidean) and manifold.dim == 3):
            starts = [0]
        elif isinstance(manifold, Product):
            starts, seen_position, t = [], False, 0
            for f in manifold.factors:
                if isinstance(f, UnitQuaternion) or (isinstance(f, Euclidean) and f.dim == 3 and not seen_position):
                    starts.append(t)
                    seen_position = seen_position or isinstance(f, Euclidean)
                elif not isinstance(f, Euclidean):
                    raise ValueError(f"manifold: a Frame cannot act on factor {f} of {manifold}")
                t += f.dim
        else:
            raise ValueError(f"manifold: a Frame acts on poses/robot states (R^3 × S^3 [× R^n]), not on {manifold}")
        _STARTS[key] = np.asarray(starts, dtype=np.int64)
    return _STARTS[key]


_STARTS: dict = {}


class LinearFrame(Frame):
    """A batch of affine frames of R^n: local ``x`` ↦ world ``A x + b``.

    ``A (..., n, n)`` invertible (any n ≥ 1; a rotation for a rigid frame, any invertible matrix
    otherwise), ``b (..., n)``; the batch shapes broadcast. Acts on points ``(..., n)`` of
    ``Euclidean(n)`` and on Gaussians on ``Euclidean(n)`` (mean ``A μ + b``, covariance
    ``A Σ Aᵀ``, precision ``A⁻ᵀ Λ A⁻¹``). Build with :meth:`Frame.from_matrix` or
    :meth:`LinearFrame.rigid_2d`.
    """

    def __init__(self, A: Tensor, b: Optional[Tensor] = None, *, validate: bool = True):
        if validate:
            if not isinstance(A, Tensor) or A.dim() < 2 or A.shape[-1] != A.shape[-2]:
                raise ValueError(f"A: expected a square matrix (..., n, n), got "
                                 f"{tuple(A.shape) if isinstance(A, Tensor) else type(A).__name__}")
            if not bool(torch.isfinite(A).all()):
                raise ValueError("A: contains NaN or inf")
        n = A.shape[-1]
        if b is None:
            b = A.new_zeros(*A.shape[:-2], n)
        if validate:
            check_trailing(b, n, "b", f"offsets of a frame of R^{n} (A is {n} x {n})")
            if not bool(torch.isfinite(b).all()):
                raise ValueError("b: contains NaN or inf")
            try:
                broadcast_shapes(A.shape[:-2], b.shape[:-1])
            except RuntimeError:
                raise ValueError(f"A {tuple(A.shape)} and b {tuple(b.shape)}: batch shapes do not broadcast") from None
            sv = torch.linalg.svdvals(A)
            if bool((sv[..., -1] <= 1e-12 * sv[..., 0].clamp_min(1e-300)).any()):
                raise ValueError("A: must be invertible (a singular value is ~0); a frame maps local "
                                 "coordinates one-to-one to the world")
        self.A = A
        self.b = b
        self._inv: Optional[Tensor] = None
        self._batch_shape = None
        self._matrix = None

    @classmethod
    def rigid_2d(cls, angle, translation) -> "LinearFrame":
        """Planar rigid frames: rotation by ``angle (...)`` (radians), origin at ``translation (..., 2)``."""
        angle = torch.as_tensor(angle, dtype=torch.float64)
        c, s = torch.cos(angle), torch.sin(angle)
        R = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
        return cls(R, torch.as_tensor(translation, dtype=R.dtype))

    @classmethod
    def identity(cls, n: int = 3, batch_shape=(), dtype=torch.float64, device=None) -> "LinearFrame":
        A = torch.eye(n, dtype=dtype, device=device).expand(*batch_shape, n, n)
        return cls(A, torch.zeros(*batch_shape, n, dtype=dtype, device=device), validate=False)

    @property
    def dim(self) -> int:
        return int(self.A.shape[-1])

    @property
    def position(self) -> Tensor:
        """The frame origin in the world, ``b``."""
        return self.b

    @property
    def rotation(self):
        raise AttributeError("rotation: a LinearFrame has a matrix A (frame.A), not a quaternion")

    @property
    def batch_shape(self) -> torch.Size:
        if self._batch_shape is None:
            self._batch_shape = broadcast_shapes(self.A.shape[:-2], self.b.shape[:-1])
        return self._batch_shape

    @property
    def rotation_matrix(self) -> Tensor:
        return self.A

    @property
    def inverse_matrix(self) -> Tensor:
        """``A⁻¹`` (cached)."""
        if self._inv is None:
            self._inv = torch.linalg.inv(self.A)
        return self._inv

    def to_pose(self) -> Tensor:
        raise TypeError(f"to_pose: {self!r} is a frame of R^{self.dim}, not a 3-D pose; use frame.A and frame.b")

    def to_matrix(self) -> Tensor:
        """Homogeneous matrices ``(..., n+1, n+1)``."""
        b, n = self.batch_shape, self.dim
        M = torch.zeros(*b, n + 1, n + 1, dtype=self.A.dtype, device=self.A.device)
        M[..., :n, :n] = self.A
        M[..., :n, n] = self.b
        M[..., n, n] = 1.0
        return M

    def __getitem__(self, index) -> "LinearFrame":
        b, n = self.batch_shape, self.dim
        return LinearFrame(self.A.expand(*b, n, n)[index], self.b.expand(*b, n)[index], validate=False)

    def unsqueeze(self, dim: int = -1) -> "LinearFrame":
        b, n = self.batch_shape, self.dim
        d = dim if dim >= 0 else len(b) + 1 + dim
        return LinearFrame(self.A.expand(*b, n, n).unsqueeze(d), self.b.expand(*b, n).unsqueeze(d), validate=False)

    def __repr__(self) -> str:
        return f"LinearFrame(R^{self.dim}, batch_shape={tuple(self.batch_shape)})"

    # -- algebra ------------------------------------------------------------------------------
    def inverse(self) -> "LinearFrame":
        Ai = self.inverse_matrix
        out = LinearFrame(Ai, -(Ai @ self.b.unsqueeze(-1)).squeeze(-1), validate=False)
        out._inv = self.A
        return out

    def compose(self, other: "LinearFrame") -> "LinearFrame":
        """``self ∘ other``: first ``other``'s local-to-parent map, then this one's."""
        if not isinstance(other, LinearFrame) or other.dim != self.dim:
            raise ValueError(f"other: {self!r} composes with a LinearFrame of R^{self.dim}, got {other!r}")
        return LinearFrame(self.A @ other.A, (self.A @ other.b.unsqueeze(-1)).squeeze(-1) + self.b, validate=False)

    __matmul__ = compose

    # -- acting on points and Gaussians ---------------------------------------------------------
    def _check(self, manifold: Optional[Manifold], x: Optional[Tensor] = None) -> None:
        n = self.dim
        if manifold is not None and not (isinstance(manifold, Euclidean) and manifold.dim == n):
            raise ValueError(f"manifold: {self!r} acts on Euclidean({n}) data, not on {manifold}; "
                             f"build a frame of the data's dimension (or a pose Frame for 3-D poses)")
        if x is not None and (not isinstance(x, Tensor) or x.dim() < 1 or x.shape[-1] != n):
            raise ValueError(f"x: {self!r} maps points of Euclidean({n}) (trailing size {n}), got shape "
                             f"{tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__}")

    def apply_points(self, p: Tensor) -> Tensor:
        return (self.A @ p.unsqueeze(-1)).squeeze(-1) + self.b

    def apply(self, x: Tensor, manifold: Optional[Manifold] = None) -> Tensor:
        """Local points ``(..., n)`` → world points ``A x + b``."""
        self._check(manifold, x)
        return self.apply_points(x)

    def apply_inverse(self, x: Tensor, manifold: Optional[Manifold] = None) -> Tensor:
        """World points ``(..., n)`` → local ``A⁻¹ (x − b)``."""
        self._check(manifold, x)
        return (self.inverse_matrix @ (x - self.b).unsqueeze(-1)).squeeze(-1)

    def tangent_map(self, manifold: Manifold) -> Tensor:
        self._check(manifold)
        return self.A

    def apply_gaussian(self, g: Gaussian) -> Gaussian:
        """A Gaussian on Euclidean(n) in local coordinates → the same Gaussian in the world."""
        self._check(g.manifold)
        mean = self.apply_points(g.mean)
        if g._cov is not None:
            A = self.A
            return Gaussian(g.manifold, mean, A @ g._cov @ A.transpose(-1, -2), validate=False)
        Ai = self.inverse_matrix
        return Gaussian(g.manifold, mean, None, precision=Ai.transpose(-1, -2) @ g._precision @ Ai, validate=False)


def local_coordinates(frames, x: Tensor, manifold: Optional[Manifold] = None) -> Tensor:
    """World data ``x (N, A)`` seen from each of P frames → ``(N, P, A)``, the layout TP-GMMs fit.

    ``frames``: a sequence of P frames, each of batch shape ``()`` or ``(N,)`` (e.g. the frames of
    the demonstration each sample belongs to)."""
    if isinstance(frames, Frame):
        frames = [frames]
    return torch.stack([f.apply_inverse(x, manifold) for f in frames], -2)
