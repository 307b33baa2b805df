"""Training plots (matplotlib, Agg canvas; no pyplot global state)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator


def plot_frobenius(
    log: Sequence[dict],
    path: str | Path,
    title: str = "",
    init_frobenius: float | None = None,
    tol_rel: float | None = None,
) -> Path:
    """The paper's Fig. 3: ‖Ñ(W)Q − L‖_F per ADMM macro-iteration (log scale) with the held-out
    and training MSE (network coordinates) on a second log axis. Writes a PNG and returns its path.

    log: ``AdmmResult.log`` entries (``iter``, ``frobenius``, ``mse_val``, ``mse_train``, ``status``);
    init_frobenius: the value of the initial (Q, L) step, drawn at iteration 0;
    tol_rel: the stopping threshold, noted in the legend.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    it = np.array([e["iter"] + 1 for e in log], dtype=float)
    frob = np.array([e["frobenius"] for e in log], dtype=float)
    mse_val = np.array([e.get("mse_val", np.nan) for e in log], dtype=float)
    mse_train = np.array([e.get("mse_train", np.nan) for e in log], dtype=float)
    failed = np.array([e.get("status") not in ("optimal", "optimal_inaccurate") for e in log], dtype=bool)
    if init_frobenius is not None:
        it = np.concatenate([[0.0], it])
        frob = np.concatenate([[init_frobenius], frob])
        mse_val = np.concatenate([[np.nan], mse_val])
        mse_train = np.concatenate([[np.nan], mse_train])
        failed = np.concatenate([[False], failed])

    fig = Figure(figsize=(7.0, 4.6), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    label = "Frobenius term ‖ÑQ − L‖_F" + (f" (stop at rel. change < {tol_rel:g})" if tol_rel else "")
    ok = np.isfinite(frob) & (frob > 0)
    ax.plot(it[ok], frob[ok], "o-", color="tab:blue", label=label)
    if np.any(failed & ok):
        ax.plot(it[failed & ok], frob[failed & ok], "x", color="tab:red", ms=9, label="SDP step failed (kept Q, L)")
    if np.any(ok):
        ax.set_yscale("log")
    ax.set_xlabel("macro-iteration")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("Frobenius term")
    ax.grid(True, which="both", alpha=0.3)
    ax2 = ax.twinx()
    for y, style, name in ((mse_val, "s--", "held-out MSE"), (mse_train, "^:", "training MSE")):
        good = np.isfinite(y) & (y > 0)
        if np.any(good):
            ax2.plot(it[good], y[good], style, color="tab:orange" if "held" in name else "tab:green", ms=4, label=name)
    if ax2.lines:
        ax2.set_yscale("log")
    ax2.set_ylabel("MSE (network coordinates)")
    handles = ax.get_legend_handles_labels()
    handles2 = ax2.get_legend_handles_labels()
    fig.legend(handles[0] + handles2[0], handles[1] + handles2[1], loc="lower center", ncol=2, fontsize=8,
               frameon=False)
    ax.set_title(title or "ADMM: Frobenius term per macro-iteration")
    fig.tight_layout(rect=(0.0, 0.12, 1.0, 1.0))
    fig.savefig(path)
    return path
