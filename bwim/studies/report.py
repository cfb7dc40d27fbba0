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


def _f(row, key) -> float:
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
        out["gross"].append(_f(r, "err_gross"))
        gi = 0
        for g in (r.get("axle_groups") or "").split("|"):
            axles = [int(a) for a in g.split("-") if a]
            if len(axles) == 1:
                out["single"].append(_f(r, f"err_axle_{axles[0]}"))
            elif len(axles) > 1:
                gi += 1
                out["group"].append(_f(r, f"err_group_{gi}"))
                out["axle_of_group"].extend(_f(r, f"err_axle_{a}") for a in axles)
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


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _labels_with_rows(study, rows):
    return [m.label for m in study.methods if any(r["method"] == m.label and r["status"] == "ok" for r in rows)]


def _figure_distributions(study, rows, path):
    plt = _pyplot()
    labels = _labels_with_rows(study, rows)
    errs = {lab: criterion_errors([r for r in rows if r["method"] == lab]) for lab in labels}
    panels = [c for c in cost323.CRITERIA if any(errs[lab][c].size for lab in labels)]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    for ax, c in zip(axes[0], panels):
        data = [errs[lab][c] for lab in labels]
        allv = np.concatenate([d for d in data if d.size]) if any(d.size for d in data) else np.zeros(1)
        lim = max(1.0, float(np.percentile(np.abs(allv), 99)) * 1.1)
        bins = np.linspace(-lim, lim, 41)
        for lab, d in zip(labels, data):
            if d.size:
                ax.hist(np.clip(d, -lim, lim), bins=bins, histtype="step", lw=1.4, label=lab)
        ax.axvline(0, color="k", lw=0.6)
        ax.set_xlabel(f"{cost323.CRITERION_NAMES[c]} error [%] (Eq. 3.88)")
        ax.set_ylabel("count")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Error distributions per method")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _figure_against(study, rows, path, key, xlabel, categorical=False):
    plt = _pyplot()
    labels = _labels_with_rows(study, rows)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    ok = [r for r in rows if r["status"] == "ok"]
    if categorical:
        rough = {r["road"]: _f(r, "roughness_Gd0_1e-6m3") for r in ok}
        cats = sorted(rough, key=lambda p: (math.isnan(rough[p]), 0 if math.isnan(rough[p]) else rough[p], p))
    for ax, (col, what) in zip(axes, [("err_gross", "gross weight"), ("axles", "axle weights")]):
        for j, lab in enumerate(labels):
            mine = [r for r in ok if r["method"] == lab]
            if col == "err_gross":
                pairs = [(r[key] if categorical else _f(r, key), _f(r, "err_gross")) for r in mine]
            else:
                pairs = [(r[key] if categorical else _f(r, key), _f(r, f"err_axle_{i}"))
                         for r in mine for i in range(1, int(_f(r, "n_axles")) + 1)]
            if categorical:
                data = [[abs(e) for c, e in pairs if c == cat and math.isfinite(e)] for cat in cats]
                pos = np.arange(len(cats)) + (j - (len(labels) - 1) / 2) * 0.8 / max(len(labels), 1)
                bp = ax.boxplot([d if d else [np.nan] for d in data], positions=pos,
                                widths=0.7 / max(len(labels), 1), patch_artist=True, showfliers=False)
                color = f"C{j}"
                for b in bp["boxes"]:
                    b.set_facecolor(color)
                    b.set_alpha(0.6)
                ax.plot([], [], color=color, lw=6, alpha=0.6, label=lab)
            else:
                x = np.array([p[0] for p in pairs])
                y = np.array([p[1] for p in pairs])
                ax.scatter(x, y, s=8, alpha=0.6, label=lab)
        if categorical:
            ax.set_xticks(np.arange(len(cats)))
            ax.set_xticklabels(cats)
            ax.set_ylabel(f"|{what} error| [%]")
        else:
            ax.axhline(0, color="k", lw=0.6)
            ax.set_ylabel(f"{what} error [%]")
        ax.set_xlabel(xlabel)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _figure_classes(study, classes, path):
    plt = _pyplot()
    labels = list(classes)
    crits = [c for c in cost323.CRITERIA if any(c in classes[lab] for lab in labels)]
    fig, axes = plt.subplots(1, len(crits), figsize=(4.2 * len(crits), 3.8), squeeze=False)
    for ax, c in zip(axes[0], crits):
        vals = [classes[lab][c].delta_min if c in classes[lab] else np.nan for lab in labels]
        ax.bar(np.arange(len(labels)), vals, color=[f"C{j}" for j in range(len(labels))])
        top = np.nanmax(vals) if np.any(np.isfinite(vals)) else 1.0
        for name, d in zip(cost323.CLASSES, cost323.TOLERANCES[c]):
            if d <= max(top * 1.3, cost323.TOLERANCES[c][1]):
                ax.axhline(d, color="0.4", lw=0.7, ls="--")
                ax.text(len(labels) - 0.5, d, name, fontsize=7, va="bottom", ha="right", color="0.3")
        for j, lab in enumerate(labels):
            if c in classes[lab]:
                ax.text(j, vals[j], classes[lab][c].cls, ha="center", va="bottom", fontsize=8)
        ax.set_xticks(np.arange(len(labels)))
        ax.set_xticklabels(labels, rotation=20, fontsize=8)
        ax.set_ylabel("delta_min [%]")
        ax.set_title(cost323.CRITERION_NAMES[c], fontsize=10)
    fig.suptitle(f"COST 323 classes ({study.test_conditions}, environment {study.environment}); "
                 "dashed: class tolerances", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _median(rows, key):
    v = [_f(r, key) for r in rows]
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
        for m in study.methods:
            mine = [r for r in load_cols if r["method"] == m.label]
            for i in range(1, study.n_axles + 1):
                med = _median(mine, f"load_err_{i}")
                if mine and math.isfinite(med):
                    lines.append(f"| {m.label} | {i} | {med:.2f} |")
    if any(r["status"] == "ok" for r in rows):
        _figure_distributions(study, rows, out / FIGURES["distributions"])
        _figure_against(study, rows, out / FIGURES["speed"], "speed_m_s", "speed [m/s]")
        _figure_against(study, rows, out / FIGURES["roughness"], "road",
                        "road profile (by ISO 8608 roughness)", categorical=True)
        if classes:
            _figure_classes(study, classes, out / FIGURES["classes"])
        lines += ["", "## Figures", "",
                  f"![error distributions]({FIGURES['distributions']})", "",
                  f"![error against speed]({FIGURES['speed']})", "",
                  f"![error against roughness]({FIGURES['roughness']})", ""]
        if classes:
            lines += [f"![COST 323 classes]({FIGURES['classes']})", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path, summary
