"""The Markdown report of a study (:mod:`bwim.studies.study`): error statistics, COST 323 classes, figures.

Criteria (COST 323): *gross weight* (the vehicle's sum), *single axle* (an axle that is a group
of one, :func:`bwim.axle_groups.axle_groups`), *group of axles* (the sum of a tandem/tridem) and
*axle of a group*; the errors are those of Eq. 3.88 in the study's rows.  Classes, tolerances and
the confidence level: :mod:`bwim.studies.cost323`, the one place they are defined.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from bwim.studies import cost323

FIGURES = {"distributions": "errors_distribution.png", "speed": "error_vs_speed.png",
           "roughness": "error_vs_roughness.png", "classes": "cost323_classes.png"}


def row_number(row, key) -> float:
    """``row[key]`` as a float (NaN when empty or not a number)."""
    v = row.get(key, "")
    try:
        return float(v) if v != "" else math.nan
    except ValueError:
        return math.nan


def criterion_errors(rows) -> dict[str, np.ndarray]:
    """Errors [%] of each COST 323 criterion in ``rows`` (rows with status ``ok`` only)."""
    out = {c: [] for c in cost323.CRITERIA}
    for r in rows:
        if r.get("status") != "ok":
            continue
        out["gross"].append(row_number(r, "err_gross"))
        gi = 0
        for g in (r.get("axle_groups") or "").split("|"):
            axles = [int(a) for a in g.split("-") if a]
            if len(axles) == 1:
                out["single"].append(row_number(r, f"err_axle_{axles[0]}"))
            elif len(axles) > 1:
                gi += 1
                out["group"].append(row_number(r, f"err_group_{gi}"))
                out["axle_of_group"].extend(row_number(r, f"err_axle_{a}") for a in axles)
    return {c: np.array([e for e in v if math.isfinite(e)]) for c, v in out.items()}


def classes_by_method(study, rows) -> dict[str, dict[str, cost323.CriterionResult]]:
    """{method label: {criterion: CriterionResult}} for the criteria with at least 2 results."""
    out = {}
    for m in study.methods:
        errs = criterion_errors([r for r in rows if r["method"] == m.label])
        res = {}
        for c, e in errs.items():
            if e.size >= 2:
                res[c] = cost323.classify(e, c, study.test_conditions, study.environment)
        if res:
            out[m.label] = res
    return out


def _median(rows, key):
    v = [row_number(r, key) for r in rows]
    v = [x for x in v if math.isfinite(x)]
    return float(np.median(v)) if v else math.nan


def write_report(study, rows, out, run) -> tuple[Path, dict]:
    """Write ``out``/report.md and its figures; returns the path and {label: {criterion: class}}."""
    out = Path(out)
    classes = classes_by_method(study, rows)
    summary = {}
    for lab, res in classes.items():
        summary[lab] = {cost323.CRITERION_NAMES[c]: r.cls for c, r in res.items()}
        summary[lab]["system"] = cost323.worst_class([r.cls for r in res.values()])
    n_scen = len({r["scenario"] for r in rows})
    lines = [f"# Study `{study.name}`", "",
             f"Study file `{study.source.name}`, base problem `{study.problem_path.name}`, seed "
             f"{study.seed}: {n_scen} scenarios in this report ({len(study.scenarios)} in the study), "
             f"{len(rows)} rows. This run computed {run.computed} rows and found {run.reused} already "
             f"done, in {run.wall_time_s:.1f} s on "
             f"{'a Dask cluster' if run.workers == 'dask' else f'{run.workers} local worker process(es)'}.",
             "", "Varied: " + (", ".join(f"`{k}`" for k in study.varied) or "nothing") + ".", ""]
    codes = sorted({r.get("code", "") for r in rows})
    if len(codes) > 1:
        lines.append(f"- the rows were computed by {len(codes)} versions of the bwim sources "
                     f"({', '.join(c or '?' for c in codes)}: a study resumed across code changes); "
                     f"run into a new --out for uniform results")
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        lines.append(f"- {len(failed)} row(s) failed, left out of the statistics; first: "
                     f"{failed[0]['scenario']} {failed[0]['method']}: {failed[0]['status']}")
    flagged = [r for r in rows if r["status"] == "ok" and r.get("warnings")]
    if flagged:
        codes = sorted({c for r in flagged for c in r["warnings"].split("|")})
        lines.append(f"- {len(flagged)} row(s) flagged by the result checks (bwim.trust: "
                     f"{', '.join(codes)}), kept in the statistics; first: {flagged[0]['scenario']} "
                     f"{flagged[0]['method']}")
    lines += ["", "## COST 323 classes", "", cost323.definition_markdown(study.test_conditions,
                                                                        study.environment), ""]
    lines += ["| method | criterion | n | mean [%] | std [%] | pi0 [%] | delta_min [%] | class |",
              "|---|---|---|---|---|---|---|---|"]
    for lab, res in classes.items():
        for c, r in res.items():
            lines.append(f"| {lab} | {cost323.CRITERION_NAMES[c]} | {r.n} | {r.mean:+.2f} | {r.std:.2f} "
                         f"| {100 * r.pi0:.1f} | {r.delta_min:.2f} | **{r.cls}** |")
    lines += ["", "| method | " + " | ".join(["system class"]) + " |", "|---|---|"]
    for lab, s in summary.items():
        lines.append(f"| {lab} | **{s['system']}** |")
    lines += ["", "## Timings (median per row)", "",
              "| method | rows ok | identify [s] | solver [s] | simulate [s] |", "|---|---|---|---|---|"]
    for m in study.methods:
        mine = [r for r in rows if r["method"] == m.label]
        ok = [r for r in mine if r["status"] == "ok"]
        if mine:
            lines.append(f"| {m.label} | {len(ok)}/{len(mine)} | {_median(ok, 'identify_time_s'):.4f} | "
                         f"{_median(ok, 'solve_time_s'):.4f} | {_median(mine, 'simulate_time_s'):.3f} |")
    load_cols = [r for r in rows if r["status"] == "ok" and r.get("load_err_1", "") != ""]
    if load_cols:
        lines += ["", "## Load errors (Eq. 3.86, median over scenarios)", "", "| method | axle | median [%] |",
                  "|---|---|---|"]
        n_axles = max((int(r["n_axles"]) for r in load_cols if r.get("n_axles", "").isdigit()), default=0)
        for m in study.methods:
            mine = [r for r in load_cols if r["method"] == m.label]
            for i in range(1, n_axles + 1):
                med = _median(mine, f"load_err_{i}")
                if mine and math.isfinite(med):
                    lines.append(f"| {m.label} | {i} | {med:.2f} |")
    if any(r["status"] == "ok" for r in rows):
        from bwim import plots

        plots.plot_study_distributions(study, rows, out / FIGURES["distributions"])
        plots.plot_study_against(study, rows, out / FIGURES["speed"], "speed_m_s", "speed [m/s]")
        plots.plot_study_against(study, rows, out / FIGURES["roughness"], "road",
                                 "road profile (by ISO 8608 roughness)", categorical=True)
        if classes:
            plots.plot_study_classes(study, classes, out / FIGURES["classes"])
        lines += ["", "## Figures", "",
                  f"![error distributions]({FIGURES['distributions']})", "",
                  f"![error against speed]({FIGURES['speed']})", "",
                  f"![error against roughness]({FIGURES['roughness']})", ""]
        if classes:
            lines += [f"![COST 323 classes]({FIGURES['classes']})", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path, summary
