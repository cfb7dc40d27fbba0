"""The traffic log's vehicles against the truth: the matched vehicles whose gross weight is more
than ``--limit`` % off or whose axle count is wrong, with their warnings, axle weights and truths,
and the counts the trust check is judged by (wrong axle counts, unflagged vehicles > 5 % off,
flagged vehicles within 2 %).

Run:  PYTHONPATH=$PWD python scripts/weigh_log_errors.py OUT/vehicles.csv TRUTH/vehicles.csv
"""
from __future__ import annotations

import argparse

import numpy as np

from bwim.traffic import read_vehicles
from bwim.weighing import read_log
from bwim.weigh_report import match


def summary(log_csv, truth_csv, limit=5.0, within=2.0, show=True, code=None):
    rows, truth = read_log(log_csv), read_vehicles(truth_csv)
    pairs, extra, missed = match(rows, truth)
    wrong, off, off_unflagged, flagged_ok, flagged_code = 0, 0, 0, 0, 0
    for r, v in pairs:
        e = 100 * (r.gross_weight_N / v.gross_weight - 1)
        bad_count = r.axles != v.axles
        wrong += bad_count
        flagged = bool(r.warnings)
        off += abs(e) > limit
        off_unflagged += abs(e) > limit and not flagged
        flagged_ok += flagged and abs(e) <= within
        if code is not None:
            flagged_code += code in r.warnings
        if show and (abs(e) > limit or bad_count):
            print(f"vehicle {r.vehicle:3d} t={r.entry_time_s:8.2f} s: gross {e:+6.2f} %, axles {r.axles}/{v.axles}, "
                  f"weights [{', '.join(f'{w / 1e3:.1f}' for w in r.axle_weights_N)}] kN vs "
                  f"[{', '.join(f'{w / 1e3:.1f}' for w in v.axle_weights)}], spacings "
                  f"[{', '.join(f'{s:.2f}' for s in r.spacings_m)}] vs [{', '.join(f'{s:.2f}' for s in v.spacings)}]"
                  f", speed {r.speed_m_s:.2f}/{v.speed:.2f}; warnings {'|'.join(r.warnings) or '-'}")
    g = np.array([100 * (r.gross_weight_N / v.gross_weight - 1) for r, v in pairs])
    g = g[np.isfinite(g)]
    out = {"found": len(rows), "true": len(truth), "matched": len(pairs), "spurious": len(extra),
           "missed": len(missed), "wrong_axle_count": wrong, f"gross_off_{limit:g}pct": off,
           f"unflagged_off_{limit:g}pct": off_unflagged, f"flagged_within_{within:g}pct": flagged_ok,
           "flagged": sum(bool(r.warnings) for r in rows), "gross_std_pct": float(np.std(g, ddof=1)),
           "gross_max_pct": float(np.max(np.abs(g)))}
    if code is not None:
        out[code] = flagged_code
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("log")
    ap.add_argument("truth")
    ap.add_argument("--limit", type=float, default=5.0)
    ap.add_argument("--code", default="axle_count_uncertain")
    args = ap.parse_args()
    print(summary(args.log, args.truth, args.limit, code=args.code))


if __name__ == "__main__":
    main()
