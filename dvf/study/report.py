"""The study's report: OUT/study.md and its figures in OUT/img, from the stages' results (dvf/study/pipeline.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from dvf.config import ALGORITHMS
from dvf.results import mean_ci95
from dvf.study import audit, runs

NAMES = {"global": "global reward", "local": "local", "dreward": "dist. reward", "dvf": "dist. value fn"}
FEATURES = {"citiless_share": "share of city-less distributors", "longest_citiless_path": "longest city-less path",
            "providers_per_distributor": "providers per distributor", "all_min_cost": "scarcity (cost at all-minimum)"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _handle(**style):
    """A legend entry drawn in no axes."""
    from matplotlib.lines import Line2D

    return Line2D([], [], ls="", **style)


def _ci(values) -> str:
    m, h = mean_ci95(values)
    if m is None:
        return "-"
    return f"{m:.2f}" + (f" ± {h:.2f}" if h is not None else "")


def _cell(rows: list[dict], grid: str, alg: str, eps: str) -> list[float]:
    return [r["eval"][eps]["mean"] for r in rows if r["grid"] == grid and r["algorithm"] == alg]


def _ranks(rows: list[dict], grid: str, eps: str) -> tuple[str, ...]:
    means = {a: float(np.mean(_cell(rows, grid, a, eps))) for a in ALGORITHMS}
    return tuple(sorted(means, key=means.get))


def _bucket_labels(episode_steps: int) -> list[str]:
    return [f"{lo}-{hi - 1}" for lo, hi in runs.bucket_edges(episode_steps)]


def _zeros_at_foot(ax, x, values, **style) -> bool:
    """Mark values <= 0 (none on a log axis) with a downward triangle at the axis' foot; True if there were any."""
    x, v = np.asarray(x, dtype=float), np.asarray(values, dtype=float)
    zero = v <= 0
    if zero.any():
        ax.plot(x[zero], np.full(zero.sum(), 0.03), "v", transform=ax.get_xaxis_transform(), clip_on=False, **style)
    return bool(zero.any())


def buckets_figure(labels: list[str], bars: dict[str, dict[str, np.ndarray]], floors: dict[str, np.ndarray],
                   eps: str):
    """Figure 1: per grid, each algorithm's mean cost per tick in each bucket of episode ticks, and the ideal walk.

    bars[grid][algorithm] and floors[grid] hold one mean per bucket. A log axis has no 0: a bucket that
    costs 0 gets a triangle at the axis' foot instead of a bar or mark.
    """
    plt = _plt()
    fig, axes = plt.subplots(1, len(floors), figsize=(3.2 * len(floors), 3.9), sharey=True, squeeze=False,
                             layout="constrained")
    x = np.arange(len(labels))
    zero = False
    for ax, (g, fl) in zip(axes[0], floors.items(), strict=True):
        for k, a in enumerate(ALGORITHMS):
            b = np.asarray(bars[g][a], dtype=float)
            xs = x + (k - 1.5) * 0.18
            ax.bar(xs[b > 0], b[b > 0], 0.18, color=f"C{k}", label=NAMES[a])
            zero |= _zeros_at_foot(ax, xs, b, color=f"C{k}", ms=5)
        fl = np.asarray(fl, dtype=float)
        ax.plot(x[fl > 0], fl[fl > 0], "k_", markersize=14, mew=2, label="ideal walk")
        zero |= _zeros_at_foot(ax, x, fl, color="k", ms=7)
        ax.set_yscale("log")
        ax.set_xticks(x, labels, fontsize=8)
        ax.set_title(f"grid {g}")
        ax.set_xlabel("time within the episode (ticks)")
    axes[0, 0].set_ylabel("mean cost per tick (V)")
    handles, names = axes[0, 0].get_legend_handles_labels()
    if zero:
        handles.append(_handle(color="k", marker="v", ms=7))
        names.append("0 (below the log axis)")
    fig.suptitle(f"Where the evaluation cost is: mean cost per tick by time within the episode (exploration {eps})",
                 fontsize=10)
    fig.legend(handles, names, loc="outside lower center", ncol=len(names), fontsize=8, frameon=False)
    return fig


def section_cost(plan, floors: dict, table: list[dict], img: Path, cmd: str) -> list[str]:
    """Where the cost is: buckets of episode ticks, both evaluation explorations, and the ideal-walk floor."""
    e1, e0 = (f"{e:g}" for e in plan.eval_epsilons[:2])
    labels = _bucket_labels(plan.protocol.episode_steps)
    out = ["## 1. Where the cost is", "",
           f"Mean cost per tick of the evaluation phase, {plan.trials} trials each: overall with evaluation "
           f"exploration {e1} (the paper's; Table 1) and {e0} (greedy), and by tick within the episode "
           f"(exploration {e1}). The ideal walk moves every resistor one level per tick straight to the "
           "oracle's best static setting from the same resets, and holds it: no policy of our reading does "
           "better without a better setting. `share 0-9` is the part of the evaluation cost paid in the first "
           "ten ticks of the episodes.", "",
           f"| grid | algorithm | eval, ε={e1} | eval, ε={e0} | " + " | ".join(f"ticks {b}" for b in labels)
           + " | share 0-9 |", "|---|---|---|---|" + "---|" * len(labels) + "---|"]
    n_first = sum(1 for lo, _ in runs.bucket_edges(plan.protocol.episode_steps) if lo < 10)
    steps = plan.protocol.episode_steps
    widths = np.array([hi - lo for lo, hi in runs.bucket_edges(steps)], dtype=float)
    for g, fl in floors.items():
        fb = np.array(fl["buckets"])
        out.append(f"| {g} | ideal walk | {fl['mean']:.3f} | {fl['mean']:.3f} | "
                   + " | ".join(f"{x:.3f}" for x in fb)
                   + f" | {(fb[:n_first] * widths[:n_first]).sum() / max((fb * widths).sum(), 1e-12):.0%} |")
        for a in ALGORITHMS:
            rs = [r for r in table if r["grid"] == g and r["algorithm"] == a]
            b = np.mean([r["eval"][e1]["buckets"] for r in rs], axis=0)
            share = (b[:n_first] * widths[:n_first]).sum() / max((b * widths).sum(), 1e-12)
            out.append(f"| {g} | {NAMES[a]} | {_ci(_cell(table, g, a, e1))} | {_ci(_cell(table, g, a, e0))} | "
                       + " | ".join(f"{x:.2f}" for x in b) + f" | {share:.0%} |")
    bars = {g: {a: np.mean([r["eval"][e1]["buckets"] for r in table if r["grid"] == g and r["algorithm"] == a],
                           axis=0) for a in ALGORITHMS} for g in floors}
    fig = buckets_figure(labels, bars, {g: np.asarray(fl["buckets"], dtype=float) for g, fl in floors.items()}, e1)
    fig.savefig(img / "study_buckets.png", dpi=110)
    _plt().close(fig)
    out += ["", "![cost by tick within the episode](img/study_buckets.png)", "",
            f"Figure 1: `{cmd}` (stages 1-2). Bars: each algorithm; black marks: the ideal walk.", ""]
    for g, fl in floors.items():
        dvf = np.mean(_cell(table, g, "dvf", e1))
        greedy = np.mean(_cell(table, g, "dvf", e0))
        out.append(f"* **{g}**: the ideal walk pays {fl['mean']:.3f} per tick (best static setting "
                   f"{fl['best_cost']:.3f}, {fl['method']}), so {fl['mean'] - fl['best_cost']:.3f} of any policy's "
                   f"cost is the reset transient; the distributed value function pays {dvf:.2f} with exploration "
                   f"{e1} and {greedy:.2f} greedy.")
    return out + [""]


def _median_split(trials: list[dict]) -> tuple[list[dict], list[dict]]:
    costs = sorted(t["eval_avg_cost"] for t in trials)
    cut = costs[(len(costs) - 1) // 2]
    return [t for t in trials if t["eval_avg_cost"] <= cut], [t for t in trials if t["eval_avg_cost"] > cut]


def _node_rows(group: list[dict], label: str, lines: list[list[str]], best: list[int]) -> list[str]:
    out = []
    for i, n0 in enumerate(group[0]["nodes"]):
        def m(key, g=group, i=i):
            return float(np.mean([t["nodes"][i][key] for t in g]))
        at = np.mean([t["nodes"][i]["eval_at_best_share"] for t in group], axis=0)
        lines_s = ", ".join(f"{'-'.join(lines[x])}@{best[x]} {s:.0%}" for x, s in zip(n0["lines"], at, strict=True))
        out.append(f"| {label} | {n0['node']} | {n0['states']} x {n0['actions']} | {m('states_visited'):.0f} | "
                   f"{m('entries_updated'):.0f} | {m('visits_per_visited_state'):.0f} | "
                   f"{m('eval_greedy_never_updated_share'):.1%} | {m('eval_value_mean'):.1f} | "
                   f"{m('eval_reward_mean'):.2f} | "
                   f"{lines_s} |")
    return out


def section_c(plan, diag: dict, abl: dict, table: list[dict], cmd: str) -> list[str]:
    """Why dvf fails on C: its nodes in good and failed trials, and the intervention."""
    e1 = f"{plan.eval_epsilons[0]:g}"
    base, inter = diag["dvf"], diag["dvf, f_self_weight = 0"]
    good, bad = _median_split(base)
    out = ["## 2. Why the distributed value function fails on C", "",
           "Grid C's east district (C5, C6, C7) is fed only through the city-less corridor D2-D3-D4. Under "
           "the distributed value function a corridor node's reward is always 0, so everything it learns about "
           "the east comes through F: V_i is the average of its own value and its neighbours'. Each hop of "
           "the corridor divides what the east's shortfall does to a value by 1 + deg = 3 (and discounts it "
           "once), so by D2 the signal is a few per cent of the east's. **Hypothesis**: the corridor lines "
           "drift because averaging in the node's own (reward-free) value attenuates the east's signal; "
           "weighing only the neighbours (learning.f_self_weight = 0) halves instead of thirds it per hop, "
           "and should bring the corridor's lines to the oracle's levels more often and lower the cost.", "",
           f"Per node, the mean over the {len(good)} better and {len(bad)} worse trials (split at the median "
           "evaluation cost): visits while learning, and in evaluation the share of greedy choices that fell "
           "on a Q entry never updated, the mean V of the states held, the mean reward, and per line (ends @ the "
           "oracle's level) the share of evaluation ticks it was at that level.", "",
           "| trials | node | states x actions | states visited | entries updated | visits per visited state | "
           "greedy eval choices on never-updated entries | mean V | mean reward | lines at the oracle's level |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    lines, best = diag["lines"], diag["best_level"]
    cost = lambda g: _ci([t["eval_avg_cost"] for t in g])  # noqa: E731
    out += _node_rows(good, f"better ({cost(good)})", lines, best)
    out += _node_rows(bad, f"worse ({cost(bad)})", lines, best)
    out += _node_rows(inter, f"f_self_weight = 0 ({cost(inter)})", lines, best)
    glob = float(np.mean(_cell(table, "C", "global", e1)))
    out += ["", f"Table: `{cmd}` (stage 3).", "", *_c_findings(base, inter, good, bad, glob), ""]
    fs = abl.get("f-self-0")
    if fs:
        out.append(f"The ablation of section 3 runs the same change on every grid: grid C's distributed value "
                   f"function there is {_ci(_cell(fs, 'C', 'dvf', e1))}.")
    return out + [""]


def _c_findings(base: list[dict], inter: list[dict], good: list[dict], bad: list[dict], glob: float) -> list[str]:
    """The bullets of section 2: untried actions, the corridor, the values' chain, the intervention."""
    corridor = [i for i, n in enumerate(base[0]["nodes"]) if n["node"] in ("D2", "D3", "D4")]

    def corridor_at_best(trials):
        return float(np.mean([np.mean(t["nodes"][i]["eval_at_best_share"]) for t in trials for i in corridor]))

    never = float(np.mean([n["eval_greedy_never_updated_share"] for t in base for n in t["nodes"]]))
    m_base, h_base = mean_ci95([t["eval_avg_cost"] for t in base])
    m_int, h_int = mean_ci95([t["eval_avg_cost"] for t in inter])
    apart = h_base is not None and h_int is not None and m_int + h_int < m_base - h_base
    p_welch = audit.welch_p([t["eval_avg_cost"] for t in base], [t["eval_avg_cost"] for t in inter])
    names = [n["node"] for n in base[0]["nodes"]]

    def chain(trials):
        return ", ".join(f"{names[i]} {np.mean([t['nodes'][i]['eval_value_mean'] for t in trials]):.1f}"
                         for i in reversed(range(len(names))))
    held = m_int < m_base and corridor_at_best(inter) > corridor_at_best(base)
    cost = lambda g: _ci([t["eval_avg_cost"] for t in g])  # noqa: E731
    return [f"* {never:.1%} of the greedy evaluation choices (mean over nodes) fell on a never-updated entry: "
            + ("too few for untried actions that look best (tables start at 0, every reward is <= 0) to be "
               "the cause." if never < 0.05 else "enough for untried actions, which look best from a table at 0, "
                                                 "to matter."),
            f"* The corridor's lines (D2, D3, D4) sit at the oracle's level {corridor_at_best(good):.0%} of the "
            f"time in the better trials and {corridor_at_best(bad):.0%} in the worse ones.",
            f"* The east's shortfall fades along the chain of values: mean V held in evaluation, east to west, "
            f"{chain(base)}; with F weighing only the neighbours {chain(inter)}.",
            f"* **Intervention**: with F weighing only the neighbours the cost on C is {cost(inter)} against "
            f"{cost(base)} (global reward {glob:.2f}); the corridor's lines sit at the oracle's level "
            f"{corridor_at_best(inter):.0%} of the time against {corridor_at_best(base):.0%}"
            + (" (the two cost intervals do not overlap" if apart else " (the two cost intervals overlap")
            + f"; Welch's t-test p = {p_welch:.2g})"
            + ". The hypothesis " + ("holds: both move the predicted way." if held else "does not hold up: they do "
                                     "not both move the predicted way.")]


def section_ablations(plan, table: list[dict], abl: dict, img: Path, cmd: str) -> list[str]:
    """Table 1 under each ablation, with ranks against the paper's."""
    from dvf.study.pipeline import ABLATIONS, PAPER_RANKS

    e1 = f"{plan.eval_epsilons[0]:g}"
    out = ["## 3. Ablations of what the paper leaves open", "",
           f"Each row changes one choice (a field of `[learning]`, docs/model.md) and reruns Table 1: four "
           f"grids, {plan.trials} trials, evaluation exploration {e1}. `ranks` lists the algorithms from lowest "
           "cost; ✓ where they are the paper's ranks (on C and D its costs of the distributed value function are "
           "lost, its rank 1 survives).", "",
           "| variant | what changes | grid | global reward | local | dist. reward | dist. value fn | ranks | |",
           "|---|---|---|---|---|---|---|---|---|"]
    matches = {}
    for name, rows in [("default", table), *abl.items()]:
        what = "the reading of docs/model.md" if name == "default" else ABLATIONS[name][0]
        ok = 0
        for g in PAPER_RANKS:
            rk = _ranks(rows, g, e1)
            hit = rk == PAPER_RANKS[g]
            ok += hit
            cells = " | ".join(_ci(_cell(rows, g, a, e1)) for a in ALGORITHMS)
            out.append(f"| {name} | {what} | {g} | {cells} | {' < '.join(rk)} | {'✓' if hit else ''} |")
            what = ""
        matches[name] = ok
    best = max(matches, key=matches.get)
    _plot_ablations(plan, {"default": table, **abl}, img)
    out += ["", f"Table: `{cmd}` (stage 4).", "", "![Table 1 under each ablation](img/study_ablations.png)", "",
            f"Figure 3: `{cmd}` (stage 4). Mean evaluation cost and 95 % CI per variant, grid and algorithm.", "",
            "Grids whose ranks are the paper's, per variant: "
            + ", ".join(f"{n} {k}/4" for n, k in matches.items()) + ".",
            (f"**{best}** reproduces the paper's ranks on all four grids." if matches[best] == 4 else
             f"No variant reproduces the paper's ranks on all four grids (the most: {best}, {matches[best]}/4), "
             "so no preset of them ships: every reading here leaves at least one grid ranked otherwise."), ""]
    return out


def _plot_ablations(plan, by_variant: dict[str, list[dict]], img: Path) -> None:
    """Figure 3: every variant's four algorithms on each grid, mean and CI."""
    from dvf.study.pipeline import PAPER_RANKS

    e1 = f"{plan.eval_epsilons[0]:g}"
    stats = {v: {g: {a: mean_ci95(_cell(rows, g, a, e1)) for a in ALGORITHMS} for g in PAPER_RANKS}
             for v, rows in by_variant.items()}
    fig = ablations_figure(stats, e1)
    fig.savefig(img / "study_ablations.png", dpi=110)
    _plt().close(fig)


def ablations_figure(stats: dict[str, dict[str, dict[str, tuple[float | None, float | None]]]], eps: str):
    """Figure 3: stats[variant][grid][algorithm] = (mean, 95 % half-width), a panel per grid, log scale.

    Where a confidence interval reaches 0 or below (no such point on a log axis), its bar runs to the
    panel's foot and ends in a downward triangle.
    """
    plt = _plt()
    names = list(stats)
    grids = list(next(iter(stats.values())))
    fig, axes = plt.subplots(len(grids), 1, figsize=(9.0, 2.3 * len(grids) + 1.2), sharex=True, squeeze=False,
                             layout="constrained")
    x = np.arange(len(names))
    cut = False
    for ax, g in zip(axes[:, 0], grids, strict=True):
        pts = []
        for k, a in enumerate(ALGORITHMS):
            m = np.array([np.nan if stats[v][g][a][0] is None else stats[v][g][a][0] for v in names], dtype=float)
            h = np.array([stats[v][g][a][1] or 0.0 for v in names], dtype=float)
            pts.append((k, m, h))
        pos = np.concatenate([np.r_[m[m > 0], (m - h)[(m - h) > 0]] for _, m, h in pts])
        top = np.concatenate([(m + h)[m > 0] for _, m, h in pts])
        foot = pos.min() / 2 if pos.size else 1e-3
        ax.set_ylim(foot, top.max() * 1.6 if top.size else 1.0)
        for k, m, h in pts:
            xs = x + (k - 1.5) * 0.15
            ok = m > 0
            low = np.where(m - h > 0, h, m - foot)  # a CI through 0 runs to the foot
            ax.errorbar(xs[ok], m[ok], yerr=[low[ok], h[ok]], fmt="o", ms=3, capsize=2, color=f"C{k}",
                        label=NAMES[ALGORITHMS[k]])
            through = ok & (m - h <= 0)
            if through.any():
                cut = True
                ax.plot(xs[through], np.full(through.sum(), foot), "v", color=f"C{k}", ms=5, clip_on=False)
        ax.set_yscale("log")
        ax.set_title(f"grid {g}", loc="left", fontsize=9)
        ax.set_ylabel("cost per tick (V)")
        ax.grid(axis="y", alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if cut:
        handles.append(_handle(color="0.3", marker="v", ms=5))
        labels.append("95 % CI reaches 0 (off the log axis)")
    axes[-1, 0].set_xticks(x, names, rotation=30, ha="right", fontsize=8)
    axes[-1, 0].set_xlabel("variant (one choice of [learning] changed)")
    fig.suptitle(f"Table 1 under each ablation: mean evaluation cost per tick and 95 % CI (exploration {eps})",
                 fontsize=10)
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=8, frameon=False)
    return fig


def section_audit(plan, rows: list[dict], img: Path, cmd: str) -> list[str]:
    """Win rates of dvf on generated grids and how its margin follows the grids' features."""
    from dvf.study.pipeline import FAMILIES

    others = [a for a in ALGORITHMS if a != "dvf"]
    out = ["## 4. The claim, audited", "",
           f"{plan.audit_grids} generated grids per family (`dvf gen`: 3-6 distributors, city shares 1/2, 3/4 "
           f"and 1, one or two providers, seeds 0-{plan.audit_grids - 1}), the four algorithms with "
           f"{plan.audit_trials} trials each, the full protocol of section 1. The distributed value function "
           "wins on a grid where its mean evaluation cost is below the other's. Win rates with 95 % Wilson "
           "intervals:", "",
           "| family | grids | vs " + " | vs ".join(NAMES[a] for a in others) + " | best of all four |",
           "|---|---|" + "---|" * len(others) + "---|"]
    verdicts = []
    for fam in [*FAMILIES, "all"]:
        rs = [r for r in rows if fam == "all" or r["family"] == fam]
        cells = []
        for a in others:
            cell, lo, hi = _wins(rs, lambda r, a=a: r["cost"]["dvf"] < r["cost"][a])
            cells.append(cell)
            verdicts.append((fam, a, lo, hi))
        best, _, _ = _wins(rs, lambda r: min(r["cost"], key=r["cost"].get) == "dvf")
        out.append(f"| {fam} | {len(rs)} | " + " | ".join(cells) + f" | {best} |")
    firsts = {a: sum(min(r["cost"], key=r["cost"].get) == a for r in rows) for a in ALGORITHMS}
    out += ["", "Lowest cost of the four, grids won by each: "
            + ", ".join(f"{NAMES[a]} {firsts[a]}" for a in sorted(firsts, key=firsts.get, reverse=True)) + ".",
            "", f"Table: `{cmd}` (stage 5).", "",
            "How the margin (other - dvf) / max(other, dvf), positive where dvf costs less, follows each feature: "
            "Spearman's rank correlation over all grids (p-value).", "",
            "| feature | " + " | ".join(f"vs {NAMES[a]}" for a in others) + " |", "|---|" + "---|" * len(others)]
    for f, label in FEATURES.items():
        cells = []
        for a in others:
            rho, pv = audit.spearman([r[f] for r in rows], [audit.margin(r["cost"][a], r["cost"]["dvf"]) for r in rows])
            cells.append("-" if math.isnan(rho) else f"{rho:+.2f} ({pv:.2g})")
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    out += ["", "Win rate by the longest city-less path:", "",
            "| longest city-less path | grids | " + " | ".join(f"vs {NAMES[a]}" for a in others) + " |",
            "|---|---|" + "---|" * len(others)]
    for lp in sorted({r["longest_citiless_path"] for r in rows}):
        rs = [r for r in rows if r["longest_citiless_path"] == lp]
        cells = [_wins(rs, lambda r, a=a: r["cost"]["dvf"] < r["cost"][a])[0] for a in others]
        out.append(f"| {lp} | {len(rs)} | " + " | ".join(cells) + " |")
    _plot_audit(rows, others, img)
    out += ["", "![margins on generated grids](img/study_audit.png)", "",
            f"Figure 2: `{cmd}` (stage 5). One point per generated grid.", "", "**Where the claim holds**:"]
    for fam, a, lo, hi in verdicts:
        state = ("holds (the interval is above 1/2)" if lo > 0.5 else "fails (the interval is below 1/2)" if hi < 0.5
                 else "is not decided (the interval contains 1/2)")
        out.append(f"* {fam}: dvf beating {NAMES[a]} {state}.")
    return out + [""]


def _wins(rows: list[dict], won) -> tuple[str, float, float]:
    """'w/n = p [lo, hi]' of the rows where won(row), and the Wilson interval's ends."""
    w = sum(bool(won(r)) for r in rows)
    p, lo, hi = audit.wilson(w, len(rows))
    return f"{w}/{len(rows)} = {p:.0%} [{lo:.0%}, {hi:.0%}]", lo, hi


def _plot_audit(rows: list[dict], others: list[str], img: Path) -> None:
    """Figure 2: each grid's margin against its longest city-less path, per opponent."""
    fig = audit_figure(rows, others)
    fig.savefig(img / "study_audit.png", dpi=110)
    _plt().close(fig)


def audit_figure(rows: list[dict], others: list[str]):
    """Figure 2: a panel per opponent, one point per generated grid (family, longest city-less path, cost)."""
    from dvf.study.pipeline import FAMILIES

    plt = _plt()
    fig, axes = plt.subplots(1, len(others), figsize=(4.0 * len(others), 3.9), sharey=True, squeeze=False,
                             layout="constrained")
    rng_x = np.linspace(-0.12, 0.12, 7)
    for ax, a in zip(axes[0], others, strict=True):
        for k, fam in enumerate(FAMILIES):
            rs = [r for r in rows if r["family"] == fam]
            x = np.array([r["longest_citiless_path"] for r in rs], dtype=float) + rng_x[(2 * k) % 7]
            ax.scatter(x, [audit.margin(r["cost"][a], r["cost"]["dvf"]) for r in rs], s=12, label=fam, alpha=0.7)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_title(f"dist. value fn vs {NAMES[a]}", fontsize=10)
        ax.set_xlabel("longest city-less path (distributors)")
    axes[0, 0].set_ylabel("margin (share of the larger cost)")
    fig.suptitle("Generated grids: (other - dvf) / max(other, dvf), > 0 where dvf costs less", fontsize=10)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, [f"family {x}" for x in labels], loc="outside lower center", ncol=len(labels), fontsize=8,
               frameon=False)
    return fig


def _paired_wins(rows: list[dict], other: str) -> tuple[int, int]:
    """Trials where dvf's evaluation cost is below `other`'s in the same trial, and the trials, over rows."""
    pairs = [(d, o) for r in rows for d, o in zip(r["trials"]["dvf"], r["trials"][other], strict=True)]
    return sum(d < o for d, o in pairs), len(pairs)


def _best_trials(rows: list[dict]) -> tuple[int, int]:
    """Trials where dvf's cost is the lowest of the four, and the trials."""
    won = n = 0
    for r in rows:
        for costs in zip(*(r["trials"][a] for a in ALGORITHMS), strict=True):
            won += min(range(len(costs)), key=costs.__getitem__) == ALGORITHMS.index("dvf")
            n += 1
    return won, n


def _wilson_cell(won: int, n: int) -> tuple[str, float, float]:
    p, lo, hi = audit.wilson(won, n)
    return f"{won}/{n} = {p:.0%} [{lo:.0%}, {hi:.0%}]", lo, hi


def section_feeders(plan, rows: list[dict], cmd: str) -> list[str]:
    """The claim on the shipped real feeders and generated 64-distributor trees: costs, ranks, paired win rates."""
    from dvf.study.pipeline import REAL_FEEDERS, TREE_SIZE

    others = [a for a in ALGORITHMS if a != "dvf"]
    trees = [r for r in rows if r["kind"] == "generated"]
    shares = ", ".join(dict.fromkeys(f"{r['city_share']:g}" for r in trees))
    seeds = "seed 0" if len(trees) == 1 else f"seeds 0-{len(trees) - 1}"
    out = ["## 5. The claim on real feeders and large trees", "",
           f"The shipped real feeders ({', '.join(f'`{f}`' for f in REAL_FEEDERS)}, imported by `dvf import`; "
           f"docs/large-grids.md) and {len(trees)} generated tree{'s' if len(trees) != 1 else ''} of {TREE_SIZE} "
           f"distributors (`dvf gen --family tree --distributors {TREE_SIZE} --branching 3`, {seeds}, city "
           f"shares {shares} in turn), the four algorithms with {plan.feeder_trials} trials each, the protocol of "
           "section 1. Mean evaluation cost per tick with its 95 % CI, and the ranks from lowest cost:", "",
           "| grid | distributors | lines | city-less share | " + " | ".join(NAMES[a] for a in ALGORITHMS)
           + " | ranks |", "|---|---|---|---|" + "---|" * len(ALGORITHMS) + "---|"]
    for r in rows:
        means = {a: float(np.mean(r["trials"][a])) for a in ALGORITHMS}
        out.append(f"| {r['grid']} | {r['distributors']} | {r['lines']} | {r['citiless_share']:.0%} | "
                   + " | ".join(_ci(r["trials"][a]) for a in ALGORITHMS)
                   + f" | {' < '.join(sorted(means, key=means.get))} |")
    out += ["", f"Table: `{cmd}` (stage 6).", "",
            "The four algorithms' runs of one trial share its random streams (the same resets), so each trial "
            "is a pair: the distributed value function wins it against another algorithm where its evaluation "
            "cost in that trial is the lower. Win rates over the trials, with 95 % Wilson intervals:", "",
            "| grids | trials | vs " + " | vs ".join(NAMES[a] for a in others) + " | lowest of all four |",
            "|---|---|" + "---|" * len(others) + "---|"]
    pooled = [("real feeders", [r for r in rows if r["kind"] == "real"]),
              (f"{TREE_SIZE}-distributor trees", trees), ("all", rows)]
    verdicts = []
    for label, rs in [(r["grid"], [r]) for r in rows] + pooled:
        if not rs:
            continue
        cells = []
        for a in others:
            cell, lo, hi = _wilson_cell(*_paired_wins(rs, a))
            cells.append(cell)
            if (label, rs) in pooled:
                verdicts.append((label, a, lo, hi))
        n = sum(len(r["trials"]["dvf"]) for r in rs)
        out.append(f"| {label} | {n} | " + " | ".join(cells) + f" | {_wilson_cell(*_best_trials(rs))[0]} |")
    out += ["", f"Table: `{cmd}` (stage 6).", "", "**Where the claim holds** on these grids (pooled trials):"]
    for label, a, lo, hi in verdicts:
        state = ("holds (the interval is above 1/2)" if lo > 0.5 else "fails (the interval is below 1/2)" if hi < 0.5
                 else "is not decided (the interval contains 1/2)")
        out.append(f"* {label}: dvf beating {NAMES[a]} {state}.")
    return out + [""]


def write_report(out: Path, plan, quick: bool, floors: dict, table: list[dict], diag: dict, abl: dict,
                 aud: list[dict], wall_s: float, feeders: list[dict] | None = None) -> Path:
    """Write OUT/study.md and OUT/img/*.png; returns the report's path."""
    img = out / "img"
    img.mkdir(parents=True, exist_ok=True)
    cmd = f"dvf study{' --quick' if quick else ''} --out DIR"
    p = plan.protocol
    text = ["# Study: where distributed value functions win and lose, and why", "",
            f"Written by `{cmd}` (this call: {wall_s / 60:,.1f} min; stages already in OUT/cache are not rerun). "
            "The full study from nothing took 40 min on this project's 2-core machine with `--cluster local:2`, "
            "beside other work (2026-12-23): Table 1 1.3 min, the diagnosis 0.4 min, the ablations 6 min, the "
            f"audit 24 min, the feeders 8 min. Protocol: {p.learn_steps} "
            f"learning and {p.eval_steps} evaluation ticks, episodes of {p.episode_steps} ticks, seed {p.seed}. "
            "Every number below is in OUT/cache as JSON; every table and figure names the stage that made it.", "",
            *section_cost(plan, floors, table, img, cmd), *section_c(plan, diag, abl, table, cmd),
            *section_ablations(plan, table, abl, img, cmd), *section_audit(plan, aud, img, cmd),
            *(section_feeders(plan, feeders, cmd) if feeders else [])]
    path = out / "study.md"
    path.write_text("\n".join(text) + "\n")
    return path
