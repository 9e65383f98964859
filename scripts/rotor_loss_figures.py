"""Figures of a complete rotor loss: spin rate, thrust-axis angle, altitude, the remaining rotors' thrusts.

    python scripts/rotor_loss_figures.py [OUT_DIR] [SCENARIO ...] [--controller NAME]

Default: docs/figures/, the rotor_loss hover-at-10-m and forward-flight-in-wind cases of rotor 1, the
hierarchical controller.  One PNG per scenario, ``rotor_loss_<case>.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pmrac_mav.config.scenario import load_scenario  # noqa: E402
from pmrac_mav.resources import find_scenario  # noqa: E402
from pmrac_mav.sim.runner import simulate  # noqa: E402

DEFAULT = ("configs/scenarios/rotor_loss/rotor_loss_hover10_r1.toml",
           "configs/scenarios/rotor_loss/rotor_loss_forward3_r3_wind3.toml")


def figure(sc, controller: str, out: Path) -> Path:
    res = simulate(sc, controller)
    log, m = res.log, res.metrics
    t = log.t
    t_loss, det = m["rotor_loss_t_s"], m["detection_delay_s"]
    lost = int(m["rotor_lost"]) or int(np.argmin(log.cols("lambda_true", ("1", "2", "3", "4"))[-1])) + 1
    tilt = np.degrees(np.arccos(np.clip(np.cos(log.col("roll")) * np.cos(log.col("pitch")), -1.0, 1.0)))
    fig, ax = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    ax[0].plot(t, log.col("rate_z"), label="true body yaw rate r")
    ax[0].plot(t, log.col("spin_rate"), "--", label="controller: rate about the spin axis")
    ax[0].set_ylabel("rad/s")
    ax[0].set_title(f"{sc.name}, {controller}: rotor {lost} lost at {t_loss:.2f} s, detected after "
                    f"{det * 1e3:.0f} ms" if det is not None else sc.name)
    ax[1].plot(t, tilt, label="thrust axis (body z) from vertical")
    ax[1].axhline(30.0, color="k", lw=0.6, ls=":", label="30° touchdown bar")
    ax[1].set_ylabel("deg")
    ax[2].plot(t, -log.col("pos_d"), label="altitude")
    ax[2].plot(t, -log.col("ref_d"), "k--", lw=0.8, label="reference before the loss")
    ax[2].set_ylabel("m")
    for i in range(1, 5):
        style = ":" if i == lost else "-"
        ax[3].plot(t, log.col(f"thrust_act_{i}"), style, label=f"rotor {i} produced" + (" (lost)" if i == lost else ""))
    ax[3].axhline(sc.vehicle.thrust_max_n, color="k", lw=0.6, ls=":", label="T_max")
    ax[3].set_ylabel("N")
    ax[3].set_xlabel("t (s)")
    for a in ax:
        if t_loss is not None:
            a.axvline(t_loss, color="r", lw=0.8, alpha=0.6)
            if det is not None:
                a.axvline(t_loss + det, color="m", lw=0.8, alpha=0.6)
        a.legend(loc="best", fontsize=8)
        a.grid(alpha=0.3)
    if m["touchdown_t_s"] is not None:
        ax[2].annotate(f"touchdown {m['touchdown_speed_m_s']:.2f} m/s, {m['touchdown_tilt_deg']:.1f}°",
                       (m["touchdown_t_s"], 0.0), xytext=(-160, 30), textcoords="offset points",
                       arrowprops={"arrowstyle": "->"})
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default="docs/figures")
    ap.add_argument("scenarios", nargs="*", default=list(DEFAULT))
    ap.add_argument("--controller", default="hierarchical")
    a = ap.parse_args(argv)
    for name in a.scenarios:
        sc = load_scenario(find_scenario(name))
        case = sc.name.replace("rotor_loss_", "")
        print(figure(sc, a.controller, Path(a.out) / f"rotor_loss_{case}.png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
