"""Benchmark of ``bwim weigh`` on long traffic records: wall time, vehicles, peak memory, COST 323.

Generates (or reuses, under ``--cache``) records of ``--minutes`` (default 10 and 60) at 200 Hz with
five gauges (axle detectors at 1 m and L - 1 m, the three quarter points) by
``scripts/make_traffic_record.py`` (the population of problems/study_population.toml, a mean
headway of 10 s), weighs each with ``bwim weigh --processes N`` (default 2) against the
generator's truth, and prints per record: the wall time, the vehicles found and true, the peak
memory (the sum of the RSS of the ``bwim weigh`` process tree, sampled every 0.2 s from /proc, and
the largest single process's from ``resource.getrusage(RUSAGE_CHILDREN)``), the time by stage
(events / detection / geometry / method, summed over the events, from report.md; output = the
rest of the wall time), the machine's load average before and after, and the COST 323 classes
of the report.  Acceptance lines: one hour (>= 300 vehicles) in <= 10 min on 2 cores,
peak memory < 1 GB and the same at 10 and 60 minutes, gross weight class A(5).

Run:  python scripts/benchmark_weigh.py --minutes 10            # the 10-minute record only
      python scripts/benchmark_weigh.py --minutes 10 60
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import re
import resource
import shutil
import subprocess
import sys
import threading
import time

ROOT = Path(__file__).resolve().parent.parent
SPAN = 30.0


def tree_rss_mb(pid: int) -> float:
    """Sum of the resident set sizes [MB] of ``pid`` and its descendants (Linux /proc)."""
    children = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(d.name))
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        todo += children.get(p, [])
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            pass
    return total / 1024.0


def record(cache: Path, minutes: float, seed: int) -> Path:
    """The record's folder (generated once): measurements.csv, vehicles.csv, weigh.toml."""
    out = cache / f"traffic_{minutes:g}min_seed{seed}"
    if not (out / "vehicles.csv").is_file() or not (out / "measurements.csv").is_file():
        print(f"generating {out} ...", flush=True)
        subprocess.run([sys.executable, str(ROOT / "scripts" / "make_traffic_record.py"), "--minutes",
                        str(minutes), "--out", str(out), "--seed", str(seed)], check=True, cwd=ROOT)
    (out / "weigh.toml").write_text(
        "# the weighing problem of the benchmark records (make_traffic_record.py's bridge and gauges)\n"
        f"[bridge]\nspan = {SPAN}\nflexural_rigidity = 1.274916e11\nmass_per_length = 12000.0\n"
        "damping_ratio = 0.02\nelements = 30\n\n"
        f"[sensors]\npositions = [1.0, {SPAN / 4}, {SPAN / 2}, {3 * SPAN / 4}, {SPAN - 1.0}]\n"
        f"axle_detectors = [1.0, {SPAN - 1.0}]\n\n[measurement]\nsampling_rate = 200.0\n")
    return out


def weigh(folder: Path, processes: int, method: str) -> dict:
    out = folder / f"weigh_{method}"
    if out.exists():
        shutil.rmtree(out)                         # a fresh run, nothing reused
    cmd = [sys.executable, "-m", "bwim", "weigh", str(folder / "weigh.toml"), "--measurements",
           str(folder / "measurements.csv"), "--truth", str(folder / "vehicles.csv"), "--out", str(out),
           "--processes", str(processes), "--method", method]
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    log = open(folder / f"weigh_{method}.stderr", "w")          # the progress lines, kept
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=log, text=True,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    peak = [0.0]

    def sample():
        while proc.poll() is None:
            peak[0] = max(peak[0], tree_rss_mb(proc.pid))
            time.sleep(0.2)
    th = threading.Thread(target=sample, daemon=True)
    th.start()
    stdout, _ = proc.communicate()
    log.close()
    stderr = (folder / f"weigh_{method}.stderr").read_text()
    wall = time.perf_counter() - t0
    th.join()
    load1 = os.getloadavg()
    if proc.returncode != 0:
        raise SystemExit(f"bwim weigh failed ({proc.returncode}): {stderr[-2000:]}")
    report = (out / "report.md").read_text()
    stages = dict((k, float(v)) for k, v in re.findall(r"(\w+) ([\d.]+)", report.split("Time by stage")[1]
                                                        .split("\n")[0].split(":", 1)[1]))
    classes = re.search(r"COST 323 classes against the truth: (.*)", stdout)
    found = int(re.search(r"weigh: (\d+) vehicles", stdout).group(1))
    true = sum(1 for _ in open(folder / "vehicles.csv")) - 1
    matched = re.search(r"(\d+) matched by entry time", report)
    return {"wall": wall, "found": found, "true": true, "matched": int(matched.group(1)) if matched else 0,
            "peak_tree_mb": peak[0], "load": (load0[0], load1[0]), "stages": stages,
            "classes": classes.group(1) if classes else "none",
            "largest_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[10.0, 60.0])
    ap.add_argument("--cache", default=os.environ.get("BWIM_BENCH_CACHE", str(Path.home() / ".cache" / "bwim" / "benchmark_weigh")))
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--method", default="static")
    ap.add_argument("--seed", type=int, default=2024)
    args = ap.parse_args(argv)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    print(f"bwim weigh benchmark: {os.cpu_count()} CPUs, {args.processes} processes, method {args.method}, "
          f"load average {os.getloadavg()[0]:.2f}")
    results = {}
    for minutes in args.minutes:
        folder = record(cache, minutes, args.seed)
        r = weigh(folder, args.processes, args.method)
        results[minutes] = r
        s = r["stages"]
        work = sum(s.values())
        output = max(r["wall"] - (s.get("events", 0.0) + (work - s.get("events", 0.0)) / max(args.processes, 1)), 0.0)
        print(f"{minutes:g} min: {r['found']} vehicles found of {r['true']} ({r['matched']} matched), wall "
              f"{r['wall']:.1f} s ({r['wall'] / max(r['found'], 1):.2f} s a vehicle), peak memory "
              f"{r['peak_tree_mb']:.0f} MB (process tree), largest process {r['largest_mb']:.0f} MB; load "
              f"{r['load'][0]:.2f} -> {r['load'][1]:.2f}")
        print(f"   time by stage (CPU-seconds summed over events; per vehicle): " + ", ".join(
            f"{k} {v:.1f} s ({v / max(r['found'], 1):.3f})" for k, v in s.items())
            + f"; output and start-up ~{output:.1f} s of wall")
        print(f"   COST 323 against the truth: {r['classes']}")
    if len(results) >= 2:
        a, b = results[min(results)], results[max(results)]
        print(f"peak memory {min(results):g} min {a['peak_tree_mb']:.0f} MB, {max(results):g} min "
              f"{b['peak_tree_mb']:.0f} MB (ratio {b['peak_tree_mb'] / max(a['peak_tree_mb'], 1e-9):.2f}); wall "
              f"ratio {b['wall'] / a['wall']:.2f} for {max(results) / min(results):g}x the record")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
