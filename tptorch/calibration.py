"""Calibrated success probability: a monotone map from sequence confidence to P(success).

A sequence confidence c_a (eq. 7–8) ranks scenes well but is not a probability: −3000 and −5 may
both mean "fails", 20 and 60 both "succeeds". :class:`SuccessCalibration` fits a non-decreasing
map c ↦ p from executed episodes (confidence, success) by isotonic regression (the pool-adjacent-
violators algorithm, weighted), shrinks each pooled block towards the overall success rate by a
pseudocount (a block of two episodes does not make a probability of exactly 0 or 1), and
interpolates between the blocks' confidence ranges (constant beyond the ends), as scikit-learn's
``IsotonicRegression(out_of_bounds="clip")`` does — but linearly in asinh(c / :data:`SCALE`),
not in c: confidences span −1e4 … 1e2, and a linear ramp from a failure at −3000 to a success at
20 would call −100 nearly certain. The fit itself does not depend on this choice (isotonic
regression is invariant to monotone maps of c); only values between two blocks do.

It is stored next to the skills of a library as ``calibration.json`` (:func:`save` /
:func:`load_calibration`); ``python -m tptorch.experiments.validate --calibrate`` fits it from a
sweep, a later sweep with another seed measures it (:func:`brier_score` against the base-rate
predictor, :func:`reliability_table`, :func:`plot_reliability`), and ``plan.py`` reports
``success_probability`` per candidate from it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

#: File name of a library's calibration, next to its ``*.skill`` files.
CALIBRATION_FILE = "calibration.json"
#: Default pseudocount: each pooled block's rate is (successes + k·base) / (n + k).
DEFAULT_PSEUDOCOUNT = 1.0
#: Confidence scale of the interpolation axis asinh(c / SCALE): linear within ±SCALE, logarithmic beyond.
SCALE = 10.0


def interpolation_axis(confidence) -> np.ndarray:
    """asinh(c / :data:`SCALE`), the axis on which the calibration interpolates."""
    return np.arcsinh(np.asarray(confidence, dtype=float) / SCALE)


def pool_adjacent_violators(y: np.ndarray, w: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted isotonic (non-decreasing) least-squares fit of ``y (N,)`` in the given order.

    Returns ``(fitted (N,), block_start (M,), block_weight (M,))``: the fitted value of every
    entry, the index where each of the M pooled blocks starts and its total weight.
    """
    y = np.asarray(y, dtype=float)
    w = np.ones_like(y) if w is None else np.asarray(w, dtype=float)
    means, weights, starts = [], [], []
    for i, (v, wi) in enumerate(zip(y, w)):
        means.append(v)
        weights.append(wi)
        starts.append(i)
        # pool while the last two blocks violate the order
        while len(means) > 1 and means[-2] >= means[-1]:
            m2, w2 = means.pop(), weights.pop()
            starts.pop()
            m1, w1 = means.pop(), weights.pop()
            means.append((m1 * w1 + m2 * w2) / (w1 + w2))
            weights.append(w1 + w2)
    fitted = np.empty_like(y)
    bounds = starts[1:] + [len(y)]
    for m, a, b in zip(means, starts, bounds):
        fitted[a:b] = m
    return fitted, np.asarray(starts), np.asarray(weights)


@dataclass
class SuccessCalibration:
    """Non-decreasing piecewise-linear map confidence → success probability.

    ``confidence`` and ``probability`` (both (2M,) for M pooled blocks: each block's lowest and
    highest confidence with its rate) are the interpolation knots; ``base_rate`` the success rate
    of the fitting episodes, ``episodes`` their number.
    """

    confidence: np.ndarray
    probability: np.ndarray
    base_rate: float
    episodes: int
    pseudocount: float = DEFAULT_PSEUDOCOUNT
    source: dict = field(default_factory=dict)

    @classmethod
    def fit(cls, confidence: Sequence[float], success: Sequence[bool], *, pseudocount: float = DEFAULT_PSEUDOCOUNT,
            source: Optional[dict] = None) -> "SuccessCalibration":
        """Isotonic fit of ``success (N,)`` (bool) on ``confidence (N,)``; ties in confidence are
        pooled first (one block per distinct value). Non-finite confidences are not allowed."""
        c = np.asarray(confidence, dtype=float).reshape(-1)
        s = np.asarray(success, dtype=float).reshape(-1)
        if c.shape != s.shape:
            raise ValueError(f"confidence, success: expected equal lengths, got {c.shape[0]} and {s.shape[0]}")
        if c.size < 2:
            raise ValueError(f"confidence: need at least 2 episodes to calibrate, got {c.size}")
        if not np.isfinite(c).all():
            raise ValueError(f"confidence: {int((~np.isfinite(c)).sum())} non-finite value(s); drop them first")
        if not np.isin(s, (0.0, 1.0)).all():
            raise ValueError("success: expected booleans (0/1)")
        if not pseudocount >= 0:
            raise ValueError(f"pseudocount: expected >= 0, got {pseudocount}")
        order = np.argsort(c, kind="mergesort")
        c, s = c[order], s[order]
        values, first, counts = np.unique(c, return_index=True, return_counts=True)
        rate = np.add.reduceat(s, first) / counts
        fitted, starts, weights = pool_adjacent_violators(rate, counts.astype(float))
        base = float(s.mean())
        ends = np.r_[starts[1:], values.size] - 1
        block_rate = fitted[starts]
        shrunk = (block_rate * weights + pseudocount * base) / (weights + pseudocount)
        # Blocks of different sizes are shrunk by different amounts, which can break the order
        # (a small high block pulled below a large lower one): pool those once more.
        shrunk, _, _ = pool_adjacent_violators(shrunk, weights + pseudocount)
        knots_c = np.ravel(np.column_stack([values[starts], values[ends]]))
        knots_p = np.repeat(shrunk, 2)
        return cls(knots_c, knots_p, base, int(c.size), float(pseudocount), dict(source or {}))

    def predict(self, confidence) -> np.ndarray:
        """P(success) for confidences of any shape (NaN → the base rate, ±inf → the ends)."""
        c = np.asarray(confidence, dtype=float)
        p = np.interp(interpolation_axis(np.where(np.isnan(c), 0.0, c)), interpolation_axis(self.confidence),
                      self.probability)  # ±inf → the ends
        return np.where(np.isnan(c), self.base_rate, p)

    def to_dict(self) -> dict:
        return {"method": "isotonic", "interpolation": f"linear in asinh(c / {SCALE})", "confidence": self.confidence.tolist(), "probability": self.probability.tolist(),
                "base_rate": self.base_rate, "episodes": self.episodes, "pseudocount": self.pseudocount,
                "source": self.source}

    @classmethod
    def from_dict(cls, d: dict, *, where: str = "calibration") -> "SuccessCalibration":
        try:
            if d.get("method") != "isotonic":
                raise ValueError(f"method: expected 'isotonic', got {d.get('method')!r}")
            c = np.asarray(d["confidence"], dtype=float)
            p = np.asarray(d["probability"], dtype=float)
            out = cls(c, p, float(d["base_rate"]), int(d["episodes"]), float(d.get("pseudocount", 0.0)),
                      dict(d.get("source", {})))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{where}: not a success calibration ({exc}); refit it with "
                             "python -m tptorch.experiments.validate --calibrate") from None
        if c.ndim != 1 or c.shape != p.shape or c.size < 1 or np.any(np.diff(c) < 0) or np.any(np.diff(p) < 0) \
                or not np.all((p >= 0) & (p <= 1)):
            raise ValueError(f"{where}: knots must be non-decreasing in confidence and probability (in [0, 1]); "
                             "refit it with python -m tptorch.experiments.validate --calibrate")
        return out


def save(calibration: SuccessCalibration, path) -> Path:
    """Write ``calibration`` as JSON to ``path`` (a file, or a library directory) atomically."""
    path = Path(path)
    if path.is_dir():
        path = path / CALIBRATION_FILE
    from .validation import write_json  # strict JSON, atomic, mode 0644

    return write_json(path, calibration.to_dict(), indent=1)


def load_calibration(path) -> Optional[SuccessCalibration]:
    """The calibration in ``path`` (a file, or a library directory holding ``calibration.json``);
    None when there is none."""
    path = Path(path)
    if path.is_dir():
        path = path / CALIBRATION_FILE
    if not path.exists():
        return None
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc}); refit it with python -m tptorch.experiments.validate "
                         "--calibrate") from None
    return SuccessCalibration.from_dict(d, where=str(path))


def brier_score(probability, success) -> float:
    """Mean squared difference between predicted probabilities and outcomes (0/1)."""
    p = np.asarray(probability, dtype=float).reshape(-1)
    s = np.asarray(success, dtype=float).reshape(-1)
    if p.shape != s.shape or p.size == 0:
        raise ValueError(f"probability, success: expected equal non-zero lengths, got {p.size} and {s.size}")
    return float(np.mean((p - s) ** 2))


def reliability_table(probability, success, bins: int = 10) -> list[dict]:
    """Per probability bin [i/bins, (i+1)/bins): episodes, mean predicted and observed success rate."""
    p = np.asarray(probability, dtype=float).reshape(-1)
    s = np.asarray(success, dtype=float).reshape(-1)
    idx = np.clip((p * bins).astype(int), 0, bins - 1)
    out = []
    for i in range(bins):
        m = idx == i
        if m.any():
            out.append({"bin": [i / bins, (i + 1) / bins], "episodes": int(m.sum()),
                        "predicted": float(p[m].mean()), "observed": float(s[m].mean())})
    return out


def evaluate(calibration: SuccessCalibration, confidence, success, *, bins: int = 10) -> dict:
    """Brier score of ``calibration`` on episodes, against two constant predictors: the fitting
    episodes' base rate (the honest baseline) and these episodes' own rate (an oracle constant)."""
    s = np.asarray(success, dtype=float).reshape(-1)
    p = calibration.predict(confidence).reshape(-1)
    return {
        "episodes": int(s.size),
        "brier": brier_score(p, s),
        "brier_base_rate": brier_score(np.full_like(s, calibration.base_rate), s),
        "brier_own_rate": brier_score(np.full_like(s, s.mean()), s),
        "base_rate_fit": calibration.base_rate,
        "success_rate": float(s.mean()),
        "reliability": reliability_table(p, s, bins),
    }


def plot_reliability(calibration: SuccessCalibration, confidence, success, path, *, title: str = "", bins: int = 10) -> None:
    """Reliability diagram (observed vs predicted per bin, episode counts) and the fitted map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = np.asarray(success, dtype=float).reshape(-1)
    c = np.asarray(confidence, dtype=float).reshape(-1)
    p = calibration.predict(c)
    table = reliability_table(p, s, bins)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4.2), constrained_layout=True)
    ax1.plot([0, 1], [0, 1], "k--", linewidth=1, label="perfect calibration")
    ax1.plot([r["predicted"] for r in table], [r["observed"] for r in table], "o-", color="tab:blue",
             label="calibrated")
    for r in table:
        ax1.annotate(str(r["episodes"]), (r["predicted"], r["observed"]), textcoords="offset points",
                     xytext=(4, -10), fontsize=7)
    ax1.axhline(calibration.base_rate, color="tab:grey", linewidth=1, linestyle=":", label="base rate (fit)")
    ax1.set_xlim(-0.02, 1.02)
    ax1.set_ylim(-0.02, 1.02)
    ax1.set_xlabel("predicted success probability")
    ax1.set_ylabel("observed success rate")
    ev = evaluate(calibration, c, s, bins=bins)
    ax1.set_title(f"{title} Brier {ev['brier']:.3f} vs base rate {ev['brier_base_rate']:.3f}".strip(), fontsize=9)
    ax1.legend(loc="upper left", fontsize=8)
    # the map itself, on a symmetric-log confidence axis (confidences span −1e4 … 1e2)
    grid = np.concatenate([calibration.confidence, np.linspace(calibration.confidence[0], calibration.confidence[-1], 400)])
    grid.sort()
    ax2.plot(grid, calibration.predict(grid), color="tab:blue", label="fitted map")
    jitter = (np.random.default_rng(0).random(s.size) - 0.5) * 0.06
    ax2.scatter(c, s + jitter, s=10, alpha=0.5, color=np.where(s > 0.5, "tab:green", "tab:red"), label="episodes")
    ax2.set_xscale("symlog", linthresh=10.0)
    ax2.set_xlabel("sequence confidence c_a")
    ax2.set_ylabel("P(success)")
    ax2.legend(loc="center right", fontsize=8)
    from .validation import atomic_write

    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=100))
    plt.close(fig)



def sweep_episodes(path) -> tuple[np.ndarray, np.ndarray]:
    """``(confidence (N,), success (N,))`` of the a and a' episodes of a sweep's ``validation.json``
    (finite confidences only)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"--sweep: {path} does not exist; run python -m tptorch.experiments.validate first")
    try:
        episodes = json.loads(path.read_text())["episodes"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"--sweep: {path} is not a validation.json with 'episodes' ({exc})") from None
    rows = [e for e in episodes if e.get("candidate", 0) < 2]
    c = np.array([float(e["confidence"]) for e in rows])
    s = np.array([bool(e["success"]) for e in rows])
    keep = np.isfinite(c)
    return c[keep], s[keep]


def main(argv=None) -> int:
    """``python -m tptorch.calibration fit|evaluate --sweep validation.json --calibration DIR_OR_FILE``.

    User errors end with exit status 2 and one line, Ctrl-C with 130 (:func:`tptorch.cli.command`)."""
    from .cli import command

    return command("python -m tptorch.calibration")(_main)(argv)


def _main(argv=None) -> int:
    from .cli import ArgumentParser
    from .validation import json_text

    ap = ArgumentParser(prog="python -m tptorch.calibration",
                        description="Fit or score the confidence -> success-probability map of a library.")
    ap.add_argument("command", choices=["fit", "evaluate"])
    ap.add_argument("--sweep", required=True, help="a sweep's validation.json")
    ap.add_argument("--calibration", default="outputs/skills", help="library directory or calibration file")
    ap.add_argument("--figure", help="evaluate: write a reliability diagram here (PNG)")
    args = ap.parse_args(argv)
    c, s = sweep_episodes(args.sweep)
    if args.command == "fit":
        fitted = SuccessCalibration.fit(c, s, source={"sweep": str(args.sweep), "episodes": int(c.size)})
        out = {"fitted": str(save(fitted, args.calibration)), **evaluate(fitted, c, s)}
    else:
        fitted = load_calibration(args.calibration)
        if fitted is None:
            raise FileNotFoundError(f"--calibration: no {CALIBRATION_FILE} in {args.calibration}; fit one first")
        out = evaluate(fitted, c, s)
        if args.figure:
            plot_reliability(fitted, c, s, args.figure, title="held-out:")
            out["figure"] = args.figure
    print(json_text(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
