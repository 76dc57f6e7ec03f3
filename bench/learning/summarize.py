#!/usr/bin/env python3
"""Summarise preco training runs: evaluation return against environment steps
and wall-clock seconds, per run and the median over runs.

    python3 bench/learning/summarize.py RUN_DIR [RUN_DIR ...] [--thresholds 5,8,10]

Reads each RUN_DIR/metrics.csv (written by `preco train`); standard library only.
"""
import csv
import math
import statistics
import sys


def load(run):
    rows = []
    with open(f"{run}/metrics.csv", newline="") as f:
        for r in csv.DictReader(f):
            e = float(r["eval_score"])
            if not math.isnan(e):
                rows.append((int(r["step"]), float(r["timesteps"]), float(r["wall_seconds"]), e))
    # A resumed run may repeat iterations after its last checkpoint: keep the last.
    by_step = {}
    for row in rows:
        by_step[row[0]] = row
    return [by_step[k] for k in sorted(by_step)]


def first_reaching(rows, threshold):
    for _, steps, wall, e in rows:
        if e >= threshold:
            return steps, wall
    return None


def main(argv):
    thresholds = [5.0, 8.0, 10.0]
    runs = []
    for a in argv:
        if a.startswith("--thresholds"):
            thresholds = [float(x) for x in a.split("=", 1)[1].split(",")]
        else:
            runs.append(a)
    if not runs:
        print(__doc__)
        return 2
    curves = {r: load(r) for r in runs}
    for run, rows in curves.items():
        print(f"\n{run}: iteration, env steps, wall s, eval return")
        for it, steps, wall, e in rows:
            print(f"  {it:5d} {steps:10.0f} {wall:9.0f} {e:8.3f}")
    print("\nsummary")
    finals = []
    for run, rows in curves.items():
        if not rows:
            continue
        best = max(e for *_, e in rows)
        finals.append(rows[-1][3])
        hits = []
        for t in thresholds:
            hit = first_reaching(rows, t)
            hits.append(f"≥{t:g}: " + (f"{hit[0]/1e6:.2f}M steps / {hit[1]/60:.0f} min" if hit else "not reached"))
        print(f"  {run}: final {rows[-1][3]:.3f} at {rows[-1][1]/1e6:.2f}M steps, best {best:.3f}; " + "; ".join(hits))
    if finals:
        print(f"  median final eval return over {len(finals)} runs: {statistics.median(finals):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
