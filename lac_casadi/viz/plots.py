"""PNG plots of a run, in the spirit of the method's figures (joint angles against q_d, nullspace torques,
minimum distance, manipulability, tracking error)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["plot_run"]


def plot_run(log: dict[str, np.ndarray], out: str | Path, joint_names: Sequence[str], title: str = "") -> list[Path]:
    """Write the plots of a run's log into ``out``; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    t = log["t"]
    files = []

    def save(fig: Any, name: str) -> None:
        fig.suptitle(f"{title}: {name.replace('_', ' ')}" if title else name.replace("_", " "))
        fig.tight_layout()
        path = out / f"{name}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        files.append(path)

    nq = log["q"].shape[1]
    half = nq // 2
    fig, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    for ax, sl, arm in ((axes[0], slice(0, half), "left"), (axes[1], slice(half, nq), "right")):
        for j in range(sl.start, sl.stop):
            (line,) = ax.plot(t, np.degrees(log["q"][:, j]), lw=1, label=joint_names[j])
            ax.plot(t, np.degrees(log["q_d"][:, j]), "--", lw=1, color=line.get_color())
        ax.set_ylabel(f"{arm} [deg]")
        ax.legend(fontsize=6, ncol=7, loc="upper right")
    axes[1].set_xlabel("t [s]  (solid q, dashed q_d)")
    save(fig, "joints_vs_qd")

    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(t, log["tau_null"], lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("projected nullspace torque [N m]")
    save(fig, "nullspace_torques")

    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(log["sample_t"], 100 * log["sample_min_distance"])
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("min inter-arm distance [cm]")
    save(fig, "min_distance")

    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(log["sample_t"], log["sample_mu"])
    ax.legend(["left", "right"])
    ax.set_xlabel("t [s]")
    ax.set_ylabel("manipulability mu = s_min / s_max")
    save(fig, "manipulability")

    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    axes[0].plot(t, 1000 * log["pos_err"])
    axes[0].set_ylabel("position error [mm]")
    axes[0].legend(["left", "right"])
    axes[1].plot(t, np.degrees(log["rot_err"]))
    axes[1].set_ylabel("orientation error [deg]")
    axes[1].set_xlabel("t [s]")
    save(fig, "tracking_error")
    return files
