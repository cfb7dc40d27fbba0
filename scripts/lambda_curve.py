"""Draw the L-curve and the DP / DP+USC errors against lambda.

For a simulated record (default: ``problems/two_moving_forces.toml`` as it is; any problem with
``--set section.key=value`` changes) it sweeps lambda over a grid and writes

* ``lcurve.png``: log ||Z - Z_hat|| against log ||P|| (plain DP) and log ||(I - Pi) P|| (the
  converged USC), with the GCV and the L-curve corner's choices marked;
* ``errors.png``: the load error (Eq. 3.86) and the static weight error (Eq. 3.88) of DP and
  DP+USC against lambda, with the constant-baseline load error;
* ``lambda_curve.csv``: the numbers.

Run:  /work/venv/bin/python scripts/lambda_curve.py --out out/lambda [--problem FILE]
          [--set measurement.noise_level=0.01] [--modes 10]
"""
from __future__ import annotations

import argparse
import csv
import tomllib
from pathlib import Path

import numpy as np

import bwim.api as api
from bwim.estimators import dp as D
from bwim.scoring import load_error_percent
from bwim.problem import problem_from_dict
from bwim.model.statespace import model_for_problem, record_stages

ROOT = Path(__file__).resolve().parent.parent


def _value(text):
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default=str(ROOT / "problems" / "two_moving_forces.toml"))
    ap.add_argument("--set", action="append", default=[], help="section.key=value (repeatable)")
    ap.add_argument("--modes", type=int, default=10)
    ap.add_argument("--out", required=True)
    ap.add_argument("--grid", type=float, nargs=3, default=(-6, 2, 33),
                    metavar=("LOG10_MIN", "LOG10_MAX", "N"))
    args = ap.parse_args(argv)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(args.problem)
    data = tomllib.loads(path.read_text())
    for item in args.set:
        key, _, val = item.partition("=")
        sec, _, name = key.partition(".")
        data.setdefault(sec, {})[name] = _value(val)
    problem = problem_from_dict(data, source=path.resolve())
    record = api.simulate(problem)
    z = record.measured_moments
    model = model_for_problem(problem, float(np.median(np.diff(record.t))), modes=args.modes)
    st = record_stages(problem, record, model)
    grid = np.logspace(args.grid[0], args.grid[1], int(args.grid[2]))
    rows = []
    plain_pts, usc_pts = [], []
    for lam in grid:
        plain_pts.append(D.evaluate_lambda(model, st, z, lam, usc_fixed_point=False))
        usc_pts.append(D.evaluate_lambda(model, st, z, lam, usc_fixed_point=True))
        e_dp = D.identify_dp(problem, record, usc=False, regularization=lam, modes=args.modes)
        e_usc = D.identify_dp(problem, record, usc=True, regularization=lam, modes=args.modes)
        rows.append({
            "lambda": lam,
            "dp_residual_Nm": plain_pts[-1].residual_norm, "dp_solution_N": plain_pts[-1].solution_norm,
            "dp_gcv": plain_pts[-1].gcv,
            "usc_residual_Nm": usc_pts[-1].residual_norm, "usc_seminorm_N": usc_pts[-1].solution_norm,
            "usc_gcv": usc_pts[-1].gcv,
            **{f"dp_load_err_{i + 1}": v for i, v in enumerate(load_error_percent(e_dp.loads, record.axle_forces))},
            **{f"usc_load_err_{i + 1}": v for i, v in enumerate(load_error_percent(e_usc.loads, record.axle_forces))},
            **{f"dp_weight_err_{i + 1}": v for i, v in enumerate(100 * (e_dp.axle_weights / record.static_axle_loads - 1))},
            **{f"usc_weight_err_{i + 1}": v for i, v in enumerate(100 * (e_usc.axle_weights / record.static_axle_loads - 1))},
        })
    held = np.where(np.isfinite(e_usc.loads), record.static_axle_loads[None, :], np.nan)
    baseline = load_error_percent(held, record.axle_forces)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with (out / "lambda_curve.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    n_axles = record.axle_forces.shape[1]
    fig, ax = plt.subplots(figsize=(6, 5))
    for pts, label in ((plain_pts, "DP: ||P||"), (usc_pts, "DP+USC: ||(I - Pi) P||")):
        r = np.array([p.residual_norm for p in pts])
        s = np.array([p.solution_norm for p in pts])
        ax.loglog(r, s, ".-", label=label)
        k_gcv = int(np.argmin([p.gcv for p in pts]))
        corner, _ = D.lcurve_corner(grid, r, s)
        k_lc = int(np.argmin(np.abs(np.log(grid / corner))))
        ax.plot(r[k_gcv], s[k_gcv], "o", mfc="none", ms=10, label=f"{label.split(':')[0]} GCV, lambda={grid[k_gcv]:.2g}")
        ax.plot(r[k_lc], s[k_lc], "s", mfc="none", ms=10, label=f"{label.split(':')[0]} corner, lambda={corner:.2g}")
    ax.set_xlabel("residual ||Z - Z_hat|| [N m]")
    ax.set_ylabel("solution (semi)norm [N]")
    ax.set_title(f"L-curve: {path.name}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "lcurve.png", dpi=120)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 7), sharex=True)
    for i in range(n_axles):
        a1.semilogx(grid, [r[f"dp_load_err_{i + 1}"] for r in rows], "--", label=f"DP axle {i + 1}")
        a1.semilogx(grid, [r[f"usc_load_err_{i + 1}"] for r in rows], "-", label=f"DP+USC axle {i + 1}")
        a1.axhline(baseline[i], color="k", lw=0.8, ls=":")
        a2.semilogx(grid, [r[f"dp_weight_err_{i + 1}"] for r in rows], "--", label=f"DP axle {i + 1}")
        a2.semilogx(grid, [r[f"usc_weight_err_{i + 1}"] for r in rows], "-", label=f"DP+USC axle {i + 1}")
    a1.set_ylabel("load error, Eq. 3.86 [%]")
    a1.set_ylim(0, 60)
    a1.set_title("dotted: each axle's static load held constant")
    a2.set_ylabel("weight error, Eq. 3.88 [%]")
    a2.set_ylim(-10, 10)
    a2.axhspan(-3, 3, color="0.9")
    a2.set_xlabel("lambda (dimensionless, StateSpaceModel.load_penalty)")
    a1.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "errors.png", dpi=120)
    print(f"wrote {out / 'lcurve.png'}, {out / 'errors.png'}, {out / 'lambda_curve.csv'}")


if __name__ == "__main__":
    main()
