"""The traffic log against a truth, and ``report.md`` of ``bwim weigh``.

Matching.  A found vehicle and a true one (:func:`bwim.traffic.read_vehicles`, the simulator's
``vehicles.csv``) are a pair when their entry times differ by at most :data:`MATCH_TOLERANCE_S`;
pairs are taken closest first, each vehicle in at most one pair.  Found vehicles without a pair
(spurious or split) and true ones without a pair (missed or merged) are counted and listed.

Errors of a pair: gross weight and, when the axle counts agree, every axle, every axle group and
every single axle, relative in % (Eq. 3.88, ``100 (N_hat - N) / N``); speed in %; entry time [s];
spacings [m] (equal axle counts).  Groups: consecutive axles of the true vehicle closer than
:data:`bwim.axle_groups.GROUP_MAX_SPACING`.  COST 323 classes (:mod:`bwim.studies.cost323`, RII
test conditions, environment I) of the gross weights, the axle groups, the single axles and the
axles of groups.
"""
from __future__ import annotations

import math

import numpy as np

MATCH_TOLERANCE_S = 0.5
"""Largest entry-time difference [s] of a found and a true vehicle that are one vehicle."""


def match(rows, truth, tolerance: float = MATCH_TOLERANCE_S):
    """``(pairs, unmatched_found, unmatched_true)``: pairs ``(row, true)`` closest in entry time
    first (at most ``tolerance`` [s] apart), then the rows and the true vehicles left over."""
    cand = []
    for i, r in enumerate(rows):
        for j, v in enumerate(truth):
            d = abs(r.entry_time_s - v.entry_time)
            if d <= tolerance:
                cand.append((d, i, j))
    cand.sort()
    used_r, used_t, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_r and j not in used_t:
            used_r.add(i)
            used_t.add(j)
            pairs.append((rows[i], truth[j]))
    pairs.sort(key=lambda p: p[1].entry_time)
    return (pairs, [r for i, r in enumerate(rows) if i not in used_r],
            [v for j, v in enumerate(truth) if j not in used_t])


def _groups(spacings):
    from bwim.axle_groups import GROUP_MAX_SPACING

    groups, cur = [], [0]
    for i, s in enumerate(spacings):
        if s <= GROUP_MAX_SPACING + 1e-12:
            cur.append(i + 1)
        else:
            groups.append(cur)
            cur = [i + 1]
    groups.append(cur)
    return groups


def pair_errors(pairs) -> dict:
    """The errors of the pairs (module docstring): arrays keyed ``gross``, ``axle``, ``group``,
    ``single``, ``axle_of_group`` [%], ``speed`` [%], ``entry_time`` [s], ``spacing`` [m], and
    ``same_axles`` (pairs whose axle counts agree)."""
    pct = (lambda est, true: 100.0 * (est - true) / true)
    e = {k: [] for k in ("gross", "axle", "group", "single", "axle_of_group", "speed", "entry_time",
                         "spacing")}
    same = 0
    for r, v in pairs:
        e["gross"].append(pct(r.gross_weight_N, v.gross_weight))
        e["speed"].append(pct(r.speed_m_s, v.speed))
        e["entry_time"].append(r.entry_time_s - v.entry_time)
        if r.axles != v.axles:
            continue
        same += 1
        w, tw = np.asarray(r.axle_weights_N), np.asarray(v.axle_weights)
        e["axle"] += list(pct(w, tw))
        e["spacing"] += list(np.asarray(r.spacings_m) - np.asarray(v.spacings))
        for g in _groups(v.spacings):
            if len(g) == 1:
                e["single"].append(pct(w[g[0]], tw[g[0]]))
            else:
                e["group"].append(pct(w[g].sum(), tw[g].sum()))
                e["axle_of_group"] += list(pct(w[g], tw[g]))
    out = {k: np.asarray(v, dtype=float) for k, v in e.items()}
    out["same_axles"] = same
    return out


def classes(errors) -> dict:
    """COST 323 class (and its CriterionResult) of each criterion with at least 2 finite errors."""
    from bwim.studies.cost323 import classify

    out = {}
    for c in ("gross", "group", "single", "axle_of_group"):
        e = errors[c][np.isfinite(errors[c])]
        if e.size >= 2:
            out[c] = classify(e, c)
    return out


def _stats_line(name, e, unit):
    e = e[np.isfinite(e)]
    if e.size == 0:
        return f"| {name} | 0 | | | |"
    return (f"| {name} | {e.size} | {e.mean():+.3g} | {e.std(ddof=1) if e.size > 1 else 0.0:.3g} | "
            f"{np.max(np.abs(e)):.3g} {unit} |")


def write_report(out, log, run=None, truth=None, plot: bool = True) -> tuple:
    """Write ``out/report.md`` (and its figures); returns ``(path, classes)``."""
    from pathlib import Path

    from bwim.io import write_text
    from bwim.studies.cost323 import CRITERION_NAMES, definition_markdown

    out = Path(out)
    lines = [f"# Traffic log: {len(log)} vehicles, method {log.method}", ""]
    if run is not None:
        lines += [f"Files: {len(run.files)} ({len(run.computed)} weighed now, {len(run.reused)} reused); "
                  f"{len(log.events)} events; wall time {run.wall_time_s:.1f} s on "
                  f"{'a Dask cluster' if run.workers == 'dask' else f'{run.workers or 1} process(es)'}.", ""]
    lines += [f"- {n}" for n in log.notes]
    t = log.times_s
    if t:
        lines += ["", "Time by stage (summed over the events) [s]: "
                  + ", ".join(f"{k} {v:.1f}" for k, v in t.items()), ""]
    flagged = [r for r in log if r.warnings]
    lines += [f"Flagged vehicles: {len(flagged)}" + (": " + ", ".join(
        f"{r.vehicle} ({'|'.join(r.warnings)})" for r in flagged[:50]) if flagged else ""), ""]
    cls = {}
    if plot and len(log):
        from bwim.plots import plot_traffic_distributions

        plot_traffic_distributions(log, out / "distributions.png", truth)
        lines += ["## Distributions", "", "![gross weight, axle loads and speed](distributions.png)", ""]
    if truth is not None:
        pairs, extra, missed = match(list(log), list(truth))
        errors = pair_errors(pairs)
        cls = classes(errors)
        lines += ["## Against the truth", "",
                  f"{len(truth)} true vehicles, {len(log)} found: {len(pairs)} matched by entry time "
                  f"(within {MATCH_TOLERANCE_S} s), {errors['same_axles']} of them with the right axle count; "
                  f"{len(missed)} true vehicle(s) not found, {len(extra)} found vehicle(s) without a true one.", ""]
        if missed:
            lines += ["Not found (true vehicle: entry time [s], axles): "
                      + ", ".join(f"{v.vehicle} ({v.entry_time:.3f}, {v.axles})" for v in missed), ""]
        if extra:
            lines += ["Without a true vehicle (found vehicle: entry time [s], axles): "
                      + ", ".join(f"{r.vehicle} ({r.entry_time_s:.3f}, {r.axles})" for r in extra), ""]
        lines += ["| error | n | mean | std | max abs |", "|---|---|---|---|---|",
                  _stats_line("gross weight [%]", errors["gross"], "%"),
                  _stats_line("axle weight [%]", errors["axle"], "%"),
                  _stats_line("axle group [%]", errors["group"], "%"),
                  _stats_line("single axle [%]", errors["single"], "%"),
                  _stats_line("axle of a group [%]", errors["axle_of_group"], "%"),
                  _stats_line("speed [%]", errors["speed"], "%"),
                  _stats_line("entry time [s]", errors["entry_time"], "s"),
                  _stats_line("spacing [m]", errors["spacing"], "m"), ""]
        if cls:
            lines += ["COST 323 classes (RII, I):", "", "| criterion | n | mean [%] | std [%] | class |",
                      "|---|---|---|---|---|"]
            lines += [f"| {CRITERION_NAMES[c]} | {r.n} | {r.mean:+.2f} | {r.std:.2f} | {r.cls} |"
                      for c, r in cls.items()]
            clean = [(r, v) for r, v in pairs if not r.warnings]
            if len(clean) < len(pairs):
                # what the flags are for: the rows a user may take as they stand
                cls_clean = classes(pair_errors(clean))
                lines += ["", f"The same for the {len(clean)} unflagged vehicles of the {len(pairs)} matched:", "",
                          "| criterion | n | mean [%] | std [%] | class |", "|---|---|---|---|---|"]
                lines += [f"| {CRITERION_NAMES[c]} | {r.n} | {r.mean:+.2f} | {r.std:.2f} | {r.cls} |"
                          for c, r in cls_clean.items()]
            lines += ["", definition_markdown(), ""]
    path = write_text(out / "report.md", "\n".join(lines) + "\n")
    return path, {c: r.cls for c, r in cls.items()}
