"""The report's PNG figures, drawn with matplotlib's headless Agg backend from ``collect``'s data."""

from __future__ import annotations

import math
import os
from pathlib import Path

from labels.vocab import CURVE
from pipeline import methods as registry
from pipeline.report import quality
from pipeline.report.collect import ABLATION, derive, plain_of
from pipeline.stages.evaluate import NORM_TOP_NOTES, policy_label

CURVE_FIGURES = (
    ("curves_return", "mean_return", "env return", "learning_curves_return.png"),
    ("curves", "sr", "SR %", "learning_curves.png"),
    ("curves_speed", "mean_speed", "mean speed [m/s]", "learning_curves_speed.png"),
    ("curves_ss", "ss_mean", "SS_mean", "learning_curves_ss.png"),
)
"""The learning-curve figures: role, curve metric, axis label, file name."""


def write_figures(data: dict, out: Path) -> dict[str, str]:
    """PNG files written, by role; only figures with data behind them."""
    os.environ.setdefault("MPLCONFIGDIR", str(Path(os.environ.get("TMPDIR", "/tmp")) / "llmppo-mpl"))
    import matplotlib  # here, not at the top: heavy, and only the figures need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = derive(data)
    figures: dict[str, str] = {}
    figures["sr_speed"] = _save(plt, _sr_vs_speed(plt, data), out / "sr_vs_speed.png")
    if data["iqms"]:
        figures["iqm"] = _save(plt, _iqm_intervals(plt, data), out / "iqm_env_return.png")
    curves = data["mean_curves"]
    if curves:
        for role, metric, label, name in CURVE_FIGURES:
            if all(metric in c for c in curves.values()):
                figures[role] = _save(plt, _small_multiples(plt, curves, metric, label, data["experiment"]), out / name)
    if data["sweeps"]:
        figures["sweeps"] = _save(plt, _sweeps(plt, data["sweeps"]), out / "sweeps.png")
    if quality.points(data):
        figures["quality"] = _save(plt, quality.figure(plt, data), out / "quality.png")
    by_method = {m["method"]: m for m in data["methods"]}
    if sum(1 for m, _ in ABLATION[:3] if m in by_method) >= 2:
        figures["ablation"] = _save(plt, _ablation(plt, by_method), out / "prll_ablation.png")
    return figures


def _sweeps(plt, sweeps: dict[str, dict[str, list[dict]]]):
    """Per swept setting: final env return and SR against the value, mean ± std over seeds."""
    fig, axes = plt.subplots(2, len(sweeps), figsize=(5 * len(sweeps), 7), squeeze=False, sharex="col")
    for col, (setting, by_method) in enumerate(sweeps.items()):
        for row, (metric, label) in enumerate((("env_return", "env return"), ("sr", "SR %"))):
            ax = axes[row][col]
            for method, pts in by_method.items():
                ax.errorbar([p["value"] for p in pts], [p[metric] for p in pts],
                            yerr=[p[metric + "_std"] or 0 for p in pts], marker="o", capsize=3, label=method)
            ax.set_xlabel(setting)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.suptitle("Sweeps (cf. LLM-PPO Driver Fig. 2): final env return and SR, mean ± std over seeds")
    return fig


def _ablation(plt, by_method: dict[str, dict]):
    """PRLL's ablation rows as bars: env return and SR, mean ± std over seeds."""
    ablation = [(label, by_method[m]) for m, label in ABLATION if m in by_method]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, (metric, label) in zip(axes, (("env_return", "env return"), ("sr", "SR %"))):
        ax.bar([a[0] for a in ablation], [a[1][metric] for a in ablation],
               yerr=[a[1][metric + "_std"] or 0 for a in ablation], capsize=4, color="tab:blue", alpha=0.8)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
        ax.tick_params(axis="x", labelsize=8)
    fig.suptitle("PRLL ablation (cf. PRLL Fig. 6): mean ± std over seeds")
    return fig


def _sr_vs_speed(plt, data: dict):
    """SR against mean speed: a dot per training seed, a large marker per method mean, the references drawn.

    Braking buys SR with speed; a method is only better if it moves up *and* right of the
    baseline, not along the line from the baseline towards always-SLOWER.
    """
    fig, ax = plt.subplots(figsize=(8, 5.5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    default_cells = [c for c in data["cells"] if c["setting"] is None]
    for i, m in enumerate(sorted(data["methods"], key=lambda m: registry.rank(m["method"]))):
        color = colors[i % len(colors)]
        pts = [c for c in default_cells if c["method"] == m["method"]]
        ax.scatter([c["mean_speed"] for c in pts], [c["sr"] for c in pts], color=color, alpha=0.45, s=22)
        ax.scatter([m["mean_speed"]], [m["sr"]], color=color, s=140, marker="D", edgecolor="black",
                   label=f"{m['method']} (mean of {m['seeds']})")
    for r in data["references"]:
        ax.scatter([r["mean_speed"]], [r["sr"]], color="black", marker="x", s=70)
        ax.annotate(policy_label(r["policy"]).replace("reference: ", ""), (r["mean_speed"], r["sr"]),
                    textcoords="offset points", xytext=(5, -10), fontsize=8)
    ax.set_xlabel("mean speed [m/s]")
    ax.set_ylabel("SR % (episodes without a crash)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    ax.set_title(f"SR against speed ({data['experiment']}): dots = training seeds, diamonds = means, "
                 "x = reference drivers", fontsize=9)
    return fig


def _iqm_intervals(plt, data: dict):
    """Each method's IQM env return over training seeds with its 95% bootstrap interval, the seeds as dots,
    always SLOWER and the rules teacher as lines: the window guidance can win, and how sure each row is."""
    methods = sorted(data["iqms"], key=lambda m: data["iqms"][m].point)
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(methods) + 1.8))
    for y, method in enumerate(methods):
        i = data["iqms"][method]
        ax.errorbar([i.point], [y], xerr=[[i.point - i.low], [i.high - i.point]], fmt="D", color="tab:blue", capsize=4)
        seeds = data["seed_scores"][method]
        ax.scatter(seeds, [y] * len(seeds), color="tab:blue", alpha=0.35, s=14)
    floor, top = data["anchors"]
    top_label = NORM_TOP_NOTES.get(data.get("norm_top"), "the rules teacher").removeprefix("the ")
    for value, label, style in ((floor, "always SLOWER", ":"), (top, top_label, "--")):
        if value is not None:
            ax.axvline(value, color="black", linestyle=style, linewidth=1, label=f"{label} ({value:.2f})")
    ax.set_yticks(range(len(methods)), [registry.display(m) for m in methods], fontsize=8)
    ax.set_xlabel("env return (IQM over training seeds, 95% stratified bootstrap interval; dots = seeds)")
    ax.grid(axis="x", alpha=0.3)
    if floor is not None or top is not None:
        ax.legend(fontsize=8, loc="best")
    ax.set_title(f"{data['experiment']}: what each method drives, with its uncertainty", fontsize=9)
    return fig


def _small_multiples(plt, curves: dict[str, dict], metric: str, label: str, experiment: str):
    """One panel per method: mean over seeds, its 95% t band over seeds (collect.py ``mean_curves``) and, lighter,
    the seeds' range; its backbone's baseline dashed in each."""
    methods = sorted(curves, key=registry.rank)
    cols = min(4, len(methods))
    rows = math.ceil(len(methods) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.9 * rows), squeeze=False, sharex=True, sharey=True)
    for ax, method in zip(axes.flat, methods):
        c = curves[method]
        ax.fill_between(c["timesteps"], c[metric + "_lo"], c[metric + "_hi"], color="tab:blue", alpha=0.08)
        if metric + "_band" in c:
            ax.fill_between(c["timesteps"], [m - h for m, h in zip(c[metric], c[metric + "_band"])],
                            [m + h for m, h in zip(c[metric], c[metric + "_band"])], color="tab:blue", alpha=0.25)
        ax.plot(c["timesteps"], c[metric], color="tab:blue", marker="o", ms=3)
        base = curves.get(plain_of(method))
        if base is not None and method != plain_of(method):
            ax.plot(base["timesteps"], base[metric], color="grey", ls="--", lw=1, label=f"{plain_of(method)} mean")
            ax.legend(fontsize=7, loc="lower right")
        ax.set_title(f"{method} ({c['seeds']} seeds)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}k")  # matplotlib wraps it in a FuncFormatter
    for ax in axes.flat[len(methods):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("environment steps")
    for ax in axes[:, 0]:
        ax.set_ylabel(label)
    fig.suptitle(f"Learning curves ({experiment}): {label} on the curve seeds ({CURVE.base}+i), mean, 95% band "
                 "(t interval) and range over training seeds",
                 fontsize=10)
    return fig


def _save(plt, fig, path: Path) -> str:
    """Write ``fig`` to ``path`` atomically and close it; the file's name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.tmp.png"
    fig.tight_layout()
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path.name
