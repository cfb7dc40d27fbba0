"""Figures (matplotlib, optional: ``pip install bwim[plot]``)."""
from __future__ import annotations

from pathlib import Path


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError("plots need matplotlib: pip install 'bwim[plot]'") from exc
    return plt


def _save(plt, fig, path: Path, paths: list) -> None:
    """Lay out, write (120 dpi) and close ``fig``, adding ``path`` to ``paths``."""
    fig.tight_layout()
    fig.savefig(path, dpi=120)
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


def lambda_curve(info: dict) -> dict | None:
    """The lambda-selection curve of an estimate's ``info``, if it has one.

    Either ``info["lcurve"]``, a table with arrays ``lambda``, ``residual_norm`` and
    ``solution_norm`` (and optionally ``gcv``), or the keys DP writes (``lambda_grid``,
    ``residual_norms_Nm``, ``solution_norms_N``, ``gcv``, ``lambda_selection``).  Returns
    ``{"lambda", "residual", "solution", "gcv" (or None), "selection", "chosen"}`` or None.
    """
    info = info or {}
    lc = info.get("lcurve")
    if isinstance(lc, dict) and all(k in lc for k in ("lambda", "residual_norm", "solution_norm")):
        lam, res, sol, gcv = lc["lambda"], lc["residual_norm"], lc["solution_norm"], lc.get("gcv")
        selection = str(info.get("lambda_selection", "lcurve"))
    elif all(k in info for k in ("lambda_grid", "residual_norms_Nm", "solution_norms_N")):
        lam, res, sol, gcv = (info["lambda_grid"], info["residual_norms_Nm"], info["solution_norms_N"],
                              info.get("gcv"))
        selection = str(info.get("lambda_selection", ""))
    else:
        return None
    import numpy as np

    out = {"lambda": np.asarray(lam, float), "residual": np.asarray(res, float),
           "solution": np.asarray(sol, float), "gcv": None if gcv is None else np.asarray(gcv, float),
           "selection": selection, "chosen": info.get("lambda")}
    n = out["lambda"].size
    if n < 2 or out["residual"].size != n or out["solution"].size != n:
        return None
    return out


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
    curve = lambda_curve(estimate.info)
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
