"""Figures from flight logs: one flight, or the thesis-style baseline-vs-adaptive comparison.

Uses matplotlib's non-interactive Agg backend (works on a headless machine).
Every function returns the list of PNG files written.

Conventions of every figure: true values and the reference are black dashed
lines; each controller has its own colour *and* line style (curves that lie
on top of each other stay distinguishable); events are dotted vertical lines
labelled on the top panel; rotor-thrust panels show the thrust limits
(0 and ``T_max``) as grey lines; a legend lists only curves that have data.

Events are ``(t_s, label)`` pairs (:func:`event_marks` makes them from a
scenario's events); bare times are accepted too.  Without them, the events
stored in the log's metadata (``sim --log`` keeps them) are drawn, and a log
that carries the companion's state columns (``armed``, ``offboard``,
``safety_hold``) gets their transitions marked (:func:`log_marks`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .log import NED, ROTORS

AXIS_LABEL = {"n": "North", "e": "East", "d": "Down"}
STYLE = {  # drawn in this order: wider, lighter lines first, so overlapping curves still show
    "baseline": {"color": "tab:red", "ls": "-", "lw": 2.4, "alpha": 0.55},
    "unified": {"color": "tab:orange", "ls": "-.", "lw": 1.6},
    "hierarchical": {"color": "tab:blue", "ls": "-", "lw": 0.9},
}
SMOOTH_S = 0.25
"""Moving-mean window of the compared thrust commands (sensor noise would hide the differences)."""
COLORS = {k: v["color"] for k, v in STYLE.items()}
TRUTH = {"color": "k", "ls": "--", "lw": 1.1, "zorder": 4}
LIMIT = {"color": "0.45", "ls": (0, (6, 3)), "lw": 0.8}
STATE_MARKS = (("armed", "armed", "disarmed"), ("offboard", "offboard", "offboard off"),
               ("safety_hold", "safety hold", None))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _style(arch, single: bool = False) -> dict:
    st = dict(STYLE.get(arch, {"color": "tab:green", "ls": "-", "lw": 1.1}))
    if single:  # one curve per panel: no layering needed
        st.update(lw=1.1, alpha=1.0, ls="-")
    return st


def _moving_mean(t, y, window_s):
    y = np.asarray(y, dtype=float)
    if len(t) < 3:
        return y
    dt = float(np.median(np.diff(t)))
    n = max(1, int(round(window_s / dt))) if dt > 0 else 1
    if n <= 1 or len(y) < n:
        return y
    c = np.cumsum(np.insert(np.where(np.isfinite(y), y, 0.0), 0, 0.0))
    out = np.full_like(y, np.nan)
    out[n - 1:] = (c[n:] - c[:-n]) / n
    return out


def event_marks(events) -> list[tuple[float, str]]:
    """``(t_s, label)`` of scenario events (same-time events share one line, labels joined)."""
    by_t: dict[float, list[str]] = {}
    rotors: dict[tuple, list[int]] = {}  # (t, efficiency, ramp) -> motors: one label per group
    for ev in events or ():
        typ = getattr(ev, "type", "")
        if typ == "rotor":
            key = (float(ev.t_s), ev.efficiency, ev.ramp_s)
            if key not in rotors:
                rotors[key] = []
                by_t.setdefault(key[0], []).append(key)
            rotors[key].append(ev.motor)
            continue
        elif typ == "motor_off":
            text = f"motor {ev.motor} off"
        elif typ == "motor_on":
            text = f"motor {ev.motor} on"
        elif typ == "wind":
            mean = np.asarray(ev.mean_ned, dtype=float)
            text = f"wind {np.linalg.norm(mean[:2]):.3g} m/s"
            if ev.turbulence_m_s:
                text += f" + turb. {ev.turbulence_m_s:g}"
        elif typ == "gust":
            text = f"gust {np.linalg.norm(ev.amplitude_ned_m_s):.3g} m/s"
        elif typ == "payload":
            text = f"payload {ev.mass_kg:g} kg" if ev.mass_kg else "payload released"
        else:
            text = typ or "event"
        by_t.setdefault(float(ev.t_s), []).append(text)

    def text_of(item):
        if isinstance(item, str):
            return item
        motors = rotors[item]
        who = f"rotor {motors[0]}" if len(motors) == 1 else "rotors " + ",".join(str(m) for m in motors)
        return f"{who} λ={item[1]:g}" + (f" ({item[2]:g} s ramp)" if item[2] else "")

    return [(t, ", ".join(text_of(x) for x in v)) for t, v in sorted(by_t.items())]


def log_marks(log) -> list[tuple[float, str]]:
    """Transitions of the companion's state columns (armed, offboard, safety hold) in ``log``."""
    marks = []
    t = log.t
    for col, on, off in STATE_MARKS:
        if col not in log.columns or len(t) < 2:
            continue
        v = log.col(col)
        ok = np.isfinite(v)
        if not ok.any():
            continue
        b = np.where(ok, v > 0.5, False)
        for i in np.flatnonzero(b[1:] != b[:-1]) + 1:
            label = on if b[i] else off
            if label:
                marks.append((float(t[i]), label))
    return sorted(marks)


def meta_marks(log) -> list[tuple[float, str]]:
    """Event marks stored in the log's ``events`` metadata (JSON ``[[t, label], ...]``)."""
    import json

    try:
        marks = [(float(t), str(text)) for t, text in json.loads(str(log.meta["events"]))]
    except (KeyError, ValueError, TypeError):
        return []
    last: dict[float, str] = {}  # several at one instant (e.g. a start-up sequence): one line, the last label
    for t, text in marks:
        last[t] = text
    return sorted(last.items())


def _marks(events) -> list[tuple[float, str]]:
    out = []
    for e in events or ():
        if isinstance(e, (tuple, list)):
            out.append((float(e[0]), str(e[1])))
        else:
            out.append((float(e), ""))
    return out


LABEL_MAX_CHARS = 40


def _events(ax, marks, label: bool = False):
    x0, x1 = ax.dataLim.intervalx  # the curves are drawn first: their time span
    span = x1 - x0 if x1 > x0 else 1.0
    for t, text in marks:
        ax.axvline(t, color="0.5", lw=0.8, ls=":", zorder=0)
        if label and text:
            if len(text) > LABEL_MAX_CHARS:
                text = text[:LABEL_MAX_CHARS - 1] + "…"
            right = t > x0 + 0.7 * span  # late events: label to the left of the line
            ann = ax.annotate(text, xy=(t, 1.0), xycoords=("data", "axes fraction"),
                              xytext=(-2 if right else 2, -2), textcoords="offset points",
                              ha="right" if right else "left", va="top", fontsize=7, color="0.2",
                              zorder=6, clip_on=True,
                              bbox={"fc": "white", "ec": "0.7", "lw": 0.5, "alpha": 0.85, "pad": 1.5})
            ann.set_in_layout(False)  # a long label must not shrink the panels


def _line(ax, t, y, label=None, **kw) -> bool:
    """Plot ``y(t)`` if it has any finite value (no empty legend entries); True if drawn."""
    y = np.asarray(y, dtype=float)
    if y.size == 0 or not np.isfinite(y).any():
        return False
    ax.plot(t, y, label=label, **kw)
    return True


def _legend(ax, **kw):
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, fontsize=8, **kw)


def _col(log, name):
    return log.col(name) if name in log.columns else np.full(len(log), np.nan)


def _thrust_limits(ax, thrust_max_n, label: bool):
    if thrust_max_n is None or not math.isfinite(thrust_max_n):
        return
    ax.axhline(thrust_max_n, label="thrust limits (0, T_max)" if label else None, **LIMIT)
    ax.axhline(0.0, **LIMIT)


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _meta_float(log, key):
    try:
        return float(log.meta[key])
    except (KeyError, TypeError, ValueError):
        return None


def _meta_vector(log, key, n):
    try:
        v = [float(x) for x in str(log.meta[key]).replace(",", " ").strip("[] ").split()]
    except (KeyError, ValueError):
        return None
    return v if len(v) == n else None


def disturbance_truth(log, drag_lin_n_s_m=None, payload_kg=None) -> np.ndarray | None:
    """The force the position disturbance estimate θ̂_d,pos should find (NED, N), from the log.

    The plant's wind force is ``R D_fv Rᵀ w`` (air-relative drag minus the
    ground-relative drag the controller's model already has, DESIGN §2 and
    §5.2), with ``w`` the logged wind and ``R`` from the logged attitude; a
    payload of mass ``Δm`` adds about ``Δm g`` Down (exact in hover).
    ``drag_lin_n_s_m`` is the vehicle's linear drag diagonal (FRD);
    ``payload_kg`` the attached payload mass per row.  None when the log
    lacks wind or attitude, or the drag is unknown.
    """
    if drag_lin_n_s_m is None:
        drag_lin_n_s_m = _meta_vector(log, "drag_lin_n_s_m", 3)
    need = [f"wind_{a}" for a in NED] + ["roll", "pitch", "yaw"]
    if drag_lin_n_s_m is None or any(c not in log.columns for c in need):
        return None
    w = log.cols("wind")
    if not np.isfinite(w).any():
        return None
    r, p, y = log.col("roll"), log.col("pitch"), log.col("yaw")
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty((len(r), 3, 3))  # body FRD -> NED, ZYX Euler
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = -sp, cp * sr, cp * cr
    wb = np.einsum("kji,kj->ki", R, w)  # Rᵀ w
    f = np.einsum("kij,kj->ki", R, wb * np.asarray(drag_lin_n_s_m, dtype=float))
    if payload_kg is None:
        payload_kg = _payload_from_meta(log)
    if payload_kg is not None:
        f[:, 2] += 9.80665 * np.asarray(payload_kg, dtype=float)
    return f


def _payload_from_meta(log):
    """Payload mass per row from the ``payload_kg`` metadata (``t:kg`` pairs), None without it."""
    text = str(log.meta.get("payload_kg", "")).strip()
    if not text:
        return None
    m = np.zeros(len(log))
    try:
        for item in text.split():
            t_s, kg = (float(x) for x in item.split(":"))
            m[log.t >= t_s] = kg
    except ValueError:
        return None
    return m


def plot_flight(log, out_dir, event_times=None, prefix: str | None = None, *, thrust_max_n=None,
                disturbance=None) -> list[Path]:
    """Position vs reference, rotor thrusts with limits, and (adaptive) estimates vs truth.

    ``event_times``: ``(t, label)`` pairs or times (default: :func:`log_marks`);
    ``thrust_max_n`` (default from the log's metadata) draws the thrust limits;
    ``disturbance`` (rows × 3, NED N; default :func:`disturbance_truth`) the
    true disturbance on the θ̂_d,pos figure.
    """
    plt = _plt()
    out = Path(out_dir)
    arch = log.meta.get("controller") or None
    name = prefix or f"{log.meta.get('scenario', 'flight')}_{arch or ''}".rstrip("_")
    marks = _marks(event_times) if event_times is not None else sorted(meta_marks(log) + log_marks(log))
    if thrust_max_n is None:
        thrust_max_n = _meta_float(log, "thrust_max_n")
    t = log.t
    files = []
    st = _style(arch, single=True)
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, (ax, a) in enumerate(zip(axes, NED)):
        _line(ax, t, _col(log, f"ref_{a}"), label="reference", **TRUTH)
        _line(ax, t, _col(log, f"pos_{a}"), label="position", **st)
        ax.set_ylabel(f"{AXIS_LABEL[a]} (m)")
        _events(ax, marks, label=i == 0)
        ax.grid(alpha=0.3)
    _legend(axes[0], loc="best")
    axes[0].set_title(f"{name}: position NED")
    axes[-1].set_xlabel("time (s)")
    files.append(_save(fig, out / f"{name}_position.png"))

    rotors = _rotors(log)
    fig, axes = plt.subplots(len(rotors), 1, figsize=(8, 1.9 * len(rotors)), sharex=True)
    for i, (ax, r) in enumerate(zip(axes, rotors)):
        _line(ax, t, _col(log, f"thrust_cmd_{r}"), label="sent", color=st["color"], ls="-", lw=0.9)
        _line(ax, t, _col(log, f"thrust_act_{r}"), label="produced (λ × motor)", color="tab:green",
              ls="-.", lw=1.0)
        _thrust_limits(ax, thrust_max_n, label=i == 0)
        ax.set_ylabel(f"rotor {r} (N)")
        _events(ax, marks, label=i == 0)
        ax.grid(alpha=0.3)
    _legend(axes[0], loc="lower right", ncol=3)
    axes[0].set_title(f"{name}: rotor thrusts")
    axes[-1].set_xlabel("time (s)")
    files.append(_save(fig, out / f"{name}_thrust.png"))

    if arch not in (None, "baseline") and any(f"lambda_hat_{r}" in log.columns for r in rotors):
        files.append(_lambda_figure(plt, {arch: log}, out / f"{name}_lambda.png", marks, name))
        if disturbance is None:
            disturbance = disturbance_truth(log)
        files.append(_theta_figure(plt, {arch: log}, out / f"{name}_theta_d_pos.png", marks, name,
                                   disturbance))
    return files


def _rotors(log) -> tuple:
    """The log's rotor names ("1".."n"); a log without per-rotor columns: a quad's."""
    return getattr(log, "rotors", ROTORS)


def _lambda_figure(plt, logs: dict, path: Path, marks, title) -> Path:
    first = next(iter(logs.values()))
    rotors = _rotors(first)
    rows = (len(rotors) + 1) // 2
    fig, axes = plt.subplots(rows, 2, figsize=(9, 3 * rows), sharex=True)
    for k, (ax, r) in enumerate(zip(axes.ravel(), rotors)):
        _line(ax, first.t, _col(first, f"lambda_true_{r}"), label="true λ", **TRUTH)
        for arch, log in logs.items():
            _line(ax, log.t, _col(log, f"lambda_hat_{r}"), label=f"λ̂ {arch}", **_style(arch))
        ax.set_title(f"rotor {r}")
        ax.set_ylim(0.0, 1.25)
        _events(ax, marks, label=k < 2)
        ax.grid(alpha=0.3)
        if k >= 2:
            ax.set_xlabel("time (s)")
    _legend(axes[0, 0], loc="lower left")
    fig.suptitle(f"{title}: effectiveness diag(Λ̂) vs true efficiency")
    return _save(fig, path)


def _theta_figure(plt, logs: dict, path: Path, marks, title, disturbance=None) -> Path:
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    first = next(iter(logs.values()))
    for i, (ax, a) in enumerate(zip(axes, NED)):
        if disturbance is not None and len(disturbance) == len(first):
            _line(ax, first.t, disturbance[:, i], label="true disturbance", **TRUTH)
        for arch, log in logs.items():
            _line(ax, log.t, _col(log, f"theta_d_pos_{a}"), label=f"θ̂ {arch}", **_style(arch))
        ax.set_ylabel(f"θ̂_d,pos {AXIS_LABEL[a]} (N)")
        _events(ax, marks, label=i == 0)
        ax.grid(alpha=0.3)
    _legend(axes[0], loc="best")
    axes[0].set_title(f"{title}: position disturbance estimate θ̂_d,pos (NED)")
    axes[-1].set_xlabel("time (s)")
    return _save(fig, path)


def _thrust_compare_figure(plt, logs: dict, path: Path, marks, title, thrust_max_n) -> Path:
    rotors = _rotors(next(iter(logs.values())))
    fig, axes = plt.subplots(len(rotors), 1, figsize=(8, 1.9 * len(rotors)), sharex=True)
    for i, (ax, r) in enumerate(zip(axes, rotors)):
        for arch, log in logs.items():
            _line(ax, log.t, _moving_mean(log.t, _col(log, f"thrust_cmd_{r}"), SMOOTH_S),
                  label=f"{arch} (sent)", **_style(arch))
        _thrust_limits(ax, thrust_max_n, label=i == 0)
        ax.set_ylabel(f"rotor {r} (N)")
        _events(ax, marks, label=i == 0)
        ax.grid(alpha=0.3)
    _legend(axes[0], loc="lower right", ncol=2)
    axes[0].set_title(f"{title}: rotor thrust commands ({SMOOTH_S:g} s moving mean)")
    axes[-1].set_xlabel("time (s)")
    return _save(fig, path)


def plot_compare(logs: dict, out_dir, event_times=None, name: str = "compare", *, thrust_max_n=None,
                 disturbance=None) -> list[Path]:
    """Thesis-style figures: N/E/D position of each controller, rotor thrusts with limits,
    λ̂ vs truth, θ̂_d,pos N/E/D vs the true disturbance (``disturbance``, rows of the first log)."""
    plt = _plt()
    out = Path(out_dir)
    files = []
    marks = _marks(event_times)
    first = next(iter(logs.values()))
    if thrust_max_n is None:
        thrust_max_n = _meta_float(first, "thrust_max_n")
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, (ax, a) in enumerate(zip(axes, NED)):
        _line(ax, first.t, _col(first, f"ref_{a}"), label="reference", **TRUTH)
        for arch, log in logs.items():
            _line(ax, log.t, _col(log, f"pos_{a}"), label=arch, **_style(arch))
        ax.set_ylabel(f"{AXIS_LABEL[a]} (m)")
        _events(ax, marks, label=i == 0)
        ax.grid(alpha=0.3)
    _legend(axes[0], loc="best")
    axes[0].set_title(f"{name}: North, East and Down position")
    axes[-1].set_xlabel("time (s)")
    files.append(_save(fig, out / f"{name}_position.png"))
    files.append(_thrust_compare_figure(plt, logs, out / f"{name}_thrust.png", marks, name, thrust_max_n))
    adaptive = {k: v for k, v in logs.items() if k != "baseline"}
    if adaptive:
        files.append(_lambda_figure(plt, adaptive, out / f"{name}_lambda.png", marks, name))
        if disturbance is None:
            disturbance = disturbance_truth(next(iter(adaptive.values())))
        files.append(_theta_figure(plt, adaptive, out / f"{name}_theta_d_pos.png", marks, name,
                                   disturbance))
    return files


def error_norm(log) -> np.ndarray:
    return np.linalg.norm(log.cols("pos") - log.cols("ref"), axis=1)
