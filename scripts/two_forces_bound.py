"""How well can any regularisation do on the two-moving-forces benchmark?

The acceptance line asked DP+USC to beat the constant baseline (each force's true static value held, 7.9 %
load error, Eq. 3.86) "by a clear margin" on ``problems/two_moving_forces.toml`` at 5 % noise.
This script separates what the record allows from what zero-order Tikhonov (the chapter's
Eq. 3.73, which DP+USC uses for the dynamic part) can extract, seed by seed:

* ``DP+USC gcv``   -- the package's estimator with the lambda GCV picks;
* ``DP+USC best``  -- the same with the lambda that is best *against the truth* on a fine grid
  (33 values, 1e-4..1e1): the floor of zero-order Tikhonov with an unpenalised static part;
* ``white best``   -- the dense Gaussian posterior (:func:`bwim.estimators.dp.gaussian_prior_loads`)
  with a white prior on the dynamic part and each sensor's true noise variance: the Bayes
  estimate that zero-order Tikhonov is, with the best prior variance;
* ``smooth best``  -- a Matern-3/2 prior (correlation time and variance chosen against the truth):
  what a smoothness regulariser could do;
* ``LFM``          -- the latent force model (``bwim.identify(method="lfm")``: two
  damped modes a load (the settings' default components), hyperparameters by maximum likelihood from the record alone);
* ``spectral``     -- a prior that knows the forces' harmonics (frequencies, amplitudes, and the
  phase relation between the two forces; the phases themselves random;
  :func:`bwim.estimators.dp.harmonic_prior_covariance`): what the data allow given the right
  prior.

All loads are compared at the sample times (:func:`bwim.model.statespace.loads_at_samples`), with the
10-mode model used by the test.  Measured (seeds 1-6, 5 % noise), mean ratio to the baseline:
DP+USC gcv 0.936, DP+USC best 0.879, white best 0.871, smooth best 0.784, spectral 0.178.  No
lambda gives zero-order Tikhonov a clear margin (the best lambda, ~0.03, is known only from the
truth; GCV picks 0.1-0.2); the record itself would allow one, given a prior on the loads' spectrum.

Run:  /work/venv/bin/python scripts/two_forces_bound.py [--seeds 1 2 3] [--noise 0.05] [--modes 10]
"""
from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import numpy as np

import bwim.api as api
from bwim.estimators import dp as D
from bwim.scoring import load_error_percent
from bwim.problem import problem_from_dict
from bwim.model.statespace import loads_at_samples, model_for_problem, record_stages

ROOT = Path(__file__).resolve().parent.parent
PROBLEM = ROOT / "problems" / "two_moving_forces.toml"


def benchmark(noise: float, seed: int):
    data = tomllib.loads(PROBLEM.read_text())
    data["measurement"].update(noise_level=noise, noise_seed=seed)
    problem = problem_from_dict(data, source=PROBLEM)
    return problem, api.simulate(problem)


def matern32(t_mid, axle, ell, var):
    d = np.sqrt(3.0) * np.abs(t_mid[:, None] - t_mid[None, :]) / ell
    return np.where(axle[:, None] == axle[None, :], var * (1 + d) * np.exp(-d), 0.0)


def one_seed(noise, seed, modes, grid, delayed=False):
    problem, rec = benchmark(noise, seed)
    t = rec.t
    h = t[1] - t[0]
    truth = rec.axle_forces
    baseline = load_error_percent(np.where(np.isfinite(truth), rec.static_axle_loads, np.nan), truth)
    row = {"baseline": baseline}

    row["LFM"] = load_error_percent(api.identify(problem, rec, method="lfm").loads, truth)
    if delayed:     # the delayed-road prior (lfm_sharing = "delayed"), default components
        row["LFM delayed"] = load_error_percent(api.identify(problem, rec, method="lfm", sharing="delayed").loads, truth)
    est = D.identify_dp(problem, rec, usc=True, regularization="gcv", modes=modes)
    row["DP+USC gcv"] = load_error_percent(est.loads, truth)
    row["DP+USC best"] = min((load_error_percent(D.identify_dp(problem, rec, usc=True, regularization=lam,
                                                               modes=modes).loads, truth)
                              for lam in grid), key=np.mean)

    model = model_for_problem(problem, h, modes=modes)
    st = record_stages(problem, rec, model)
    Phi = D.stacked_system(st)
    cells = np.argwhere(st.active)                       # (sample j, axle i) of each unknown
    axle, t_mid = cells[:, 1], t[cells[:, 0]] + h / 2    # P_j is the force at t_j + h/2
    B = (axle[:, None] == np.arange(st.n_axles)[None, :]).astype(float)
    sensor_var = (rec.measured_moments - rec.moments).var(axis=0)
    noise_var = np.tile(np.maximum(sensor_var, 1e-12 * rec.moments.var(axis=0).max()), t.size)

    def posterior_error(C):
        p = D.gaussian_prior_loads(Phi, rec.measured_moments, noise_var, C, B)
        P = np.full(st.active.shape, np.nan)
        P[st.active] = p
        return load_error_percent(loads_at_samples(P, st.active), truth)

    n = len(cells)
    row["white best"] = min((posterior_error(v * np.eye(n)) for v in (3e5, 1e6, 2e6, 4e6, 8e6)), key=np.mean)
    row["smooth best"] = min((posterior_error(matern32(t_mid, axle, ell, v))
                              for ell in (0.01, 0.02, 0.04) for v in (1e6, 3e6, 6e6)), key=np.mean)
    row["spectral"] = posterior_error(D.harmonic_prior_covariance(problem.passages[0].forces, t_mid, axle)
                                      + 1e-6 * np.eye(n))
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    ap.add_argument("--noise", type=float, default=0.05)
    ap.add_argument("--modes", type=int, default=10)
    ap.add_argument("--delayed", action="store_true", help="add the LFM row with lfm_sharing = 'delayed'")
    args = ap.parse_args(argv)
    grid = np.logspace(-4, 1, 33)
    rows = [one_seed(args.noise, s, args.modes, grid, args.delayed) for s in args.seeds]
    names = list(rows[0])
    print(f"two moving forces, {args.noise:.0%} noise, {args.modes} modes: load error (Eq. 3.86) "
          f"[%] front/rear, and mean ratio to the constant baseline")
    print(f"{'seed':>4s} " + " ".join(f"{k:>14s}" for k in names))
    for s, r in zip(args.seeds, rows):
        print(f"{s:4d} " + " ".join(f"{r[k][0]:6.2f}/{r[k][1]:6.2f}" .rjust(14) for k in names))
    ratio = {k: np.mean([np.mean(r[k] / r["baseline"]) for r in rows]) for k in names}
    print(f"{'mean':>4s} " + " ".join(f"{ratio[k]:14.3f}" for k in names) + "   (ratio to baseline)")


if __name__ == "__main__":
    main()
