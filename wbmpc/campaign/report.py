"""`wbmpc campaign report DIR`: the paper's plots (PNG) and a Markdown summary of a campaign.

In the paper's form (section III): the normalised successes (successful runs / runs of the
point, with a 95 % Wilson interval) against the ADMM iterations, one line per level of

- the plant's inertia error (``success_vs_admm_by_inertia.png``),
- the knot spacing dt (``success_vs_admm_by_dt.png``),
- the computation delay, with and without (``success_vs_admm_by_delay.png``),

every other factor at its base level (the spec's ``defaults``, else the level most runs have);
and the successes, falls and self-collisions with and without the CBF at each ADMM level that was
run both ways (``cbf_outcomes.png``; the levels run one way only would weigh one side).
A factor with a single level in the campaign gives a plot with one line (or one group). The
Markdown (``summary.md``) has the same numbers as tables, the counts and the per-run cost.
"""
from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

from wbmpc.campaign.spec import FACTORS

PLOTS = (("inertia_pct", "success_vs_admm_by_inertia.png", "inertia randomisation", lambda v: f"+-{v:g} %"),
         ("dt_s", "success_vs_admm_by_dt.png", "knot spacing dt", lambda v: f"dt {v * 1e3:g} ms"),
         ("delay_s", "success_vs_admm_by_delay.png", "computation delay",
          lambda v: "no delay" if v == 0 else f"delay {v * 1e3:g} ms"))


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion k / n."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def base_levels(rows: list[dict], defaults: dict) -> dict:
    out = {}
    for f in FACTORS:
        if f in defaults:
            out[f] = defaults[f]
        else:
            out[f] = Counter(r[f] for r in rows).most_common(1)[0][0] if rows else None
    return out


def _select(rows: list[dict], base: dict, free: tuple[str, ...]) -> list[dict]:
    return [r for r in rows if all(r[f] == base[f] for f in FACTORS if f not in free)]


def series(rows: list[dict], base: dict, by: str) -> dict:
    """{level of ``by``: {admm_iters: (successes, runs)}} over the rows with every other factor at base."""
    out: dict = {}
    for r in _select(rows, base, ("admm_iters", by)):
        k, n = out.setdefault(r[by], {}).get(r["admm_iters"], (0, 0))
        out[r[by]][r["admm_iters"]] = (k + bool(r["success"]), n + 1)
    return {lv: dict(sorted(pts.items())) for lv, pts in sorted(out.items())}


def cbf_counts(rows: list[dict], base: dict) -> dict:
    """{admm_iters: {cbf level: {"runs", "success", "fell", "self_collision"}}}, every other factor
    at base, over the ADMM levels run both with and without the CBF (all levels if none was)."""
    out: dict = {}
    for r in _select(rows, base, ("cbf", "admm_iters")):
        c = out.setdefault(r["admm_iters"], {}).setdefault(
            r["cbf"], {"runs": 0, "success": 0, "fell": 0, "self_collision": 0})
        c["runs"] += 1
        for k in ("success", "fell", "self_collision"):
            c[k] += bool(r[k])
    both = {a for a, by in out.items() if len(by) > 1}
    return {a: dict(sorted(by.items())) for a, by in sorted(out.items()) if a in both or not both}


def cost_by_admm(rows: list[dict]) -> dict:
    """{admm_iters: (runs, mean CPU s per run, CPU s per simulated s)} of the finished runs without
    an NMPC build in them (the ADMM iterations are most of what a run's cost depends on)."""
    acc: dict = {}
    for r in rows:
        if r.get("cpu_s") is None or (r.get("setup_s") or 0.0) > 0.0:
            continue
        a = acc.setdefault(r["admm_iters"], [0, 0.0, 0.0])
        a[0] += 1
        a[1] += r["cpu_s"]
        a[2] += r["sim_time_s"]
    return {k: (n, cpu / n, cpu / sim if sim > 0 else math.nan) for k, (n, cpu, sim) in sorted(acc.items())}


def _line_plot(path: Path, data: dict, title: str, label) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    for lv, pts in data.items():
        xs = list(pts)
        ys = [k / n for k, n in pts.values()]
        ci = [wilson(k, n) for k, n in pts.values()]
        err = [[y - lo for y, (lo, _) in zip(ys, ci)], [hi - y for y, (_, hi) in zip(ys, ci)]]
        ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=label(lv))
    ax.set_xlabel("ADMM iterations")
    ax.set_ylabel("normalised successes (successes / runs)")
    ax.set_ylim(-0.03, 1.03)
    ax.set_title(f"Successes vs ADMM iterations per {title}")
    ax.grid(alpha=0.3)
    if data:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no runs", ha="center", transform=ax.transAxes)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _cbf_plot(path: Path, data: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    kinds = ("success", "fell", "self_collision")
    groups = [(a, lv, c) for a, by in data.items() for lv, c in by.items()]
    width = 0.8 / max(len(groups), 1)
    for i, (a, lv, c) in enumerate(groups):
        xs = [j + i * width for j in range(len(kinds))]
        ax.bar(xs, [c[k] / c["runs"] for k in kinds], width,
               label=f"{a} it., CBF {'on' if lv else 'off'} ({c['runs']} runs)")
    ax.set_xticks([j + width * (len(groups) - 1) / 2 for j in range(len(kinds))],
                  ["successes", "falls", "self-collisions"])
    ax.set_ylabel("fraction of runs")
    ax.set_ylim(0, 1.05)
    ax.set_title("Successes, falls and self-collisions with and without CBF")
    ax.grid(alpha=0.3, axis="y")
    if data:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _table(data: dict, label) -> list[str]:
    admm = sorted({a for pts in data.values() for a in pts})
    out = ["| | " + " | ".join(f"{a} it." for a in admm) + " |", "|---|" + "---|" * len(admm)]
    for lv, pts in data.items():
        cells = [f"{pts[a][0]}/{pts[a][1]} ({100 * pts[a][0] / pts[a][1]:.0f} %)" if a in pts else ""
                 for a in admm]
        out.append(f"| {label(lv)} | " + " | ".join(cells) + " |")
    return out


def write_report(root: Path, out: Path | None = None) -> list[Path]:
    """Write the plots and ``summary.md`` into ``out`` (default ``root/report``); also refresh
    ``results.parquet``. Returns the files written."""
    from wbmpc.campaign.cli import cost, counts
    from wbmpc.campaign.store import Store
    store = Store(root)
    meta = store.meta()
    rows = sorted(store.rows(), key=lambda r: r["index"])
    store.write_table()
    out = out or root / "report"
    out.mkdir(parents=True, exist_ok=True)
    base = base_levels(rows, meta.get("spec", {}).get("defaults", {}))
    written = []
    md = [f"# Campaign {meta['name']}", "",
          f"{len(rows)} of {meta['runs']} runs done ({meta['runs_per_cell']} per cell, "
          f"{meta['duration_s']:g} s each; in-process lockstep harness). Success = no fall and no "
          f"self-collision (the simple model: right heel and toe at least "
          f"`planner.nmpc.foot_distance_min` from the left foot's inner plane, tolerance "
          f"{meta.get('spec', {}).get('collision_tolerance_m', 0.0):g} m).", ""]
    c = counts(rows)
    md += [f"- successes {c['success']}, falls {c['fell']}, self-collisions {c['self_collision']} "
           f"(a run can both fall and self-collide), errors {c['errors']}",
           "- base levels (the other factors of each plot): "
           + ", ".join(f"{k} = {v}" for k, v in base.items()), ""]
    for by, fname, title, label in PLOTS:
        data = series(rows, base, by)
        _line_plot(out / fname, data, title, label)
        written.append(out / fname)
        md += [f"## Successes vs ADMM iterations per {title}", "", f"![{title}]({fname})", "",
               *_table(data, label), ""]
    data = cbf_counts(rows, base)
    _cbf_plot(out / "cbf_outcomes.png", data)
    written.append(out / "cbf_outcomes.png")
    md += ["## With and without CBF", "", "![cbf](cbf_outcomes.png)", "",
           "| ADMM it. | CBF | runs | successes | falls | self-collisions |", "|---|---|---|---|---|---|"]
    md += [f"| {a} | {'on' if lv else 'off'} | {d['runs']} | {d['success']} | {d['fell']} | {d['self_collision']} |"
           for a, by in data.items() for lv, d in by.items()]
    if not any(True in by for by in data.values()):
        md += ["", "CBF on: not run in this campaign (the factor `cbf`)."]
    k = cost(rows)
    md += ["", "## Cost per run", ""]
    if k["runs"]:
        md += [f"- CPU per run: mean {k['cpu_s_per_run']['mean']:.2f} s, median "
               f"{k['cpu_s_per_run']['median']:.2f} s; wall per run: mean {k['wall_s_per_run']['mean']:.2f} s, "
               f"median {k['wall_s_per_run']['median']:.2f} s",
               f"- {k['runs_per_core_hour']:.0f} runs per core-hour; "
               f"{k['cpu_per_sim_s']:.2f} CPU s per simulated s with the workers' set-up "
               f"({k['setup_s_total']:.1f} s of NMPC builds in all)"
               + (f", {k['cpu_per_sim_s_without_setup']:.2f} without" if k["cpu_per_sim_s_without_setup"]
                  is not None else ""),
               "- measured on the machine that ran the campaign (its load inflates them; the outcomes "
               "do not depend on it)"]
        by_admm = cost_by_admm(rows)
        if by_admm:
            md.insert(-1, "- by ADMM iterations (runs without an NMPC build): " + "; ".join(
                f"{a} it. {c:.2f} s per run, {ps:.2f} CPU s per simulated s ({n} runs)"
                for a, (n, c, ps) in by_admm.items()))
    (out / "summary.md").write_text("\n".join(md) + "\n")
    written.append(out / "summary.md")
    return written
