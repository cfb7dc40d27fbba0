"""Method I, DP, DP+USC, MHE and LFM on a grid of speeds, roads and noise from the reference problem.

The grid: ``problems/reference.toml`` at speeds 10, 20, 30 m/s, roads smooth, ISO-A,
ISO-B, noise 0 and 5 %, sampled at ``--rate`` (200 Hz).  Each record is simulated by the forward
model (the half-car on the road, so the axle forces are the truth) and identified by

* Method I (static NLP, Ipopt; Section 3.4.1): constant weights, no loads;
* DP (plain Tikhonov, lambda by GCV) and DP+USC (lambda by GCV on the USC fixed point);
* MHE (``bwim.estimators.mhe``: static component, exact arrival cost, its default window, step
  and solver unless ``--window``/``--step`` [s] are given) at DP+USC's lambda: the same semantics,
  and MHE's own "gcv" would pick the same value (it calls DP's GCV on the USC fixed point);
  ``--mhe-bounds`` adds 0 <= P;
* LFM (``bwim.estimators.lfm``: the latent force model, its hyperparameters by maximum
  likelihood, the Kalman smoother's loads).

Per record and method: static weight errors (Eq. 3.88, each axle and gross), load errors
(Eq. 3.86 on the samples each axle is on the span; Method I's constant weights held as loads),
and the wall time (the whole identify call: lambda selection included for DP and DP+USC, the
model's build and the record's windows for MHE; MHE's lambda came from DP+USC).  For the MHE also
the error of the emitted (lagged) loads' average (Eq. 3.87) and the real-time factor.

Writes ``<out>/compare_methods.csv``, ``<out>/compare_methods.md`` (the table) and
``<out>/loads_<case>.png`` (identified against true loads for ``--figure-case``).

Run:  /work/venv/bin/python scripts/compare_methods.py [--out out/compare_methods] [--rate 200]
"""
from __future__ import annotations

import argparse
import csv
import itertools
import time
import tomllib
from pathlib import Path

import numpy as np

import bwim.api as api
from bwim.scoring import load_error_percent, weight_error_percent
from bwim.problem import problem_from_dict

ROOT = Path(__file__).resolve().parent.parent
SPEEDS = (10.0, 20.0, 30.0)
ROADS = ("smooth", "ISO-A", "ISO-B")
NOISES = (0.0, 0.05)


def variant(path: Path, speed, road, noise, rate):
    data = tomllib.loads(path.read_text())
    data["vehicle"]["speed"] = speed
    data["road"]["profile"] = road
    data["measurement"].update({"noise_level": noise, "sampling_rate": rate})
    return problem_from_dict(data, source=path)


def timed(func):
    t0 = time.perf_counter()
    out = func()
    return out, time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default=str(ROOT / "problems" / "reference.toml"))
    ap.add_argument("--rate", type=float, default=200.0, help="sampling rate [Hz]")
    ap.add_argument("--window", type=float, default=None,
                    help="MHE window [s] (default: the MHE's, 0.5 s capped at 100 samples)")
    ap.add_argument("--step", type=float, default=None,
                    help="MHE time between solves [s] (default: the MHE's, a tenth of the window)")
    ap.add_argument("--mhe-bounds", action="store_true", help="MHE with 0 <= P")
    ap.add_argument("--out", default=str(ROOT / "out" / "compare_methods"))
    ap.add_argument("--figure-case", default="20-ISO-A-5", help="speed-road-noise%% of the figure")
    ap.add_argument("--quick", action="store_true", help="two cases only (a smoke run)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = Path(args.problem)

    grid = list(itertools.product(SPEEDS, ROADS, NOISES))
    if args.quick:
        grid = [(20.0, "ISO-A", 0.05), (10.0, "ISO-B", 0.05)]
    rows = []
    figure = None
    for speed, road, noise in grid:
        problem = variant(path, speed, road, noise, args.rate)
        record = api.simulate(problem)
        true_w = record.static_axle_loads
        truth = record.axle_forces
        h = float(np.median(np.diff(record.t)))
        window = None if args.window is None else max(2, int(round(args.window / h)))
        step = None if args.step is None else max(1, int(round(args.step / h)))
        ests = {}
        ests["Method I"] = timed(lambda: api.identify(problem, record, method="static"))
        ests["DP"] = timed(lambda: api.identify(problem, record, method="dp", regularization="gcv"))
        ests["DP+USC"] = timed(lambda: api.identify(problem, record, method="dp-usc", regularization="gcv"))
        lam = ests["DP+USC"][0].info["lambda"]
        ests["MHE"] = timed(lambda: api.identify(problem, record, method="mhe", regularization=lam,
                                                 window=window, step=step,
                                                 nonnegative=bool(args.mhe_bounds)))
        ests["LFM"] = timed(lambda: api.identify(problem, record, method="lfm"))
        on = np.isfinite(ests["DP+USC"][0].loads)
        case = f"{speed:g}-{road}-{noise * 100:g}"
        for name, (est, dt) in ests.items():
            werr = weight_error_percent(est.axle_weights, true_w)
            if est.loads is not None:
                loads = est.loads
            else:                                   # Method I: the constant weights held
                loads = np.where(on, est.axle_weights[None, :], np.nan)
            lerr = load_error_percent(loads, np.where(np.isfinite(loads), truth, np.nan))
            row = {"case": case, "speed_m_s": speed, "road": road, "noise_percent": 100 * noise,
                   "method": name, "lambda": est.info.get("lambda", ""),
                   "weight_error_1_percent": werr[0], "weight_error_2_percent": werr[1],
                   "gross_error_percent": werr[-1],
                   "load_error_1_percent": lerr[0], "load_error_2_percent": lerr[1],
                   "time_s": dt, "real_time_factor": est.info.get("real_time_factor", ""),
                   "emitted_weight_error_1_percent": "", "emitted_weight_error_2_percent": ""}
            if name == "MHE":
                em = weight_error_percent(np.asarray(est.info["emitted_load_means_N"]), true_w)
                row.update({"emitted_weight_error_1_percent": em[0],
                            "emitted_weight_error_2_percent": em[1],
                            "window_s": est.info["window_s"], "solver": est.info["solver"]})
            rows.append(row)
        r = {row["method"]: row for row in rows[-len(ests):]}
        print(f"{case:>14}: weight errors [%] " + "; ".join(
            f"{m} {r[m]['weight_error_1_percent']:+.2f}/{r[m]['weight_error_2_percent']:+.2f}" for m in r)
            + f"  | MHE - DP+USC {max(abs(r['MHE']['weight_error_1_percent']) - abs(r['DP+USC']['weight_error_1_percent']), abs(r['MHE']['weight_error_2_percent']) - abs(r['DP+USC']['weight_error_2_percent'])):+.2e} pp"
            + f", MHE RTF {r['MHE']['real_time_factor']:.2f}", flush=True)
        if case == args.figure_case:
            figure = (case, record, ests)

    fields = list(dict.fromkeys(k for row in rows for k in row))
    with open(out / "compare_methods.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    md = markdown_table(rows)
    (out / "compare_methods.md").write_text(md)
    print("\n" + md)
    if figure is not None:
        print(f"wrote {plot_loads(out, *figure)}")
    print(f"wrote {out / 'compare_methods.csv'}, {out / 'compare_methods.md'}")
    return 0


def fmt(v, spec="+.2f"):
    return "-" if v == "" or v is None else format(v, spec)


def markdown_table(rows) -> str:
    head = ("| case (v-road-noise%) | method | weight err. axle 1 / 2 / gross [%] | load err. axle 1 / 2 [%] "
            "| time [s] | MHE: emitted-mean weight err. [%], RTF |")
    lines = [head, "|---|---|---|---|---|---|"]
    for r in rows:
        extra = ""
        if r["method"] == "MHE":
            extra = (f"{fmt(r['emitted_weight_error_1_percent'])} / {fmt(r['emitted_weight_error_2_percent'])}, "
                     f"{fmt(r['real_time_factor'], '.2f')}")
        lines.append(f"| {r['case']} | {r['method']} | {fmt(r['weight_error_1_percent'])} / "
                     f"{fmt(r['weight_error_2_percent'])} / {fmt(r['gross_error_percent'])} | "
                     f"{fmt(r['load_error_1_percent'], '.2f')} / {fmt(r['load_error_2_percent'], '.2f')} | "
                     f"{r['time_s']:.2f} | {extra} |")
    # the acceptance summary: MHE against DP+USC, every case
    by_case = {}
    for r in rows:
        by_case.setdefault(r["case"], {})[r["method"]] = r
    worst = max(max(abs(c["MHE"][f"weight_error_{i}_percent"]) - abs(c["DP+USC"][f"weight_error_{i}_percent"])
                    for i in (1, 2)) for c in by_case.values())
    worst_em = max(max(abs(c["MHE"][f"emitted_weight_error_{i}_percent"])
                       - abs(c["DP+USC"][f"weight_error_{i}_percent"]) for i in (1, 2))
                   for c in by_case.values())
    lines.append("")
    lines.append(f"Largest |MHE weight error| - |DP+USC weight error| over the grid: {worst:+.2e} "
                 f"percentage points (emitted-load averages: {worst_em:+.2f}).")
    return "\n".join(lines) + "\n"


def plot_loads(out: Path, case, record, ests) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = record.t
    n = record.axle_forces.shape[1]
    fig, axes = plt.subplots(n, 1, sharex=True, figsize=(8, 2.6 * n), squeeze=False)
    on = np.isfinite(ests["DP+USC"][0].loads)
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(t[on[:, i]], record.axle_forces[on[:, i], i] / 1e3, "k", lw=1.6, label="true")
        for name, style in (("DP", ":"), ("DP+USC", "-"), ("MHE", "--")):
            ax.plot(t, ests[name][0].loads[:, i] / 1e3, style, lw=1.0, label=name)
        ax.axhline(ests["Method I"][0].axle_weights[i] / 1e3, color="0.5", lw=0.8, label="Method I")
        ax.set_ylabel(f"P_{i + 1} [kN]")
    axes[0, 0].legend(loc="upper right", ncol=5, fontsize=8)
    axes[0, 0].set_title(f"identified against true axle loads, {case}")
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    path = out / f"loads_{case}.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


if __name__ == "__main__":
    raise SystemExit(main())
