"""The best linear-Gaussian estimator of the ISO-C reference crossing's loads: a bound for the LFM.

The acceptance line asks the latent force model (``method = "lfm"``) for an ISO-C 10 m/s load error (Eq. 3.86)
of at most 0.35 of the constant baseline's (each axle's true static load held) on the reference
crossing (problems/reference.toml, 200 Hz, 5 % noise; the records of scripts/lfm_reference.py).
Given its hyperparameters the LFM is a linear smoother of the record, so the linear minimum-mean-
square-error (LMMSE, Wiener) estimator that knows the TRUE second-order statistics of the dynamic
axle loads bounds it in expectation.  This script estimates that bound:

1. an ensemble of crossings (road seeds ``--ensemble-seeds``, default 101..400; same speed and entry
   time, so the same time grid and active samples) gives the dynamic axle loads
   ``d = axle_forces - static`` at the sample times;
2. their covariance, (a) the ensemble's, Ledoit-Wolf-shrunk toward its diagonal, and (b) a
   stationary (Toeplitz) estimate per axle pair averaged over the lags; each also with the
   cross-axle blocks zeroed ("diag"), the ensemble mean removed ("+mean") or not (the second
   moment, a zero-mean prior);
3. on the test records the posterior mean of the loads ``P = w + d`` with a flat prior on the
   static weights ``w``: ``Z = Phi M P + e`` (:func:`bwim.estimators.dp.stacked_system`, the
   modal model with 4 modes as the LFM uses and every FE DOF to show model error is not what
   limits; ``M`` maps the loads at the sample times to the interval loads, ``(s_j + s_{j+1})/2``),
   ``e`` with the simulator's noise std per sensor (noise_level x std of that sensor's noise-free
   moment, :func:`bwim.model.measurement.add_noise`), solved densely by
   :func:`bwim.estimators.dp.gaussian_prior_loads`; the estimate is of the loads at the sample
   times directly, scored as scripts/lfm_reference.py scores the LFM and DP+USC (which it runs on
   the same records), and beside a "noise-free" oracle (the same LMMSE at 0.1 % noise).

Run:  python scripts/lfm_oracle_bound.py [--seeds 1 2 3] [--ensemble 300] [--no-methods]
"""
from __future__ import annotations

import argparse
import os
import time
import tomllib
from pathlib import Path

import numpy as np

import bwim
from bwim.estimators import dp as D
from bwim.model.statespace import model_for_problem, record_stages
from bwim.problem import problem_from_dict
from bwim.scoring import load_error_percent

ROOT = Path(__file__).resolve().parent.parent
ROAD, SPEED = "ISO-C", 10.0


def record(seed, noise_seed, level=0.05):
    """The reference crossing of scripts/lfm_reference.py (ISO-C, 10 m/s, 200 Hz)."""
    data = tomllib.loads((ROOT / "problems" / "reference.toml").read_text())
    data["road"].update(profile=ROAD, seed=seed)
    data["vehicle"]["speed"] = SPEED
    data["measurement"].update(sampling_rate=200.0, noise_level=level, noise_seed=noise_seed)
    problem = problem_from_dict(data, source=ROOT / "problems" / "reference.toml")
    return problem, bwim.simulate(problem)


def ledoit_wolf(X, target):
    """Shrunk covariance (1 - a) S + a T of the rows of the centred X (n, p) toward T (p, p).

    The intensity a = sum Var(s_ij) / sum (s_ij - t_ij)^2 (Ledoit & Wolf 2004; with T the
    diagonal of S this is Schaefer & Strimmer 2005 target D), clipped to [0, 1]."""
    n = X.shape[0]
    S = X.T @ X / n
    X2 = X * X
    var = (X2.T @ X2 / n - S * S) / n           # Var of each s_ij, sum over k of (x_ki x_kj - s_ij)^2 / n^2
    a = float(np.clip(var.sum() / ((S - target) ** 2).sum(), 0.0, 1.0))
    return (1 - a) * S + a * target, a


def stationary(X, n_axles):
    """Toeplitz covariance from the rows of X (n, N*n_axles, sample-major): per axle pair (a, b)
    c_ab(tau) = mean over j and the ensemble of x_a(j) x_b(j + tau), tau = -(N-1)..N-1."""
    n = X.shape[0]
    Y = X.reshape(n, -1, n_axles)
    N = Y.shape[1]
    nfft = 2 * N
    F = np.fft.rfft(Y, nfft, axis=1)                                  # (n, nfft/2+1, a)
    C = np.zeros((N * n_axles, N * n_axles))
    lag = np.arange(N)[None, :] - np.arange(N)[:, None]              # j2 - j1
    for a in range(n_axles):
        for b in range(n_axles):
            xc = np.fft.irfft((np.conj(F[:, :, a]) * F[:, :, b]).mean(0), nfft)   # sum_j x_a(j) x_b(j+tau)
            counts = N - np.abs(np.arange(-N + 1, N))
            c = np.concatenate([xc[nfft - N + 1:], xc[:N]]) / counts          # tau = -(N-1)..N-1
            C[a::n_axles, b::n_axles] = c[lag + N - 1]
    C = 0.5 * (C + C.T)
    # the lag-averaged estimate need not be positive semidefinite: clip its negative eigenvalues
    lam, V = np.linalg.eigh(C)
    return (V * np.clip(lam, 0.0, None)) @ V.T


def interval_map(active):
    """M (n_active_cells, n_active_cells): the interval load of cell (j, a) as the mean of the
    loads at t_j and t_{j+1} when both are unknowns, else the load at t_j (cells sample-major)."""
    cells = np.argwhere(active)
    index = {tuple(c): i for i, c in enumerate(cells)}
    M = np.zeros((len(cells), len(cells)))
    for i, (j, a) in enumerate(cells):
        nxt = index.get((j + 1, a))
        if nxt is None:
            M[i, i] = 1.0
        else:
            M[i, i] = M[i, nxt] = 0.5
    return M


def lmmse_loads(Phi_s, z, noise_var, C, B, mean=None):
    """Posterior mean of the loads at the active sample cells: flat prior on the static weights,
    d ~ (mean, C), Z = Phi_s (B w + d) + e (:func:`bwim.estimators.dp.gaussian_prior_loads`)."""
    if mean is None:
        return D.gaussian_prior_loads(Phi_s, z, noise_var, C, B)
    return mean + D.gaussian_prior_loads(Phi_s, z - Phi_s @ mean, noise_var, C, B)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--ensemble", type=int, default=300, help="road seeds 101..100+n")
    ap.add_argument("--no-methods", action="store_true", help="skip LFM and DP+USC")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()

    # 1. the ensemble of dynamic axle loads on the common grid
    problem0, rec0 = record(args.seeds[0], args.seeds[0])
    h = rec0.t[1] - rec0.t[0]
    n_axles = rec0.axle_forces.shape[1]
    ens, ens_records = [], []
    for s in range(101, 101 + args.ensemble):
        _, r = record(s, s, level=0.0)
        if not np.array_equal(r.t, rec0.t) or not np.all(np.isfinite(r.axle_forces)):
            raise SystemExit(f"road seed {s}: a different time grid or non-finite loads")
        ens.append((r.axle_forces - r.static_axle_loads).reshape(-1))
        if len(ens_records) < 20:
            ens_records.append(r)
    Xfull = np.array(ens)                                     # (n, N*a), sample-major
    print(f"ensemble: {args.ensemble} crossings in {time.perf_counter() - t_start:.1f} s; dynamic load std "
          f"by axle {np.sqrt((Xfull.reshape(len(ens), -1, n_axles) ** 2).mean((0, 1))).round(0)} N", flush=True)

    models = {"4 modes": model_for_problem(problem0, h, modes=4, coordinates="modal"),
              "all DOFs": model_for_problem(problem0, h, modes=0)}
    st0 = record_stages(problem0, rec0, models["4 modes"])
    active = st0.active
    flat_active = active.reshape(-1)
    X = Xfull[:, flat_active]                                 # the active cells only
    mu = X.mean(0)
    n = X.shape[0]
    mean_rms = np.sqrt((mu ** 2).mean())
    print(f"ensemble mean of d: rms {mean_rms:.0f} N over the active cells (its standard error "
          f"{np.sqrt(X.var(0).mean() / n):.0f} N; d rms {np.sqrt((X ** 2).mean()):.0f} N)", flush=True)

    # 2. covariances: (a) ensemble + Ledoit-Wolf toward the diagonal, (b) stationary (Toeplitz)
    ax = np.argwhere(active)[:, 1]
    same = ax[:, None] == ax[None, :]
    covs = {}
    for tag, Xc, m in (("", X, None), ("+mean", X - mu, mu)):
        S_diag = np.diag((Xc ** 2).mean(0))
        Ca, a = ledoit_wolf(Xc, S_diag)
        Cst_full = stationary(Xfull - (0 if m is None else Xfull.mean(0)), n_axles)
        Cb = Cst_full[np.ix_(flat_active, flat_active)]
        Ca2, a2 = ledoit_wolf(Xc, Cb)
        covs[f"(a) ensemble LW-diag{tag}"] = (Ca, m)
        covs[f"(a') ensemble LW-stat{tag}"] = (Ca2, m)
        covs[f"(a) diag-axle blocks{tag}"] = (np.where(same, Ca, 0.0), m)
        covs[f"(b) stationary{tag}"] = (Cb, m)
        covs[f"(b) stationary diag-axle{tag}"] = (np.where(same, Cb, 0.0), m)
        print(f"shrinkage{tag or ' (second moment)'}: toward diagonal {a:.3f}, toward stationary {a2:.3f}",
              flush=True)
    B = (ax[:, None] == np.arange(n_axles)[None, :]).astype(float)
    M = interval_map(active)
    Phis, model_var = {}, {}
    for name, model in models.items():
        st = record_stages(problem0, rec0, model)
        if not np.array_equal(st.active, active):
            raise SystemExit(f"{name}: different active cells")
        Phis[name] = D.stacked_system(st) @ M
        # the model's error on noise-free ensemble records driven by their true loads, per sensor:
        # negligible beside 5 % noise (about 1 % of a sensor's std), the floor at 0.1 %
        err = np.array([(Phis[name] @ r.axle_forces[active]).reshape(-1, r.moments.shape[1]) - r.moments
                        for r in ens_records])
        model_var[name] = (err ** 2).mean((0, 1))
        print(f"model error {name}: rms / sensor std {np.sqrt(model_var[name]) / rec0.moments.std(0)}", flush=True)
    print(f"set-up done in {time.perf_counter() - t_start:.1f} s (load average {os.getloadavg()[0]:.1f})",
          flush=True)

    # 3-4. the test records
    rows = {}
    for seed in args.seeds:
        problem, rec = record(seed, seed)
        _, quiet = record(seed, seed, level=0.001)
        if not np.array_equal(record_stages(problem, rec, models["4 modes"]).active, active):
            raise SystemExit(f"seed {seed}: different active cells")
        truth = rec.axle_forces
        base = load_error_percent(np.where(np.isfinite(truth), rec.static_axle_loads, np.nan), truth)

        def ratio(cell_loads):
            out = np.full(truth.shape, np.nan)
            out[active] = cell_loads
            return float(np.mean(load_error_percent(out, truth) / base))

        res = {}
        s_true = (truth - rec.static_axle_loads)[active]
        for mname, Phi in Phis.items():
            # model error: the noise-free moments against the model driven by the true loads
            zt = Phi @ (B @ rec.static_axle_loads + s_true)
            res[f"model error {mname} [% of moment rms]"] = 100 * np.sqrt(((zt - rec.moments.reshape(-1)) ** 2).mean()
                                                                          / (rec.moments ** 2).mean())
            for level, r, extra, label in ((0.05, rec, 0.0, ""), (0.001, quiet, 0.0, ", 0.1 % noise"),
                                           (0.001, quiet, model_var[mname], ", 0.1 % noise + model-error var")):
                noise_var = np.tile((level * r.moments.std(axis=0)) ** 2 + extra, rec.t.size)
                z = r.measured_moments.reshape(-1)
                for cname, (C, m) in covs.items():
                    if level != 0.05 and not cname.startswith(("(a) ensemble LW-diag", "(b) stationary+mean")):
                        continue
                    res[f"LMMSE {cname}, {mname}{label}"] = ratio(lmmse_loads(Phi, z, noise_var, C, B, m))
        if not args.no_methods:
            res["LFM (bwim.identify lfm)"] = float(np.mean(load_error_percent(
                bwim.identify(problem, rec, method="lfm").loads, truth) / base))
            res["DP+USC (modes 10)"] = float(np.mean(load_error_percent(
                bwim.identify(problem, rec, method="dp-usc", modes=10).loads, truth) / base))
        for k, v in res.items():
            rows.setdefault(k, []).append(v)
        print(f"seed {seed} done (load average {os.getloadavg()[0]:.1f})", flush=True)

    print(f"\nISO-C 10 m/s, 5 % noise, load error / constant baseline (Eq. 3.86), ensemble {args.ensemble}")
    print(f"{'estimator':62s} " + " ".join(f"seed {s:<3d}" for s in args.seeds) + "   mean   (min-max)")
    for k, v in rows.items():
        print(f"{k:62s} " + " ".join(f"{x:8.3f}" for x in v) + f"  {np.mean(v):.3f}  ({min(v):.3f}-{max(v):.3f})")
    print(f"total {time.perf_counter() - t_start:.0f} s, load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
