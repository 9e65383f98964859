"""Figures from flight logs: one flight, or the thesis-style baseline-vs-adaptive comparison.

Uses matplotlib's non-interactive Agg backend (works on a headless machine).
Every function returns the list of PNG files written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .log import NED, ROTORS

AXIS_LABEL = {"n": "North", "e": "East", "d": "Down"}
COLORS = {"baseline": "tab:red", "unified": "tab:orange", "hierarchical": "tab:blue"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _events(ax, event_times):
    for t in event_times or ():
        ax.axvline(t, color="0.6", lw=0.8, ls=":")


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def plot_flight(log, out_dir, event_times=None, prefix: str | None = None) -> list[Path]:
    """Position vs reference, rotor thrusts, and (adaptive) estimates vs truth."""
    plt = _plt()
    out = Path(out_dir)
    name = prefix or f"{log.meta.get('scenario', 'flight')}_{log.meta.get('controller', '')}".rstrip("_")
    t = log.t
    files = []
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for ax, a in zip(axes, NED):
        ax.plot(t, log.col(f"ref_{a}"), "k--", lw=1, label="reference")
        ax.plot(t, log.col(f"pos_{a}"), color=COLORS.get(log.meta.get("controller"), "tab:blue"), lw=1.2,
                label="position")
        ax.set_ylabel(f"{AXIS_LABEL[a]} (m)")
        _events(ax, event_times)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(f"{name}: position NED")
    axes[-1].set_xlabel("time (s)")
    files.append(_save(fig, out / f"{name}_position.png"))

    fig, axes = plt.subplots(4, 1, figsize=(8, 7), sharex=True)
    for ax, r in zip(axes, ROTORS):
        ax.plot(t, log.col(f"thrust_cmd_{r}"), lw=0.8, label="sent")
        ax.plot(t, log.col(f"thrust_act_{r}"), lw=0.8, label="produced (λ × motor)")
        ax.set_ylabel(f"rotor {r} (N)")
        _events(ax, event_times)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(f"{name}: rotor thrusts")
    axes[-1].set_xlabel("time (s)")
    files.append(_save(fig, out / f"{name}_thrust.png"))

    if log.meta.get("controller") not in (None, "baseline"):
        files.append(_lambda_figure(plt, {log.meta["controller"]: log}, out / f"{name}_lambda.png",
                                    event_times, name))
        files.append(_theta_figure(plt, {log.meta["controller"]: log}, out / f"{name}_theta_d_pos.png",
                                   event_times, name))
    return files


def _lambda_figure(plt, logs: dict, path: Path, event_times, title) -> Path:
    fig, axes = plt.subplots(2, 2, figsize=(9, 6), sharex=True)
    for k, (ax, r) in enumerate(zip(axes.ravel(), ROTORS)):
        first = next(iter(logs.values()))
        ax.plot(first.t, first.col(f"lambda_true_{r}"), "k--", lw=1.2, label="true λ")
        for arch, log in logs.items():
            ax.plot(log.t, log.col(f"lambda_hat_{r}"), color=COLORS.get(arch), lw=1.0, label=f"λ̂ {arch}")
        ax.set_title(f"rotor {r}")
        ax.set_ylim(0.0, 1.25)
        _events(ax, event_times)
        ax.grid(alpha=0.3)
        if k >= 2:
            ax.set_xlabel("time (s)")
    axes[0, 0].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"{title}: effectiveness diag(Λ̂) vs true efficiency")
    return _save(fig, path)


def _theta_figure(plt, logs: dict, path: Path, event_times, title) -> Path:
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for ax, a in zip(axes, NED):
        for arch, log in logs.items():
            ax.plot(log.t, log.col(f"theta_d_pos_{a}"), color=COLORS.get(arch), lw=1.0, label=arch)
        ax.set_ylabel(f"θ̂_d,pos {AXIS_LABEL[a]} (N)")
        _events(ax, event_times)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(f"{title}: position disturbance estimate θ̂_d,pos (NED)")
    axes[-1].set_xlabel("time (s)")
    return _save(fig, path)


def plot_compare(logs: dict, out_dir, event_times=None, name: str = "compare") -> list[Path]:
    """Thesis-style figures: N/E/D position of each controller, λ̂ vs truth, θ̂_d,pos N/E/D."""
    plt = _plt()
    out = Path(out_dir)
    files = []
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    first = next(iter(logs.values()))
    for ax, a in zip(axes, NED):
        ax.plot(first.t, first.col(f"ref_{a}"), "k--", lw=1, label="reference")
        for arch, log in logs.items():
            ax.plot(log.t, log.col(f"pos_{a}"), color=COLORS.get(arch), lw=1.1, label=arch)
        ax.set_ylabel(f"{AXIS_LABEL[a]} (m)")
        _events(ax, event_times)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title(f"{name}: North, East and Down position")
    axes[-1].set_xlabel("time (s)")
    files.append(_save(fig, out / f"{name}_position.png"))
    adaptive = {k: v for k, v in logs.items() if k != "baseline"}
    if adaptive:
        files.append(_lambda_figure(plt, adaptive, out / f"{name}_lambda.png", event_times, name))
        files.append(_theta_figure(plt, adaptive, out / f"{name}_theta_d_pos.png", event_times, name))
    return files


def error_norm(log) -> np.ndarray:
    return np.linalg.norm(log.cols("pos") - log.cols("ref"), axis=1)
