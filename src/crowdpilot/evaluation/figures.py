"""The report's figures, drawn with matplotlib's Agg renderer into PNG bytes.

Each function takes plain numbers (already aggregated by :mod:`crowdpilot.evaluation.report`), builds a
:class:`matplotlib.figure.Figure` directly (no pyplot, no global state) and returns the PNG. The same inputs
give the same bytes: the PNG carries no software or date metadata.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

if TYPE_CHECKING:
    from crowdpilot.evaluation.records import GrowthIteration

DPI = 100


def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


def _colors(n: int) -> list[tuple]:
    """``n`` colours along viridis, dark (first policy) to light (last)."""
    return [colormaps["viridis"](v) for v in np.linspace(0.0, 0.85, max(n, 1))][:n]


def _nice(name: str) -> str:
    return name.replace("_", " ")


def _group_offsets(n: int, width: float) -> np.ndarray:
    """Centre offsets of ``n`` side-by-side items of ``width`` in a group centred on 0."""
    return (np.arange(n) - (n - 1) / 2) * width


def successes_png(counts: Mapping[tuple[str, str, str], tuple[int, int]], policies: Sequence[str],
                  labels: Sequence[str], roads: Sequence[str], scenarios: Sequence[str]) -> bytes:
    """Grouped bars, one subplot per scenario, one group per road, one bar per policy; y = successful attempts.

    ``counts[(scenario, policy, road)]`` is ``(successes, attempts)``; the tick label gives each road's N.
    """
    fig = Figure(figsize=(max(4.5, 1.0 + 0.5 * len(roads) * max(len(policies), 2)) * len(scenarios), 4.2),
                 layout="constrained")
    axes = fig.subplots(1, len(scenarios), squeeze=False)[0]
    colors = _colors(len(policies))
    width = 0.8 / max(len(policies), 1)
    x = np.arange(len(roads))
    offsets = _group_offsets(len(policies), width)
    annotate = len(policies) * len(roads) <= 24
    for ax, scenario in zip(axes, scenarios, strict=True):
        top = 1
        for j, policy in enumerate(policies):
            cells = [counts.get((scenario, policy, road), (0, 0)) for road in roads]
            bars = ax.bar(x + offsets[j], [s for s, _ in cells], width, color=colors[j], edgecolor="black",
                          linewidth=0.5)
            if annotate:
                ax.bar_label(bars, labels=[f"{s}/{n}" if n else "" for s, n in cells], fontsize=7, padding=1)
            top = max([top] + [n for _, n in cells])
        ticks = []
        for road in roads:
            ns = sorted({counts[k][1] for k in ((scenario, p, road) for p in policies) if k in counts})
            if not ns:
                ticks.append(f"{road}\nno attempts")
            else:
                ticks.append(f"{road}\nN={ns[0]}" if len(ns) == 1 else f"{road}\nN={ns[0]}-{ns[-1]}")
        ax.set_xticks(x, ticks)
        ax.set_ylim(0, top * 1.12)
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_title(_nice(scenario))
        ax.set_ylabel("successful attempts")
        ax.grid(axis="y", alpha=0.3)
    handles = [Patch(facecolor=c, edgecolor="black", linewidth=0.5) for c in colors]
    fig.legend(handles, list(labels), loc="outside lower center", ncols=min(len(policies), 5), fontsize=8)
    return _png(fig)


def trend_png(rates: Mapping[str, Sequence[tuple[int, int]]], labels: Sequence[str],
              intervals: Mapping[str, Sequence[tuple[float, float]]]) -> bytes:
    """Success rate per policy (x, in the order of ``labels``), one line per series of ``rates``
    (a scenario, or "all"), with each point's interval as an error bar.

    ``rates[name][j]`` is ``(successes, attempts)`` of policy j and ``intervals[name][j]`` its
    (lo, hi) in 0..1; a point without attempts is left out. Series are nudged sideways so their
    bars do not overlap.
    """
    fig = Figure(figsize=(max(6.0, 1.4 * len(labels) + 2.5), 4.8), layout="constrained")
    ax = fig.subplots()
    names = list(rates)
    x = np.arange(len(labels), dtype=float)
    nudge = _group_offsets(len(names), 0.06)
    for k, name in enumerate(names):
        every = name == "all"
        color = "black" if every else colormaps["tab10"](k % 10)
        pts = [(x[j] + nudge[k], s / n, lo, hi) for j, ((s, n), (lo, hi))
               in enumerate(zip(rates[name], intervals[name], strict=True)) if n]
        if not pts:
            continue
        px, py, lo, hi = (np.array(v) for v in zip(*pts, strict=True))
        ax.errorbar(px, py, yerr=np.vstack([py - lo, hi - py]), fmt="-o", color=color, capsize=3,
                    linewidth=2.2 if every else 1.2, markersize=6 if every else 4,
                    label="all scenarios" if every else _nice(name))
    ax.set_xticks(x, [str(lb) for lb in labels], fontsize=8)
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("success rate (95% interval)")
    ax.grid(axis="y", alpha=0.3)
    handles, names = ax.get_legend_handles_labels()
    if handles:
        fig.legend(handles, names, loc="outside lower center", ncols=min(len(names), 5), fontsize=8)
    return _png(fig)


def twi_png(samples: Mapping[tuple[str, str, str], Sequence[tuple[float, bool]]],
            walk_s: Mapping[tuple[str, str], float], policies: Sequence[str], labels: Sequence[str],
            roads: Sequence[str], scenarios: Sequence[str]) -> bytes:
    """Box plots of time without intervention (s), one subplot per scenario, one group per road, one box per policy.

    ``samples[(scenario, policy, road)]`` holds ``(twi_s, censored)`` per attempt: points overlay the boxes,
    white where censored (no takeover, a lower bound). ``walk_s[(scenario, road)]`` is drawn as a dashed line.
    """
    fig = Figure(figsize=(max(4.5, 1.0 + 0.5 * len(roads) * max(len(policies), 2)) * len(scenarios), 4.2),
                 layout="constrained")
    axes = fig.subplots(1, len(scenarios), squeeze=False)[0]
    colors = _colors(len(policies))
    width = 0.8 / max(len(policies), 1)
    offsets = _group_offsets(len(policies), width)
    for ax, scenario in zip(axes, scenarios, strict=True):
        for i, road in enumerate(roads):
            for j, policy in enumerate(policies):
                points = samples.get((scenario, policy, road), [])
                if not points:
                    continue
                pos = i + offsets[j]
                values = [t for t, _ in points]
                box = ax.boxplot([values], positions=[pos], widths=width * 0.8, patch_artist=True, showfliers=False,
                                 manage_ticks=False, medianprops={"color": "black"})
                for patch in box["boxes"]:
                    patch.set_facecolor((*colors[j][:3], 0.45))
                jitter = _group_offsets(len(points), width * 0.5 / max(len(points), 1))
                for (t, censored), dx in zip(points, jitter, strict=True):
                    ax.scatter([pos + dx], [t], s=16, zorder=3, linewidths=0.8,
                               facecolors="white" if censored else [colors[j]], edgecolors="black")
            if (scenario, road) in walk_s:
                ax.hlines(walk_s[(scenario, road)], i - 0.45, i + 0.45, colors="black", linestyles="--", zorder=4)
        ax.set_xticks(np.arange(len(roads)), list(roads))
        ax.set_xlim(-0.6, len(roads) - 0.4)
        ax.set_ylim(bottom=0)
        ax.set_title(_nice(scenario))
        ax.set_ylabel("time without intervention (s)")
        ax.grid(axis="y", alpha=0.3)
    handles = [Patch(facecolor=(*c[:3], 0.45), edgecolor="black") for c in colors]
    handles += [Line2D([], [], color="black", linestyle="--"),
                Line2D([], [], marker="o", linestyle="", markerfacecolor="grey", markeredgecolor="black"),
                Line2D([], [], marker="o", linestyle="", markerfacecolor="white", markeredgecolor="black")]
    names = [*labels, "walking time", "taken over", "censored (no takeover; lower bound)"]
    fig.legend(handles, names, loc="outside lower center", ncols=min(len(names), 5), fontsize=8)
    return _png(fig)


def dataset_png(iterations: Sequence[GrowthIteration] | None, subtasks: Sequence[str],
                held: Sequence[Mapping] = ()) -> bytes:
    """Dataset size in frames per DAgger iteration: cumulative D_h and D_g per sub-task (left), frames added
    (middle), and with ``held`` D_h held to the situations (right).

    ``iterations``: growth.json's, cumulative and added frames per dataset; None draws a "no DAgger run"
    notice. Each of ``held`` has ``iteration``, ``driving`` and ``warm_start`` (meta-controller mistakes
    on that iteration's frames) and ``ratio`` (or None).
    """
    if iterations is None:
        fig = Figure(figsize=(8.0, 2.0), layout="constrained")
        ax = fig.subplots()
        ax.axis("off")
        ax.text(0.5, 0.5, "no DAgger run (no growth.json)", ha="center", va="center", fontsize=14)
        return _png(fig)
    fig = Figure(figsize=(15.0 if held else 11.0, 4.2), layout="constrained")
    axes = fig.subplots(1, 3 if held else 2)
    left, right = axes[0], axes[1]
    its = [it.iteration for it in iterations]
    colors = [colormaps["tab10"](k) for k in range(len(subtasks))]
    left.plot(its, [it.d_h for it in iterations], "-o", color="black", linewidth=2, label="D_h (meta-controller)")
    for sub, c in zip(subtasks, colors, strict=True):
        left.plot(its, [it.d_g.get(sub, 0) for it in iterations], "-o", color=c, label=f"D_g {_nice(sub)}")
    left.set_title("cumulative frames")
    left.set_ylim(bottom=0)
    series = [("D_h", "black", [it.added_d_h for it in iterations])]
    series += [(f"D_g {_nice(s)}", c, [it.added_d_g.get(s, 0) for it in iterations])
               for s, c in zip(subtasks, colors, strict=True)]
    width = 0.8 / len(series)
    x = np.arange(len(its))
    for (name, c, values), dx in zip(series, _group_offsets(len(series), width), strict=True):
        right.bar(x + dx, values, width, color=c, label=name)
    positive = [v for _, _, values in series for v in values if v > 0]
    if positive and max(positive) / min(positive) > 50:
        right.set_yscale("log")
    right.set_xticks(x, [str(i) for i in its])
    right.set_title("frames added per iteration")
    for ax in (left, right):
        ax.set_xlabel("iteration (0 = demonstrations)")
        ax.set_ylabel("frames")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(axis="y", alpha=0.3)
    if held:
        ax = axes[2]
        x = np.arange(len(held))
        warm = [r["warm_start"] for r in held]
        ax.bar(x - 0.2, warm, 0.4, color="0.7", label="the warm start")
        ax.bar(x + 0.2, [r["driving"] for r in held], 0.4, color="black", label="the policy that drove")
        for k, r in enumerate(held):
            if r["ratio"] is not None:
                ax.annotate(f"{r['ratio']:.2f}", (k + 0.2, r["driving"]), ha="center", va="bottom", fontsize=9,
                            xytext=(0, 2), textcoords="offset points")
        ax.set_xticks(x, [str(r["iteration"]) for r in held])
        ax.set_xlabel("learner iteration (its frames)")
        ax.set_ylabel("meta-controller mistakes on them")
        ax.set_title("D_h held to the situations (ratio)")
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    handles, names = left.get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncols=min(len(names), 5), fontsize=8)
    return _png(fig)


def baselines_png(methods: Sequence[tuple[str, Sequence[float], Sequence[float]]], ylabel: str) -> bytes:
    """Success rate (0..1) against cumulative expert-labelled frames, one line per ``(label, frames, rates)``."""
    fig = Figure(figsize=(7.5, 4.5), layout="constrained")
    ax = fig.subplots()
    for k, (label, frames, rates) in enumerate(methods):
        ax.plot(frames, rates, "-o", color=colormaps["tab10"](k % 10), label=label)
    ax.set_xlabel("cumulative expert-labelled frames")
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    if methods:
        ax.legend(fontsize=8)
    return _png(fig)
