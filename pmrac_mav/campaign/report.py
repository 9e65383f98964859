"""``pmrac-mav campaign report DIR``: Markdown summary and figures of a campaign's results.

Per controller: success rate (no crash and peak error within the spec's
``success.max_peak_m``), crash rate, median / 95th percentile / worst peak and
RMS position error.  Per adaptive controller against the baseline on the same
draw: the ratio of peak and of RMS error (median, 95th percentile, share of
draws where the adaptive controller is better).  The worst draws of each
controller with the command that flies each one again.  Figures (PNG, in
``DIR/figures``): success rate over efficiency x wind speed per controller, CDF
of the peak error, ratio adaptive/baseline against the efficiency.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from . import store

HEAT_BINS = 6


def _col(table, name, dtype=float):
    if name not in table.column_names:
        return np.full(table.num_rows, np.nan) if dtype is float else np.array([None] * table.num_rows)
    vals = table.column(name).to_pylist()
    if dtype is float:
        return np.array([np.nan if v is None else float(v) for v in vals], dtype=float)
    return np.array(vals, dtype=object)


def _q(a, q):
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if len(a) else math.nan


def _f(v, digits=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}g}" if isinstance(v, float) else str(v)


def _pct(x):
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.1f} %"


def load(out: Path):
    """(manifest, table, column dict) of a campaign directory; ValueError when there is none."""
    out = Path(out)
    m = store.read_manifest(out)
    if m is None:
        raise ValueError(f"{out}: not a campaign directory (no {store.MANIFEST})")
    t = store.read_results(out)
    if t is None or t.num_rows == 0:
        raise ValueError(f"{out}: no finished flights yet")
    cols = {k: _col(t, k) for k in ("draw", "pos_err_peak_m", "pos_err_rms_m", "efficiency", "wind_speed_m_s",
                                    "fault_rotor", "fault_time_s", "wind_from_deg", "wind_time_s",
                                    "wind_turbulence_m_s", "payload_kg", "settle_s", "post_event_peak_m")}
    for k in ("controller", "crashed", "success", "error", "crash_reason"):
        cols[k] = _col(t, k, object)
    return m, t, cols


def _bins(x: np.ndarray, categorical: bool):
    """Bin edges and labels of a heat-map axis: one per value of a grid/choice parameter, else equal bins."""
    v = np.unique(x[np.isfinite(x)])
    if len(v) == 0:
        return np.array([-np.inf, np.inf]), ["-"]
    if categorical or len(v) == 1:
        mids = (v[1:] + v[:-1]) / 2
        return np.concatenate([[-np.inf], mids, [np.inf]]), [f"{x:g}" for x in v]
    edges = np.linspace(v[0], v[-1], HEAT_BINS + 1)
    labels = [f"{edges[i]:.3g}–{edges[i + 1]:.3g}" for i in range(HEAT_BINS)]
    edges[0], edges[-1] = -np.inf, np.inf
    return edges, labels


def _categorical(manifest, name: str) -> bool:
    """True if the spec draws parameter ``name`` from a grid or a list of choices (or fixes it)."""
    from ..config.schema import tomllib  # tomllib, or tomli on Python 3.10

    try:
        p = tomllib.loads(manifest.get("spec_text") or "").get("params", {}).get(name)
    except (tomllib.TOMLDecodeError, AttributeError):
        return False
    return not isinstance(p, dict) or p.get("dist") in ("grid", "choice")


def summarise(cols, controllers):
    """Per-controller statistics and per-draw ratios (dicts, for the Markdown and the tests)."""
    ok = np.array([e is None for e in cols["error"]])
    per = {}
    for c in controllers:
        m = (cols["controller"] == c) & ok
        n = int(m.sum())
        peak, rms = cols["pos_err_peak_m"][m], cols["pos_err_rms_m"][m]
        succ = np.array([bool(s) for s in cols["success"][m]])
        crash = np.array([bool(s) for s in cols["crashed"][m]])
        per[c] = {"flights": n, "errors": int(((cols["controller"] == c) & ~ok).sum()),
                  "success_rate": float(succ.mean()) if n else math.nan,
                  "crash_rate": float(crash.mean()) if n else math.nan,
                  "peak_median_m": _q(peak, 50), "peak_p95_m": _q(peak, 95),
                  "peak_worst_m": float(np.nanmax(peak)) if n else math.nan,
                  "rms_median_m": _q(rms, 50), "rms_p95_m": _q(rms, 95),
                  "rms_worst_m": float(np.nanmax(rms)) if n else math.nan}
    ratios = {}
    if "baseline" in controllers:
        b = (cols["controller"] == "baseline") & ok
        base = {int(d): (p, r) for d, p, r in zip(cols["draw"][b], cols["pos_err_peak_m"][b], cols["pos_err_rms_m"][b])}
        for c in controllers:
            if c == "baseline":
                continue
            m = (cols["controller"] == c) & ok
            draws, rp, rr, eff, wind = [], [], [], [], []
            for d, p, r, e, w in zip(cols["draw"][m], cols["pos_err_peak_m"][m], cols["pos_err_rms_m"][m],
                                     cols["efficiency"][m], cols["wind_speed_m_s"][m]):
                bp = base.get(int(d))
                if bp is None or not (bp[0] > 0 and bp[1] > 0):
                    continue
                draws.append(int(d))
                rp.append(p / bp[0])
                rr.append(r / bp[1])
                eff.append(e)
                wind.append(w)
            rp, rr = np.array(rp), np.array(rr)
            ratios[c] = {"draws": len(rp), "peak_ratio_median": _q(rp, 50), "peak_ratio_p95": _q(rp, 95),
                         "peak_ratio_best": float(rp.min()) if len(rp) else math.nan,
                         "peak_ratio_worst": float(rp.max()) if len(rp) else math.nan,
                         "better_share": float((rp < 1.0).mean()) if len(rp) else math.nan,
                         "rms_ratio_median": _q(rr, 50), "rms_ratio_p95": _q(rr, 95),
                         "_peak": rp, "_eff": np.array(eff, dtype=float), "_wind": np.array(wind, dtype=float),
                         "_draws": draws}
    return per, ratios


def _figures(cols, controllers, ratios, figdir: Path, max_peak: float, manifest: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker  # noqa: F401  (matplotlib.ticker below)

    figdir.mkdir(parents=True, exist_ok=True)
    files = []
    ok = np.array([e is None for e in cols["error"]])

    # 1. success rate over efficiency x wind speed
    ex = _bins(cols["efficiency"][ok], _categorical(manifest, "efficiency"))
    ey = _bins(cols["wind_speed_m_s"][ok], _categorical(manifest, "wind_speed_m_s"))
    fig, axes = plt.subplots(1, len(controllers), figsize=(4.2 * len(controllers) + 0.8, 3.9), squeeze=False,
                             constrained_layout=True)
    im = None
    for ax, c in zip(axes[0], controllers):
        m = (cols["controller"] == c) & ok
        e, w = cols["efficiency"][m], cols["wind_speed_m_s"][m]
        s = np.array([bool(v) for v in cols["success"][m]], dtype=float)
        ie = np.clip(np.digitize(np.nan_to_num(e, nan=1.0), ex[0]) - 1, 0, len(ex[1]) - 1)
        iw = np.clip(np.digitize(np.nan_to_num(w, nan=0.0), ey[0]) - 1, 0, len(ey[1]) - 1)
        rate = np.full((len(ey[1]), len(ex[1])), np.nan)
        count = np.zeros_like(rate, dtype=int)
        for a, b, v in zip(iw, ie, s):
            count[a, b] += 1
            rate[a, b] = v if np.isnan(rate[a, b]) else rate[a, b] + v
        with np.errstate(invalid="ignore"):
            rate = np.where(count > 0, rate / np.maximum(count, 1), np.nan)
        im = ax.imshow(rate, origin="lower", cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto")
        for a in range(rate.shape[0]):
            for b in range(rate.shape[1]):
                if count[a, b]:
                    ax.text(b, a, f"{100 * rate[a, b]:.0f}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(ex[1])), ex[1], rotation=45, ha="right", fontsize=7)
        ax.set_yticks(range(len(ey[1])), ey[1], fontsize=7)
        ax.set_xlabel("efficiency after the fault")
        ax.set_title(c)
    axes[0][0].set_ylabel("mean wind speed (m/s)")
    fig.colorbar(im, ax=axes[0].tolist(), label=f"success rate (peak ≤ {max_peak:g} m, no crash)")
    fig.suptitle("success rate (%) over efficiency × wind speed")
    p = figdir / "success_heatmap.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    files.append(p)

    # 2. CDF of the peak position error
    fig, ax = plt.subplots(figsize=(6.4, 4.2), constrained_layout=True)
    for c in controllers:
        m = (cols["controller"] == c) & ok
        v = np.sort(cols["pos_err_peak_m"][m])
        v = v[np.isfinite(v)]
        if len(v):
            ax.step(v, np.arange(1, len(v) + 1) / len(v), where="post", label=f"{c} (n = {len(v)})")
    ax.axvline(max_peak, color="k", lw=0.8, ls="--", label=f"success limit {max_peak:g} m")
    ax.set_xscale("log")
    ax.set_xlabel("peak position error (m)")
    ax.set_ylabel("fraction of flights ≤ x")
    ax.set_ylim(0, 1.01)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("CDF of the peak position error")
    p = figdir / "peak_cdf.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    files.append(p)

    # 3. per-flight ratio adaptive/baseline against the efficiency
    if ratios:
        fig, axes = plt.subplots(1, len(ratios), figsize=(5.2 * len(ratios), 4.0), squeeze=False,
                                 constrained_layout=True)
        sc = None
        for ax, (c, r) in zip(axes[0], ratios.items()):
            if r["draws"]:
                sc = ax.scatter(r["_eff"], r["_peak"], c=r["_wind"], s=9, cmap="viridis", alpha=0.8)
            ax.axhline(1.0, color="k", lw=0.8)
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
            ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.set_xlabel("efficiency after the fault")
            ax.set_ylabel(f"peak error ratio {c} / baseline")
            ax.set_title(f"{c}: median ratio {_f(r['peak_ratio_median'])}")
            ax.grid(True, which="both", alpha=0.3)
        if sc is not None:
            fig.colorbar(sc, ax=axes[0].tolist(), label="mean wind speed (m/s)")
        p = figdir / "ratio_vs_efficiency.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p)
    return files


def _fly_cmd(spec_path, draw, ctrl):
    return f"pmrac-mav campaign fly {spec_path} --draw {draw} --controller {ctrl}"


def write_report(out: Path, worst: int = 5) -> tuple[str, list[Path]]:
    """Write ``DIR/report.md`` and the figures; returns (markdown, figure files)."""
    out = Path(out)
    m, t, cols = load(out)
    controllers = [c for c in m["controllers"] if c in set(cols["controller"])] + sorted(
        set(cols["controller"]) - set(m["controllers"]))
    per, ratios = summarise(cols, controllers)
    spec_path = m.get("spec_path") or "SPEC.toml"
    max_peak, metric = _success_of(m)
    figs = _figures(cols, controllers, ratios, out / "figures", max_peak, m)
    n_expected = m["draws_total"] * len(m["controllers"])
    L = [f"# Campaign `{m['name']}`", ""]
    L.append(f"Spec `{spec_path}` (identity `{m['identity']}`, seed {m['seed']}): {m['draws_total']} draws × "
             f"{len(m['controllers'])} controllers = {n_expected} flights; {t.num_rows} on disk"
             + ("" if t.num_rows >= n_expected else f" — **{n_expected - t.num_rows} missing** "
                f"(finish with `pmrac-mav campaign {spec_path} --out {out} --resume`)") + ".")
    L.append(f"Success: no crash and `{metric}` ≤ {max_peak:g} m.")
    L += ["", "## Per controller", "",
          "| controller | flights | success | crashed | peak median (m) | peak p95 | peak worst | RMS median (m) "
          "| RMS p95 | RMS worst |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for c, s in per.items():
        L.append(f"| {c} | {s['flights']}{_errs(s)} "
                 f"| {_pct(s['success_rate'])} | {_pct(s['crash_rate'])} | {_f(s['peak_median_m'])} "
                 f"| {_f(s['peak_p95_m'])} | {_f(s['peak_worst_m'])} | {_f(s['rms_median_m'])} "
                 f"| {_f(s['rms_p95_m'])} | {_f(s['rms_worst_m'])} |")
    if ratios:
        L += ["", "## Adaptive / baseline, per flight on the same draw", "",
              "| controller | draws | peak ratio median | p95 | best | worst | better than baseline "
              "| RMS ratio median | RMS ratio p95 |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for c, r in ratios.items():
            L.append(f"| {c} | {r['draws']} | {_f(r['peak_ratio_median'])} | {_f(r['peak_ratio_p95'])} "
                     f"| {_f(r['peak_ratio_best'])} | {_f(r['peak_ratio_worst'])} | {_pct(r['better_share'])} "
                     f"| {_f(r['rms_ratio_median'])} | {_f(r['rms_ratio_p95'])} |")
    errs = [(int(d), c, e) for d, c, e in zip(cols["draw"], cols["controller"], cols["error"]) if e is not None]
    L += ["", f"## Worst draws (largest peak error, then RMS; {worst} per controller)", ""]
    ok = np.array([e is None for e in cols["error"]])
    for c in controllers:
        idx = np.nonzero((cols["controller"] == c) & ok)[0]
        peak = np.nan_to_num(cols["pos_err_peak_m"][idx], nan=-1.0)
        rms = np.nan_to_num(cols["pos_err_rms_m"][idx], nan=-1.0)
        idx = idx[np.lexsort((-rms, -peak))][:worst]     # by peak, then (crashes all end near 5 m) by RMS
        L += [f"### {c}", "", "| draw | peak (m) | RMS (m) | crashed | rotor | efficiency | fault t (s) "
              "| wind (m/s) | from (deg) | wind t (s) | re-fly |", "|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---|"]
        for i in idx:
            d = int(cols["draw"][i])
            cr = cols["crash_reason"][i] if cols["crashed"][i] else ""
            L.append(f"| {d} | {_f(cols['pos_err_peak_m'][i])} | {_f(cols['pos_err_rms_m'][i])} "
                     f"| {'yes ' + str(cr) if cols['crashed'][i] else 'no'} | {_f(cols['fault_rotor'][i])} "
                     f"| {_f(cols['efficiency'][i])} | {_f(cols['fault_time_s'][i])} | {_f(cols['wind_speed_m_s'][i])} "
                     f"| {_f(cols['wind_from_deg'][i])} | {_f(cols['wind_time_s'][i])} | `{_fly_cmd(spec_path, d, c)}` |")
        L.append("")
    if errs:
        L += ["## Flights that failed with an error", ""]
        L += [f"- draw {d}, {c}: {e} — `{_fly_cmd(spec_path, d, c)}`" for d, c, e in errs[:50]]
        L.append("")
    L += ["## Figures", ""] + [f"![{f.stem}](figures/{f.name})" for f in figs]
    L += ["", "A draw's scenario file for `pmrac-mav sim`: add `--write-scenario FILE` to a re-fly command."]
    md = "\n".join(L) + "\n"
    (out / "report.md").write_text(md, encoding="utf-8")
    return md, figs


def _success_of(manifest) -> tuple[float, str]:
    """The success criterion recorded in the manifest's spec text (defaults if absent)."""
    from ..config.schema import tomllib  # tomllib, or tomli on Python 3.10

    try:
        s = tomllib.loads(manifest.get("spec_text") or "").get("success", {})
        return float(s.get("max_peak_m", 1.0)), str(s.get("metric", "pos_err_peak_m"))
    except (tomllib.TOMLDecodeError, TypeError, ValueError):
        return 1.0, "pos_err_peak_m"


def _errs(s: dict) -> str:
    return f" (+{s['errors']} errors)" if s["errors"] else ""
