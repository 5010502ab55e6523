"""A sweep's report: success rates per bin of conditions with Wilson 95 % intervals, error
distributions, plots (matplotlib, when installed) and the worst attempts with their replay commands.

Written as README.md (plus PNGs) in a folder; every figure is computed from the results file's rows.
"""
from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

from sitl_mock.lab.campaign import matplotlib_pyplot
from sitl_mock.lab.sweep import CONDITIONS, OUTCOMES, replay_command

Z_95 = 1.959963984540054
NUMERIC_BINS = 3
WORST = 10


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) when there are no trials."""
    if not 0 <= successes <= n:
        raise ValueError(f"successes {successes} not in [0, {n}]")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


# -- bins ------------------------------------------------------------------------------------------
def bin_edges(values: list[float], bins: int = NUMERIC_BINS) -> list[float]:
    lo, hi = min(values), max(values)
    return [lo + (hi - lo) * i / bins for i in range(bins + 1)]


def bin_index(value: float, edges: list[float]) -> int:
    """The bin holding value: [e_i, e_i+1), the last one closed."""
    return next((i for i in range(len(edges) - 2) if value < edges[i + 1]), len(edges) - 2)


def bin_label(i: int, edges: list[float]) -> str:
    return f"[{edges[i]:.3g}, {edges[i + 1]:.3g}{']' if i == len(edges) - 2 else ')'}"


def varied_conditions(rows: list[dict]) -> list[str]:
    return [c.name for c in CONDITIONS if len({r[c.name] for r in rows}) > 1]


def binner(rows: list[dict], name: str):
    """row -> its bin's label for condition `name`: the value itself for names, equal-width bins for numbers."""
    kind = next(c.kind for c in CONDITIONS if c.name == name)
    if kind is str:
        return lambda r: r[name]
    edges = bin_edges([r[name] for r in rows])
    return lambda r: bin_label(bin_index(r[name], edges), edges)


def success_table(rows: list[dict], keys) -> list[tuple[tuple, int, int, tuple[float, float]]]:
    """(bin, landed, n, Wilson interval) per bin of the key functions, in bin order."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[tuple(k(r) for k in keys)].append(r)
    out = []
    for label in sorted(groups, key=lambda t: tuple(_sort_key(x) for x in t)):
        group = groups[label]
        k = sum(r["outcome"] == "landed" for r in group)
        out.append((label, k, len(group), wilson_interval(k, len(group))))
    return out


def _sort_key(label: str):
    if label.startswith("["):
        return (0, float(label[1:].split(",")[0]), "")
    return (1, 0.0, label)


def quantiles(values: list[float], qs=(0.5, 0.9, 0.99)) -> list[float]:
    """Linear-interpolation quantiles (numpy's default)."""
    import numpy as np

    return [float(np.quantile(values, q)) for q in qs] if values else [math.nan] * len(qs)


def worst_attempts(rows: list[dict], count: int = WORST) -> list[dict]:
    """Failures first (off the deck, then no landing), then the largest touchdown errors."""
    rank = {"off_deck": 0, "no_landing": 1, "landed": 2}
    return sorted(rows, key=lambda r: (rank[r["outcome"]], -(r["touchdown_error_m"] or 0.0),
                                       r["attempt"]))[:count]


# -- the report ------------------------------------------------------------------------------------
def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def _table_lines(title: str, headers: list[str], table) -> list[str]:
    lines = [f"### {title}", "", "| " + " | ".join(headers + ["landed", "n", "rate", "95 % CI"]) + " |",
             "|" + "---|" * (len(headers) + 4)]
    for label, k, n, (lo, hi) in table:
        lines.append("| " + " | ".join(list(label) + [str(k), str(n), _pct(k / n), f"{_pct(lo)} - {_pct(hi)}"])
                     + " |")
    return lines + [""]


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def write_report(rows: list[dict], out_dir: Path, results_name: str, plots: bool = True) -> list[Path]:
    """README.md and the plots in out_dir; returns the files written."""
    if not rows:
        raise ValueError("no rows: nothing to report")
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = sorted(rows, key=lambda r: r["attempt"])
    n = len(rows)
    landed = [r for r in rows if r["outcome"] == "landed"]
    lo, hi = wilson_interval(len(landed), n)
    varied = varied_conditions(rows)
    sweep_files = sorted({r["sweep_file"] for r in rows})
    lines = [f"# Sweep report: {results_name}", "",
             f"Sweep file {', '.join(sweep_files)} (id {rows[0]['sweep_id']}), {n} attempts "
             f"(attempt {rows[0]['attempt']} to {rows[-1]['attempt']}). Each attempt is one take-off, tracking "
             f"and landing cycle from the deck, flown in lockstep against the simulator; its outcome is judged "
             f"by the ground truth. Confidence intervals are Wilson score intervals at 95 %.", "",
             "## Outcomes", "",
             f"Landed on the deck: **{len(landed)}/{n} = {_pct(len(landed) / n)}** (95 % CI {_pct(lo)} - "
             f"{_pct(hi)}).", "",
             "off_deck: the attempt's last touchdown was on the ground or a crash, or the companion ended it in "
             "a touchdown the truth does not find on the deck when disarmed. no_landing: no touchdown, or the "
             "deck touched and the landing abandoned (a climb-off): safe, not landed.", ""]
    for outcome in OUTCOMES:
        group = [r for r in rows if r["outcome"] == outcome]
        details = defaultdict(int)
        for r in group:
            details[r["detail"] if outcome != "landed" else "landed"] += 1
        lines.append(f"- {outcome}: {len(group)}" + (" (" + ", ".join(f"{d}: {c}" for d, c in sorted(details.items()))
                                                     + ")" if group and outcome != "landed" else ""))
    relocs = sum(r["relocalizations"] for r in rows)
    sim_s, wall_s = sum(r["sim_time_s"] for r in rows), sum(r["wall_time_s"] for r in rows)
    lines += ["", f"Re-localizations: {relocs} in all. Simulated {sim_s / 3600:.2f} h in {wall_s / 3600:.2f} h of "
              f"worker time ({sim_s / wall_s:.1f}x real time per worker).", ""]

    lines += ["## Conditions", "", "| condition | values flown |", "|---|---|"]
    for c in CONDITIONS:
        values = [r[c.name] for r in rows]
        if c.kind is str:
            text = ", ".join(f"{v} ({values.count(v)})" for v in sorted(set(values)))
        else:
            text = f"{min(values):.3g} to {max(values):.3g}" if len(set(values)) > 1 else f"{values[0]:.3g}"
        lines.append(f"| {c.name} | {text} |")
    lines.append("")

    lines += ["## Success rate per bin", "",
              f"Numeric conditions in {NUMERIC_BINS} equal-width bins over the values flown.", ""]
    for name in varied:
        lines += _table_lines(name, [name], success_table(rows, [binner(rows, name)]))
    if "path" in varied and "v_mps" in varied:
        lines += _table_lines("path x v_mps", ["path", "v_mps"],
                              success_table(rows, [binner(rows, "path"), binner(rows, "v_mps")]))

    lines += ["## Error distributions", "",
              "Touchdown error: drone centre to deck centre at the touchdown (on the deck or, for off_deck, "
              "wherever it touched down). MAE x/y: mean absolute horizontal error (forward, right) from the "
              "first TRACKING frame to the touchdown.", "",
              "| figure | attempts | p50 | p90 | p99 | max |", "|---|---|---|---|---|---|"]
    for label, values in (("touchdown error, landed (m)", [r["touchdown_error_m"] for r in landed]),
                          ("MAE x, all (m)", [r["mae_x_m"] for r in rows if r["mae_x_m"] is not None]),
                          ("MAE y, all (m)", [r["mae_y_m"] for r in rows if r["mae_y_m"] is not None])):
        q = quantiles(values)
        lines.append(f"| {label} | {len(values)} | " + " | ".join(_fmt(v) for v in q)
                     + f" | {_fmt(max(values) if values else None)} |")
    lines.append("")

    written = []
    if plots:
        written = _plots(rows, out_dir, varied)
        lines += ["## Plots", ""] + [f"![{p.stem}]({p.name})" for p in written] + [""]
    else:
        lines += ["(Plots left out: matplotlib is not installed; pip install matplotlib.)", ""]

    lines += [f"## The {min(WORST, n)} worst attempts", "",
              "Failures first, then the largest touchdown errors. Each command flies that attempt alone "
              "again and plots it.", "",
              "| attempt | outcome | detail | touchdown error (m) | " + " | ".join(varied) + " | replay |",
              "|---|---|---|---|" + "---|" * len(varied) + "---|"]
    for r in worst_attempts(rows):
        cells = [r[name] if isinstance(r[name], str) else f"{r[name]:.3g}" for name in varied]
        lines.append(f"| {r['attempt']} | {r['outcome']} | {r['detail']} | {_fmt(r['touchdown_error_m'])} | "
                     + " | ".join(cells) + f" | `{replay_command(r['sweep_file'], r['attempt'])}` |")
    lines.append("")
    readme = out_dir / "README.md"
    readme.write_text("\n".join(lines))
    return [readme, *written]


def _plots(rows: list[dict], out_dir: Path, varied: list[str]) -> list[Path]:
    plt = matplotlib_pyplot()
    if plt is None:
        raise RuntimeError("the report's plots need matplotlib: pip install matplotlib (or --no-plots)")
    written = []
    numeric = [name for name in varied if next(c.kind for c in CONDITIONS if c.name == name) is float]
    if numeric:
        cols = min(3, len(numeric))
        rows_n = math.ceil(len(numeric) / cols)
        fig, axes = plt.subplots(rows_n, cols, figsize=(4.5 * cols, 3.4 * rows_n), squeeze=False)
        for ax in axes.flat[len(numeric):]:
            ax.set_visible(False)
        for ax, name in zip(axes.flat, numeric):
            edges = bin_edges([r[name] for r in rows])
            centres = [(a + b) / 2 for a, b in zip(edges, edges[1:])]
            # The speed per path (where the paths differ most); every other condition over all paths.
            groups = sorted({r["path"] for r in rows}) if name == "v_mps" and "path" in varied else [None]
            for group in groups:
                xs, ys, err = [], [], [[], []]
                for i, x in enumerate(centres):
                    outcomes = [r["outcome"] == "landed" for r in rows
                                if (group is None or r["path"] == group) and bin_index(r[name], edges) == i]
                    if outcomes:
                        k, n = sum(outcomes), len(outcomes)
                        lo, hi = wilson_interval(k, n)
                        xs.append(x)
                        ys.append(k / n)
                        err[0].append(max(0.0, k / n - lo))     # rounding: 1.0 - (1 - 1e-17)
                        err[1].append(max(0.0, hi - k / n))
                ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=group or "all")
            ax.set(xlabel=name, ylabel="landed on the deck", ylim=(-0.02, 1.02))
            if len(groups) > 1:
                ax.legend(fontsize=7)
        fig.suptitle("success rate per bin, Wilson 95 % intervals")
        fig.tight_layout()
        written.append(_save(fig, plt, out_dir / "success_rate.png"))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    td = [r["touchdown_error_m"] for r in rows if r["outcome"] == "landed"]
    axes[0].hist(td, bins=30, color="tab:green")
    axes[0].set(xlabel="touchdown error on the deck (m)", ylabel="attempts", title="landed")
    for axis, colour in (("x", "tab:blue"), ("y", "tab:orange")):
        values = [r[f"mae_{axis}_m"] for r in rows if r[f"mae_{axis}_m"] is not None]
        axes[1].hist(values, bins=30, alpha=0.6, color=colour, label=f"MAE {axis}")
    axes[1].set(xlabel="MAE from tracking to touchdown (m)", ylabel="attempts", title="all attempts")
    axes[1].legend()
    fig.tight_layout()
    written.append(_save(fig, plt, out_dir / "errors.png"))
    return written


def _save(fig, plt, path: Path) -> Path:
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# -- two sweeps of the same conditions ------------------------------------------------------------
def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar test: the chance of discordant pairs at least this lopsided if either
    configuration is as likely to be the one that lands (a binomial with p = 1/2 on the discordant pairs)."""
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def paired_attempts(rows_a: list[dict], rows_b: list[dict]) -> list[tuple[dict, dict]]:
    """The attempts both results files hold, as (a, b) pairs; raises ValueError unless each pair was flown in
    the same conditions and seed (but for the configuration): a comparison of unrelated attempts means nothing."""
    by_attempt = {r["attempt"]: r for r in rows_b}
    same = [c.name for c in CONDITIONS if c.name != "config"] + ["seed"]
    pairs = []
    for a in sorted(rows_a, key=lambda r: r["attempt"]):
        b = by_attempt.get(a["attempt"])
        if b is None:
            continue
        differ = [name for name in same if a[name] != b[name]]
        if differ:
            raise ValueError(f"attempt {a['attempt']}: {differ[0]} differs ({a[differ[0]]!r} against "
                             f"{b[differ[0]]!r}): not the same sweep with another configuration")
        pairs.append((a, b))
    return pairs


def comparison_lines(rows_a: list[dict], rows_b: list[dict], name_a: str, name_b: str) -> list[str]:
    """Markdown: how often each configuration landed on the same attempts, overall and per path, the exact
    McNemar test on the attempts only one of them landed, and those attempts with their replay commands."""
    pairs = paired_attempts(rows_a, rows_b)
    if not pairs:
        raise ValueError(f"{name_a} and {name_b} have no attempt in common")
    config_a = sorted({a["config"] for a, _ in pairs})
    config_b = sorted({b["config"] for _, b in pairs})
    lines = [f"# {name_a} ({', '.join(config_a)}) against {name_b} ({', '.join(config_b)})", "",
             f"{len(pairs)} attempts flown by both in the same conditions and seed. Only A: landed with A, not "
             f"with B. p: two-sided exact McNemar test on those discordant attempts.", "",
             "| path | attempts | landed A | landed B | only A | only B | p |", "|---|---|---|---|---|---|---|"]
    groups = [("all", pairs)] + [(p, [(a, b) for a, b in pairs if a["path"] == p])
                                 for p in sorted({a["path"] for a, _ in pairs})]
    for label, group in groups:
        won = [(a["outcome"] == "landed", b["outcome"] == "landed") for a, b in group]
        only_a, only_b = sum(x and not y for x, y in won), sum(y and not x for x, y in won)
        lines.append(f"| {label} | {len(group)} | {sum(x for x, _ in won)} | {sum(y for _, y in won)} | {only_a} | "
                     f"{only_b} | {mcnemar_exact_p(only_a, only_b):.3g} |")
    lines.append("")
    for title, first in ((f"Landed only with A ({name_a})", True), (f"Landed only with B ({name_b})", False)):
        chosen = [(a, b) for a, b in pairs
                  if (a["outcome"] == "landed", b["outcome"] == "landed") == (first, not first)]
        lines += [f"## {title}: {len(chosen)}", ""]
        if chosen:
            lines += ["| attempt | path | v_mps | A | B | replay (A's configuration) |", "|---|---|---|---|---|---|"]
            lines += [f"| {a['attempt']} | {a['path']} | {a['v_mps']:.3g} | {a['detail']} | {b['detail']} | "
                      f"`{replay_command(a['sweep_file'], a['attempt'])}` |" for a, b in chosen]
            lines.append("")
    return lines
