"""PNG plots of a run (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tools.metrics import COM_SUCCESS_M, Intervals  # noqa: E402

LEG_COLOURS = {"FR": "tab:red", "FL": "tab:blue", "RR": "tab:orange", "RL": "tab:green"}
LEGS = ("FR", "FL", "RR", "RL")
MODE_COLOURS = {
    "STAND": "0.85",
    "FOUR_LEG": "#dfe9f5",
    "TWO_LEG_lfrh": "#fde2c8",
    "TWO_LEG_rflh": "#d9f0d3",
    "DAMP": "#f4c7c3",
}


def plot_trajectories_3d(
    path: Path, com: np.ndarray, feet: np.ndarray, footholds: list[dict], title: str = "CoM and feet"
) -> Path:
    """The paper's Fig. 4: CoM and feet trajectories in 3-D with the footholds."""
    fig = plt.figure(figsize=(9, 6))
    ax = fig.add_subplot(111, projection="3d")
    step = max(1, len(com) // 4000)
    ax.plot(com[::step, 0], com[::step, 1], com[::step, 2], color="k", lw=1.5, label="CoM")
    for k, leg in enumerate(LEGS):
        f = feet[::step, k]
        ax.plot(f[:, 0], f[:, 1], f[:, 2], color=LEG_COLOURS[leg], lw=1.0, label=f"{leg} foot")
    if footholds:
        fh = np.array([[h["x"], h["y"], h["z"]] for h in footholds])
        ax.scatter(fh[:, 0], fh[:, 1], fh[:, 2], marker="o", s=30, color="0.3", label="footholds")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_com_error(path: Path, t: np.ndarray, err: np.ndarray, modes: Intervals, title: str = "CoM error") -> Path:
    """CoM error (truth − reference) over time with the controller's modes shaded."""
    fig, ax = plt.subplots(figsize=(10, 3.8))
    seen: set[str] = set()
    for label, a, b in modes.items:
        ax.axvspan(a, b, color=MODE_COLOURS.get(label, "0.95"), lw=0, label=None if label in seen else label)
        seen.add(label)
    ax.plot(t, err * 1000.0, color="k", lw=0.8, label="|CoM error|")
    ax.axhline(
        COM_SUCCESS_M * 1000.0, color="tab:red", ls="--", lw=0.8, label=f"success bound {COM_SUCCESS_M * 1000:.0f} mm"
    )
    ax.set_xlabel("simulated time [s]")
    ax.set_ylabel("CoM error [mm]")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_placement_errors(path: Path, errors_m: np.ndarray, legs: list[int], title: str = "Foot placement") -> Path:
    """Touchdown-to-foothold distance per step."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    x = np.arange(1, len(errors_m) + 1)
    colours = [LEG_COLOURS[LEGS[k]] for k in legs]
    ax.bar(x, errors_m * 1000.0, color=colours)
    ax.set_xlabel("touchdown #")
    ax.set_ylabel("placement error [mm]")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
