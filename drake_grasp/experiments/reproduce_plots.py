"""The figures of ``drake-grasp reproduce`` in one style (:mod:`drake_grasp.experiments.reproduce`).

Every function takes the rows and summaries :func:`drake_grasp.experiments.reproduce.reproduce` computed and
writes one PNG; :func:`write_all` writes them all and returns the file names. Colours follow the paper's
Fig. 7: collaborative green, naive red.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLOURS = {"collaborative": "tab:green", "naive": "tab:red", "collaborative_explicit": "tab:olive"}
CONDITIONS = ("database", "novel")
PLANNERS = ("collaborative", "naive")


def _planners(cells) -> list[str]:
    """The planners present in a set of "condition/planner" cells, the paper's two first."""
    present = {c.split("/", 1)[1] for c in cells}
    return [p for p in PLANNERS if p in present] + sorted(present - set(PLANNERS))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)


def _unit_panel(ax, condition: str, xlabel: str, xlim, legend: dict) -> None:
    """One condition's panel of values in [0, 1]: title, x label and limits, grid, legend."""
    ax.set_title(f"{condition} condition")
    ax.set_xlabel(xlabel)
    ax.set_xlim(*xlim)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(**legend)


def fig7(scene_rows, path: Path) -> None:
    """Confidence against ground truth of every returned grasp: one panel per condition."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), sharex=True, sharey=True)
    planners = _planners([c for r in scene_rows for c in r.get("cells", {})] or
                         [f"d/{p}" for p in PLANNERS])
    for ax, condition in zip(axes, CONDITIONS):
        for planner in planners:
            c, g = [], []
            for r in scene_rows:
                cr = r.get("cells", {}).get(f"{condition}/{planner}")
                if cr:
                    c += cr["confidence"]
                    g += cr["ground_truth"]
            ax.scatter(g, c, s=9, alpha=0.45, color=COLOURS.get(planner, "tab:gray"),
                       label=f"{planner} ({len(c)} grasps)")
        ax.plot([0, 1], [0, 1], color="0.6", lw=0.8, ls=":")
        _unit_panel(ax, condition, "ground truth (Eq. 4 on the true model at its true pose)", (-0.02, 1.02),
                    legend=dict(fontsize=8, loc="upper left"))
    axes[0].set_ylabel("planner confidence")
    fig.suptitle("Fig. 7: collaborative (green) and naive (red) planners")
    _save(fig, path)


def fig8(summary: dict, path: Path) -> None:
    """Fraction of grasps with ground truth >= t among those with confidence >= threshold."""
    plt = _plt()
    f8 = summary["fig8"]
    th = np.asarray(f8["thresholds"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharey=True)
    styles = {0.7: ":", 0.8: "-", 0.9: "--"}
    for ax, condition in zip(axes, CONDITIONS):
        for planner in _planners(f8["cells"]):
            curves = f8["cells"].get(f"{condition}/{planner}")
            if curves is None:
                continue
            for t in f8["levels"]:
                y = np.array([np.nan if v is None else v for v in curves[f"{t:g}"]], float)
                ax.plot(th, y, styles.get(t, "-"), color=COLOURS.get(planner, "tab:gray"),
                        label=f"{planner}, t = {t:g}")
        _unit_panel(ax, condition, "planner confidence threshold", (0, 1), legend=dict(fontsize=7, loc="lower right"))
    axes[0].set_ylabel("fraction of grasps with ground truth >= t")
    fig.suptitle("Fig. 8: choosing a confidence threshold")
    _save(fig, path)


def fig9(summary: dict, path: Path) -> None:
    """Fig. 9's metric for the four conditions with bootstrap intervals over objects; beside each bar, when the
    run executed grasps, the same confident grasps judged by physics (lifted, hatched)."""
    plt = _plt()
    f9 = summary["fig9"]
    physics = summary.get("fig9_physics", {}).get("cells", {})
    fig, ax = plt.subplots(figsize=(7.2, 4.4))
    labels, x = [], 0

    def bar(pos, d, colour, hatch, n_text):
        v = d["value"] if np.isfinite(d["value"]) else 0.0
        lo = d["low"] if np.isfinite(d["low"]) else v
        hi = d["high"] if np.isfinite(d["high"]) else v
        ax.bar(pos, v, 0.38, color=colour, hatch=hatch, edgecolor="white" if hatch else None,
               yerr=[[max(0.0, v - lo)], [max(0.0, hi - v)]], capsize=3)
        ax.text(pos, 0.02, n_text, ha="center", fontsize=6, color="white" if v > 0.1 else "black")

    for condition in CONDITIONS:
        for planner in _planners(f9["cells"]):
            cell = f"{condition}/{planner}"
            d = f9["cells"].get(cell)
            if d is None:
                continue
            colour = COLOURS.get(planner, "tab:gray")
            with_physics = cell in physics and physics[cell]["n"] > 0
            bar(x - 0.2 if with_physics else x, d, colour, None, f"n={d['n']}")
            if with_physics:
                bar(x + 0.2, physics[cell], colour, "//", f"n={physics[cell]['n']}")
            labels.append(f"{condition}\n{planner.replace('_', chr(10))}")
            x += 1
    ax.set_xticks(range(len(labels)), labels, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.axhline(0.9, color="0.5", lw=0.8, ls=":")
    ax.set_ylabel(f"among confidence >= {f9['min_confidence']:g}: good grasps")
    if physics:
        from matplotlib.patches import Patch

        ax.legend(handles=[Patch(facecolor="0.5", label=f"Eq. 4 ground truth >= {f9['min_ground_truth']:g}"),
                           Patch(facecolor="0.5", hatch="//", edgecolor="white",
                                 label="lifted in physics (weighted sample)")], fontsize=7, loc="upper center",
                  ncol=2)
        ax.set_ylim(0, 1.18)
    ax.set_title("Fig. 9 (95 % bootstrap intervals over objects)")
    ax.grid(alpha=0.3, axis="y")
    _save(fig, path)


def agreement_plot(physics_rows, path: Path) -> None:
    """Physics outcome against the Eq. 4 ground truth: binned lift rate with counts, and the points."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    p = np.array([r["ground_truth"] for r in physics_rows], float)
    y = np.array([bool(r["success"]) for r in physics_rows], float)
    rng = np.random.default_rng(0)
    if len(p):
        ax.scatter(p, y + rng.uniform(-0.04, 0.04, len(y)), s=10, alpha=0.5, color="tab:blue",
                   label=f"executions ({len(p)})")
        edges = np.linspace(0, 1, 6)
        which = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, 4)
        for b in range(5):
            m = which == b
            if m.any():
                centre = (edges[b] + edges[b + 1]) / 2
                ax.plot(centre, y[m].mean(), "ks", ms=7)
                ax.annotate(f"{int(m.sum())}", (centre, y[m].mean()), textcoords="offset points", xytext=(6, 4),
                            fontsize=7)
    ax.plot([0, 1], [0, 1], color="0.6", lw=0.8, ls=":")
    ax.plot([], [], "ks", label="lift rate per ground-truth bin (count)")
    ax.set_xlabel("Eq. 4 ground-truth probability")
    ax.set_ylabel("lifted in physics (floating gripper, error model)")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.1, 1.1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="center left")
    ax.set_title("The two ground truths")
    _save(fig, path)


def runtimes(summary: dict, path: Path) -> None:
    """Median plan time (with p90 bars) for regression, the cluster's share and explicit everywhere."""
    plt = _plt()
    rt = summary["runtime"]
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    keys = (("plan", "plan (regression)"), ("eval/cluster", "cluster evaluation\n(explicit, inside the plan)"),
            ("explicit_plan_s", "explicit everywhere"))
    width = 0.38
    for i, condition in enumerate(CONDITIONS):
        med = [rt.get(condition, {}).get(k, {}).get("median", np.nan) for k, _ in keys]
        p90 = [rt.get(condition, {}).get(k, {}).get("p90", np.nan) for k, _ in keys]
        x = np.arange(len(keys)) + (i - 0.5) * width
        ax.bar(x, med, width, label=condition, yerr=[np.zeros(len(med)), np.maximum(0, np.subtract(p90, med))],
               capsize=3, color=("tab:blue", "tab:orange")[i])
    ax.set_xticks(range(len(keys)), [k[1] for k in keys], fontsize=8)
    measured = [rt.get(c, {}).get(k, {}).get("median") for c in CONDITIONS for k, _ in keys]
    if any(v is not None and v > 0 for v in measured):
        ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, "no runtime measured", transform=ax.transAxes, ha="center")
    ax.set_ylabel("seconds per object (median, bar to p90)")
    ax.set_title("Runtimes (paper: 3.2 s, +2.3 s, about 600 s)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    _save(fig, path)


def table_one(table: dict, path: Path) -> None:
    """Table I's cells as bars with Wilson intervals, the paper's real-PR2 rates as markers."""
    from drake_grasp.experiments.reproduce import PAPER

    plt = _plt()
    cells = list(table["cells"])
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, cell in enumerate(cells):
        v = table["cells"][cell]
        lo, hi = v["wilson95"]
        planner = cell.split("/")[1]
        ax.bar(i, v["rate"], 0.7, color=COLOURS.get(planner, "tab:gray"),
               yerr=[[v["rate"] - lo], [hi - v["rate"]]], capsize=4)
        if cell in PAPER["table_one"]:
            k, n = PAPER["table_one"][cell]
            ax.plot(i, k / n, "k_", ms=22, mew=2)
    ax.plot([], [], "k_", ms=12, mew=2, label="the paper (real PR2)")
    ax.set_xticks(range(len(cells)), [c.replace("/", "\n") for c in cells], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("grasped (Wilson 95 % interval)")
    ax.set_title("Table I through the station")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3, axis="y")
    _save(fig, path)


def fig3(recognition: dict, path: Path) -> None:
    """Recognition score -> P(correct): the calibration's bins and the fitted curve."""
    from drake_grasp.curves import RecognitionCalibration

    plt = _plt()
    b = recognition["bins"]
    edges = np.asarray(b["edges"], float)
    centres = (edges[:-1] + edges[1:]) / 2
    frac = np.array([np.nan if v is None else v for v in b["fraction"]], float)
    n = np.asarray(b["n"], float)
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    ok = n > 0
    lo = np.array([np.nan if v is None else v for v in b.get("ci95_low", [None] * len(frac))], float)
    hi = np.array([np.nan if v is None else v for v in b.get("ci95_high", [None] * len(frac))], float)
    yerr = None
    if np.isfinite(lo[ok]).all() and np.isfinite(hi[ok]).all():
        yerr = [np.maximum(0, frac[ok] - lo[ok]), np.maximum(0, hi[ok] - frac[ok])]
    ax.errorbar(1e3 * centres[ok], frac[ok], yerr=yerr, fmt="o-", color="tab:blue", capsize=3,
                label="fraction correct per score bin")
    cal = RecognitionCalibration(recognition["kind"], recognition["parameters"])
    s = np.linspace(edges[0], edges[-1], 400)
    ax.plot(1e3 * s, cal.probability(s), "k-", label=f"fit ({recognition['kind']})")
    ax.set_xlabel("raw recognition score (mean distance, mm)")
    ax.set_ylabel("P(correct detection)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Fig. 3: recognition score -> confidence")
    _save(fig, path)


def fig5(grasps: dict, path: Path) -> None:
    """Grasp quality -> success: the calibration's bins with bootstrap intervals and the fitted curve."""
    from drake_grasp.curves import GraspCalibration

    plt = _plt()
    bins = grasps["bins"]
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    x = np.array([b["q_mean"] for b in bins])
    r = np.array([b["success_rate"] for b in bins])
    lo = np.array([b["ci95"][0] for b in bins])
    hi = np.array([b["ci95"][1] for b in bins])
    ax.errorbar(x, r, yerr=[np.maximum(0, r - lo), np.maximum(0, hi - r)], fmt="o", color="tab:blue", capsize=3,
                label="success per quality bin (95 % bootstrap)")
    p = grasps["parameters"]
    cal = GraspCalibration(p["a"], p["m"], p["s"])
    q = np.linspace(0, max(x.max(), 1e-3) * 1.05, 400)
    if grasps.get("band95"):  # the calibration's refit bootstrap band, as committed
        band = grasps["band95"]
        ax.fill_between(band["quality"], band["low"], band["high"], color="0.85", label="fit: 95 % refit band")
    flat = grasps.get("flatness")
    ax.plot(q, cal.probability(q), "k-", label="fitted curve (0 at q <= 0)" +
            (f"; against a constant: p = {flat['p_value']:.2g}" if flat else ""))
    ax.set_xlabel("grasp quality q")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(f"Fig. 5: quality -> success ({grasps.get('n_grasps', '?')} executions)")
    _save(fig, path)


def write_all(out: Path, scene_rows, physics_rows, summary: dict, table: dict | None, curves: dict) -> list[str]:
    """Every figure into ``out``; the names of the files written."""
    out = Path(out)
    files = []
    for name, fn in (("fig7_confidence_vs_truth.png", lambda p: fig7(scene_rows, p)),
                     ("fig8_threshold.png", lambda p: fig8(summary, p)),
                     ("fig9_conditions.png", lambda p: fig9(summary, p)),
                     ("physics_agreement.png", lambda p: agreement_plot(physics_rows, p)),
                     ("runtimes.png", lambda p: runtimes(summary, p))):
        fn(out / name)
        files.append(name)
    if table is not None:
        table_one(table, out / "table_one.png")
        files.append("table_one.png")
    if curves.get("recognition"):
        fig3(curves["recognition"], out / "fig3_recognition.png")
        files.append("fig3_recognition.png")
    if curves.get("grasps"):
        fig5(curves["grasps"], out / "fig5_grasp_quality.png")
        files.append("fig5_grasp_quality.png")
    return files
