"""Figures and tables of trained skills (matplotlib, Agg backend; no Lightning).

- :func:`plot_skill`: one PNG per skill for a person to check it — for every frame of TP_a the
  demonstrations' end-effector positions seen from that frame (x-y and x-z projections, cm) with
  the learned components' position Gaussians as 2-σ ellipses, coloured in temporal order; and the
  gripper opening over time of every demonstration, coloured by its Viterbi state sequence, with
  the HSMM's duration of each state.
- :func:`fig2_table` / :func:`write_fig2_table`: the paper's Fig. 2 table (skill, M_a, K_a chosen,
  TP_a chosen, training time) as Markdown and JSON, written atomically.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Optional, Sequence, Union

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

from .data import Demonstration  # noqa: E402
from .skill import Skill, demo_sequences  # noqa: E402
from .validation import atomic_write  # noqa: E402

__all__ = ["PAPER_FIG2", "fig2_table", "plot_skill", "write_fig2_table"]

_CM = 100.0
_PROJECTIONS = (("x", "y", 0, 1), ("x", "z", 0, 2))


def _ellipse(ax, mean: np.ndarray, cov: np.ndarray, color, n_std: float = 2.0, label: Optional[str] = None):
    vals, vecs = np.linalg.eigh(cov)
    vals = np.clip(vals, 0.0, None)
    angle = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
    w, h = 2 * n_std * np.sqrt(vals[1]), 2 * n_std * np.sqrt(vals[0])
    ax.add_patch(Ellipse(mean, w, h, angle=angle, facecolor=(*color[:3], 0.25), edgecolor=color, lw=1.5))
    ax.plot(*mean, "o", color=color, ms=3)
    if label is not None:
        ax.annotate(label, mean, xytext=(3, 3), textcoords="offset points", fontsize=8, color=color,
                    fontweight="bold")


def plot_skill(skill: Skill, demos: Sequence[Demonstration], path: Union[str, os.PathLike], *,
               subsample: int = 1, n_std: float = 2.0, dpi: int = 110) -> Path:
    """Write the check figure of ``skill`` trained on ``demos`` to ``path`` (PNG, atomic).

    Rows: one per frame of TP_a (x-y | x-z projections, positions in cm in that frame's
    coordinates), then the gripper opening (cm) over time (s). ``subsample`` thins the plotted
    trajectories (the lines, not the state sequences).
    """
    spec = skill.spec
    seqs = demo_sequences(spec, list(demos))  # (T, P, 8) each
    gmm = skill.trajectory.gmm
    K, P = skill.n_components, len(spec.frames)
    colors = plt.get_cmap("viridis")(np.linspace(0.0, 0.9, K))
    means = gmm.means.detach().cpu().numpy()  # (K, P, 8)
    covs = gmm.covs.detach().cpu().numpy()  # (K, P, 7, 7)
    rate = demos[0].rate_hz

    fig = plt.figure(figsize=(11, 4.2 * P + 3.4))
    grid = fig.add_gridspec(P + 1, 2, height_ratios=[4.2] * P + [3.0], hspace=0.38, wspace=0.22,
                            top=1 - 0.95 / fig.get_figheight())
    for p, frame in enumerate(spec.frames):
        for col, (a, b, i, j) in enumerate(_PROJECTIONS):
            ax = fig.add_subplot(grid[p, col])
            for m, s in enumerate(seqs):
                xy = s[::subsample, p, :3].cpu().numpy() * _CM
                ax.plot(xy[:, i], xy[:, j], "-", color="0.45", lw=0.8, alpha=0.8,
                        label="demonstrations" if m == 0 else None)
                ax.plot(xy[0, i], xy[0, j], "o", mfc="none", color="tab:red", ms=4,
                        label="start" if m == 0 else None)
                ax.plot(xy[-1, i], xy[-1, j], "x", color="tab:blue", ms=5, label="end" if m == 0 else None)
            for k in range(K):
                idx = [i, j]
                _ellipse(ax, means[k, p, idx] * _CM, covs[k, p][np.ix_(idx, idx)] * _CM ** 2, colors[k], n_std,
                         label=str(k))
            ax.plot(0, 0, "+", color="k", ms=12, mew=1.5)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
            ax.set_xlabel(f"{a} in frame {frame} (cm)")
            ax.set_ylabel(f"{b} in frame {frame} (cm)")
            ax.set_title(f"frame {frame!r}: {a}-{b} (+ = frame origin, ellipses {n_std:g}σ)", fontsize=10)
            if p == 0 and col == 0:
                ax.legend(fontsize=8, loc="best")

    ax = fig.add_subplot(grid[P, :])
    dyn = skill.dynamics
    for m, s in enumerate(seqs):
        states = skill.trajectory.state_sequence(s).cpu().numpy()
        g = s[:, 0, 7].cpu().numpy() * _CM
        t = np.arange(len(g)) / rate
        ax.plot(t, g, "-", color="0.8", lw=0.6, zorder=1)
        ok = states >= 0
        ax.scatter(t[ok][::max(1, subsample // 2)], g[ok][::max(1, subsample // 2)],
                   c=colors[states[ok][::max(1, subsample // 2)]], s=5, zorder=2)
    handles = [plt.Line2D([], [], ls="", marker="o", color=colors[k],
                          label=f"{k}: {float(dyn.duration_mean[k]) / rate:.2f}±{float(dyn.duration_std[k]) / rate:.2f} s")
               for k in range(K)]
    ax.legend(handles=handles, title="state: HSMM duration", fontsize=8, title_fontsize=8,
              loc="center left", bbox_to_anchor=(1.0, 0.5))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("gripper opening (cm)")
    ax.set_title("gripper opening, coloured by each demonstration's Viterbi state sequence", fontsize=10)
    ax.grid(alpha=0.3)
    fig.suptitle(f"{spec.name}: M = {len(seqs)} demonstrations, K = {K} components, TP = {{{', '.join(spec.frames)}}}",
                 fontsize=13, y=1 - 0.2 / fig.get_figheight())
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png"))
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------
# Fig. 2 table
# ---------------------------------------------------------------------------------------------

_COLUMNS = ("skill", "M_a", "K_a", "TP_a", "train_s")
#: The paper's Fig. 2 (Schwenkel et al. 2019): skill → (M_a, K_a, TP_a, T_train in s), for comparison.
PAPER_FIG2 = {
    "grasp_top": (9, 8, ("o", "r"), 3.5),
    "grasp_side": (7, 14, ("o", "r"), 9.4),
    "translate": (15, 18, ("d", "r"), 3.7),
    "insert": (9, 10, ("b1", "r"), 6.1),
    "drop": (6, 10, ("b2", "r"), 6.3),
}


def fig2_table(rows: Sequence[dict]) -> str:
    """Markdown of the Fig. 2 table. Each row: ``skill``, ``M_a`` (demonstrations), ``K_a`` (chosen
    components), ``TP_a`` (list of frames), ``train_s`` (s); optional ``frames_auto`` (the
    held-out scores of an automatic frame choice, shown in a note)."""
    lines = ["| skill | M_a | K_a | TP_a | training time (s) | paper: M_a, K_a, TP_a, time (s) |",
             "|---|---:|---:|---|---:|---|"]
    notes = []
    for r in rows:
        ref = PAPER_FIG2.get(r["skill"])
        ref = "" if ref is None else f"{ref[0]}, {ref[1]}, {{{', '.join(ref[2])}}}, {ref[3]}"
        lines.append(f"| {r['skill']} | {r['M_a']} | {r['K_a']} | {{{', '.join(r['TP_a'])}}} | {r['train_s']:.2f} | {ref} |")
        if r.get("frames_auto"):
            scores = ", ".join(f"{{{k.replace('+', ', ')}}}: {v:.2f}" for k, v in r["frames_auto"]["scores"].items())
            notes.append(f"- {r['skill']}: TP_a chosen automatically by held-out log-likelihood per step "
                         f"(nats, higher is better): {scores}")
    total = sum(r["train_s"] for r in rows)
    lines.append(f"| **total** | {sum(r['M_a'] for r in rows)} | | | {total:.2f} | |")
    return "\n".join(lines + ([""] + notes if notes else [])) + "\n"


def write_fig2_table(rows: Sequence[dict], directory: Union[str, os.PathLike], *, meta: Optional[dict] = None):
    """Write ``table_fig2.md`` and ``table_fig2.json`` into ``directory`` (atomic) → both paths."""
    directory = Path(directory)
    md = fig2_table(rows)
    payload = {"columns": list(_COLUMNS), "rows": list(rows), **({"meta": meta} if meta else {})}

    def write_md(tmp):
        Path(tmp).write_text(md)

    def write_js(tmp):
        Path(tmp).write_text(json.dumps(payload, indent=2, allow_nan=False) + "\n")

    return (atomic_write(directory / "table_fig2.md", write_md), atomic_write(directory / "table_fig2.json", write_js))
