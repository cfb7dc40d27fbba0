"""Every figure of bwim (matplotlib, a dependency of bwim).

matplotlib is imported and set up (the non-interactive Agg backend: figures are written to
files) in :func:`_pyplot` only; every figure function here calls it, so an environment that lost
matplotlib gives one clear error when a figure is asked for, and never on import.

Figures: a simulated record (:func:`plot_record`), ``bwim identify --plot`` (:func:`plot_fit`,
:func:`plot_estimate_extras`), ``bwim calibrate --plot`` (:func:`plot_calibration`),
``bwim explain --plot`` (:func:`plot_sparsity`) and a study's report
(:func:`plot_study_distributions`, :func:`plot_study_against`, :func:`plot_study_classes`);
``bwim weigh``'s report (:func:`plot_traffic_distributions`).
"""
from __future__ import annotations

from pathlib import Path


def _pyplot():
    """``matplotlib.pyplot`` with the Agg backend, or a RuntimeError saying how to install it."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError("plots need matplotlib, a dependency of bwim: pip install matplotlib "
                           "(or reinstall bwim: pip install . from its folder)") from exc
    return plt


def _savefig(fig, path, dpi: int) -> Path:
    """Write ``fig`` to ``path`` atomically (:func:`bwim.io.replacing`): a failed or interrupted
    write leaves no half-written PNG."""
    from bwim.io import replacing

    with replacing(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    return Path(path)


def _save(plt, fig, path: Path, paths: list) -> None:
    """Lay out, write (120 dpi) and close ``fig``, adding ``path`` to ``paths``."""
    fig.tight_layout()
    _savefig(fig, path, 120)
    plt.close(fig)
    paths.append(path)


def plot_record(record, out_dir) -> list[Path]:
    """Axle forces and sensor moments against time, as PNGs in ``out_dir``; returns the paths."""
    plt = _pyplot()
    out_dir = Path(out_dir)
    paths = []
    if record.axle_forces is not None:
        fig, ax = plt.subplots(figsize=(8, 4))
        for i in range(record.axle_forces.shape[1]):
            ax.plot(record.t, record.axle_forces[:, i] / 1e3, label=f"P_{i + 1}")
            if record.static_axle_loads is not None:
                ax.axhline(record.static_axle_loads[i] / 1e3, color=ax.lines[-1].get_color(),
                           lw=0.8, ls="--")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("axle force [kN]")
        ax.set_title("Axle forces (dashed: static loads)")
        ax.legend()
        _save(plt, fig, out_dir / "axle_forces.png", paths)
    fig, ax = plt.subplots(figsize=(8, 4))
    for j in range(record.n_sensors):
        line, = ax.plot(record.t, record.measured_moments[:, j] / 1e3, lw=0.8,
                        label=f"M_{j + 1} at {record.sensor_positions[j]:g} m")
        if record.moments is not None:
            ax.plot(record.t, record.moments[:, j] / 1e3, color=line.get_color(), lw=1.5)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("sagging moment [kN m]")
    ax.set_title("Bending moments at the sensors")
    ax.legend()
    _save(plt, fig, out_dir / "moments.png", paths)
    return paths


def lambda_curve(selection) -> dict | None:
    """The lambda-selection curve of an estimate's :class:`~bwim.estimate.LambdaSelection`
    (``estimate.lambda_selection``), if lambda was chosen over a grid.

    Returns ``{"lambda", "residual", "solution", "gcv", "selection" (the rule: "gcv" or "lcurve"),
    "chosen"}`` (arrays over the grid; the chosen lambda) or None (no selection, a given lambda,
    or fewer than two grid points).
    """
    if selection is None or selection.rule == "given" or len(selection.grid) < 2:
        return None
    import numpy as np

    return {"lambda": np.asarray(selection.grid, float), "residual": np.asarray(selection.residual_norms, float),
            "solution": np.asarray(selection.solution_norms, float),
            "gcv": np.asarray(selection.gcv, float) if selection.gcv else None,
            "selection": selection.rule, "chosen": selection.chosen}


def plot_estimate_extras(out_dir, estimate, truth=None) -> list[Path]:
    """Figures of ``bwim identify --plot`` beyond the fit: identified against true loads
    (``loads.png``, when the method has loads and a truth record is given), the L-curve
    (``lcurve.png``, when lambda was chosen by it) and the GCV function (``gcv.png``, when
    chosen by GCV).  Returns the paths written."""
    import numpy as np

    out_dir = Path(out_dir)
    paths = []
    if estimate.loads is not None and estimate.t is not None:
        plt = _pyplot()
        loads = np.asarray(estimate.loads, float)
        t = np.asarray(estimate.t, float)
        fig, ax = plt.subplots(figsize=(8, 4))
        for i in range(loads.shape[1]):
            line, = ax.plot(t, loads[:, i] / 1e3, lw=1.2, label=f"P_{i + 1} identified")
            if getattr(estimate, "load_std", None) is not None:     # lfm: the 95 % band
                sd = np.asarray(estimate.load_std, float)[:, i]
                ax.fill_between(t, (loads[:, i] - 1.96 * sd) / 1e3, (loads[:, i] + 1.96 * sd) / 1e3,
                                color=line.get_color(), alpha=0.2, lw=0, label=f"P_{i + 1} 95 %")
            if truth is not None and truth.axle_forces is not None and i < truth.axle_forces.shape[1]:
                on = np.interp(t, truth.t, truth.axle_forces[:, i])
                on = np.where(np.isfinite(loads[:, i]), on, np.nan)
                ax.plot(t, on / 1e3, color=line.get_color(), lw=0.8, ls="--", label=f"P_{i + 1} true")
            ax.axhline(estimate.axle_weights[i] / 1e3, color=line.get_color(), lw=0.6, ls=":")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("axle load [kN]")
        ax.set_title(f"{estimate.method}: identified" + (" against true" if truth is not None else "")
                     + " axle loads (dotted: weights, Eq. 3.87)")
        ax.legend(fontsize=8, ncol=2)
        _save(plt, fig, out_dir / "loads.png", paths)
    curve = lambda_curve(estimate.lambda_selection)
    if curve is not None and curve["selection"] == "lcurve":
        plt = _pyplot()
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
        ax.loglog(curve["residual"], curve["solution"], ".-", lw=1)
        if curve["chosen"] is not None:
            j = int(np.argmin(np.abs(np.log(curve["lambda"]) - np.log(curve["chosen"]))))
            ax.loglog(curve["residual"][j], curve["solution"][j], "o", color="C3",
                      label=f"corner: lambda = {curve['chosen']:.3g}")
            ax.legend()
        ax.tick_params(axis="x", which="both", labelrotation=40, labelsize=7)
        ax.set_xlabel("residual norm ||Z - Z_hat|| [N m]")
        ax.set_ylabel("solution norm [N]")
        ax.set_title(f"L-curve ({estimate.method})")
        _save(plt, fig, out_dir / "lcurve.png", paths)
    if curve is not None and curve["selection"] == "gcv" and curve["gcv"] is not None:
        plt = _pyplot()
        fig, ax = plt.subplots(figsize=(5.5, 4.0))
        ax.loglog(curve["lambda"], curve["gcv"], ".-", lw=1)
        if curve["chosen"] is not None:
            ax.axvline(curve["chosen"], color="C3", lw=0.8, label=f"lambda = {curve['chosen']:.3g}")
            ax.legend()
        ax.set_xlabel("lambda")
        ax.set_ylabel("GCV")
        ax.set_title(f"Generalized cross-validation ({estimate.method})")
        _save(plt, fig, out_dir / "gcv.png", paths)
    return paths


def plot_fit(path, t, measured, fitted) -> Path:
    """Measured against fitted moments, one panel a sensor (``fit.png`` of ``bwim identify``)."""
    plt = _pyplot()

    k = measured.shape[1]
    fig, axes = plt.subplots(k, 1, sharex=True, figsize=(7, 2.2 * k), squeeze=False)
    for j, ax in enumerate(axes[:, 0]):
        ax.plot(t, measured[:, j] / 1e3, lw=0.8, label="measured")
        ax.plot(t, fitted[:, j] / 1e3, lw=1.2, label="fitted")
        ax.set_ylabel(f"M_{j + 1} [kN m]")
    axes[0, 0].legend(loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    _savefig(fig, path, 120)
    plt.close(fig)
    return path


def plot_calibration(calibration, problem, path) -> Path:
    """Calibrated lines against the model's (FE beam; the closed form too when the supports are
    not simple), one panel a sensor.  A strain line is compared with the model's moment line
    scaled by the least-squares factor (an estimate of gamma / EI)."""
    import numpy as np

    from bwim.calibration import model_lines

    plt = _pyplot()
    fe, cf = model_lines(problem)
    x = np.linspace(0.0, problem.bridge.span, 601)
    cal = calibration.influence_lines(x)
    k = cal.shape[1]
    fig, axes = plt.subplots(k, 1, sharex=True, figsize=(7, 2.4 * k), squeeze=False)
    for j, ax in enumerate(axes[:, 0]):
        scale = 1.0
        if calibration.quantity == "strain":
            m = fe(x)[:, j]
            scale = float(cal[:, j] @ m / (m @ m))
        ax.plot(x, cal[:, j], lw=1.6, label="calibrated")
        ax.plot(x, scale * fe(x)[:, j], "--", lw=1.0, label="model (FE)")
        if not problem.bridge.is_simply_supported:
            ax.plot(x, scale * cf(x)[:, j], ":", lw=1.0, label="closed form (Eq. 3.56)")
        unit = "m" if calibration.quantity == "moment" else "1/N"
        ax.set_ylabel(f"IL_{j + 1} [{unit}]")
        ax.set_title(f"sensor {j + 1} at x = {problem.sensor_positions[j]:g} m", fontsize=9)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("load position x [m]")
    fig.tight_layout()
    path = Path(path)
    _savefig(fig, path, 120)
    plt.close(fig)
    return path


def plot_sparsity(ex, path) -> Path:
    """Spy plots of the patterns of a :class:`bwim.explanation.Explanation`, one panel each, as a PNG
    (``bwim explain --plot``)."""
    plt = _pyplot()

    pats = [p for p in ex.patterns if p.shape[0] and p.shape[1]]
    fig, axes = plt.subplots(1, max(1, len(pats)), figsize=(4.6 * max(1, len(pats)), 4.4), squeeze=False)
    for ax, p in zip(axes[0], pats):
        m, n = p.shape
        if p.rows is not None and not p.blocks and p.nnz <= 200_000:
            ax.plot(p.cols, p.rows, "s", ms=max(0.3, min(6.0, 300.0 / max(m, n))), color="C0", lw=0)
            ax.set_xlim(-0.5, n - 0.5)
            ax.set_ylim(m - 0.5, -0.5)
        else:
            occ = p.occupancy(400, 400)
            ax.imshow(~occ, cmap="gray", aspect="auto", interpolation="nearest",
                      extent=(-0.5, n - 0.5, m - 0.5, -0.5))
        ax.set_title(f"{p.name}\n{m} x {n}, nnz {p.nnz}", fontsize=9)
        ax.set_xlabel("column")
        ax.set_ylabel("row")
    if not pats:
        axes[0, 0].text(0.5, 0.5, "no constraints, no Hessian", ha="center")
    fig.suptitle(ex.title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    _savefig(fig, path, 110)
    plt.close(fig)
    return path


def _study_labels(study, rows):
    """The labels of the study's methods that have at least one row with status ok."""
    return [m.label for m in study.methods if any(r["method"] == m.label and r["status"] == "ok" for r in rows)]


def plot_study_distributions(study, rows, path) -> Path:
    """Histograms of the errors of each COST 323 criterion, one curve a method (a study's
    ``errors_distribution.png``)."""
    import numpy as np

    from bwim.studies import cost323
    from bwim.studies.report import criterion_errors

    plt = _pyplot()
    labels = _study_labels(study, rows)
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
    _savefig(fig, path, 110)
    plt.close(fig)
    return path


def plot_study_against(study, rows, path, key, xlabel, categorical=False) -> Path:
    """Gross and axle weight errors against the rows' column ``key`` (a scatter, or boxes of
    |error| per category when ``categorical``; a study's ``error_vs_*.png``)."""
    import math

    import numpy as np

    from bwim.studies.report import row_number

    plt = _pyplot()
    labels = _study_labels(study, rows)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    ok = [r for r in rows if r["status"] == "ok"]
    if categorical:
        rough = {r["road"]: row_number(r, "roughness_Gd0_1e-6m3") for r in ok}
        cats = sorted(rough, key=lambda p: (math.isnan(rough[p]), 0 if math.isnan(rough[p]) else rough[p], p))
    for ax, (col, what) in zip(axes, [("err_gross", "gross weight"), ("axles", "axle weights")]):
        for j, lab in enumerate(labels):
            mine = [r for r in ok if r["method"] == lab]
            if col == "err_gross":
                pairs = [(r[key] if categorical else row_number(r, key), row_number(r, "err_gross")) for r in mine]
            else:
                pairs = [(r[key] if categorical else row_number(r, key), row_number(r, f"err_axle_{i}"))
                         for r in mine for i in range(1, int(row_number(r, "n_axles")) + 1)]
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
    _savefig(fig, path, 110)
    plt.close(fig)
    return path


def plot_study_classes(study, classes, path) -> Path:
    """delta_min of each method and criterion against the COST 323 class tolerances (a study's
    ``cost323_classes.png``)."""
    import numpy as np

    from bwim.studies import cost323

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
    _savefig(fig, path, 110)
    plt.close(fig)
    return path


def plot_traffic_distributions(log, path, truth=None) -> Path:
    """Histograms of a traffic log's gross weights and axle loads [kN] and speeds [m/s] (``bwim
    weigh``'s ``distributions.png``), the truth's (:func:`bwim.traffic.read_vehicles`) as lines."""
    import numpy as np

    plt = _pyplot()
    found = {"gross weight [kN]": [r.gross_weight_N / 1e3 for r in log],
             "axle load [kN]": [w / 1e3 for r in log for w in r.axle_weights_N],
             "speed [m/s]": [r.speed_m_s for r in log]}
    true = None if truth is None else {
        "gross weight [kN]": [v.gross_weight / 1e3 for v in truth],
        "axle load [kN]": [w / 1e3 for v in truth for w in v.axle_weights],
        "speed [m/s]": [v.speed for v in truth]}
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, (name, values) in zip(axes, found.items()):
        v = np.asarray(values, dtype=float)
        v = v[np.isfinite(v)]
        both = np.concatenate([v, np.asarray(true[name], dtype=float)]) if true else v
        bins = np.histogram_bin_edges(both if both.size else np.zeros(1), bins=20)
        ax.hist(v, bins=bins, color="C0", alpha=0.7, label="found")
        if true:
            ax.hist(true[name], bins=bins, histtype="step", color="k", lw=1.2, label="true")
        ax.set_xlabel(name)
        ax.set_ylabel("count")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Traffic log: {len(log)} vehicles ({log.method})")
    fig.tight_layout()
    _savefig(fig, path, 110)
    plt.close(fig)
    return Path(path)
