"""EvoGym's own engine on `preco bench sim`'s workload (benchmark only).

The reference `bench25` robot at (1, 1) in EvoGym's Walker-v0 scene, driven by
the reference sine schedule (offset 1.1, amplitude 0.5, period 20, phase 1
per actuator, clipped to [0.6, 1.6]), 30 substeps per env step in EvoGym's
C++ simulator, reset after 500 steps or an unstable step. This is the
workload of `preco_sim::bench::run_sine`, so `preco bench sim --evogym PY`
can report its speed as a ratio measured in the same run. Prints one JSON
line with `--json`. Nothing in the product imports this file.
"""

import argparse
import importlib.metadata
import json
import math
import os
import time

import numpy as np
import evogym
from evogym import EvoSim, EvoWorld

BENCH25 = np.array(
    [
        [1, 3, 2, 3, 1],
        [2, 4, 2, 4, 2],
        [3, 2, 1, 2, 3],
        [2, 4, 2, 4, 2],
        [1, 3, 2, 3, 1],
    ]
)


def sine_action(t: int, n: int) -> np.ndarray:
    x = 2.0 * math.pi * t / 20.0 + np.arange(n, dtype=np.float64)
    return np.clip(1.1 + 0.5 * np.sin(x), 0.6, 1.6)


def build() -> EvoSim:
    scene = os.path.join(os.path.dirname(evogym.__file__), "envs", "sim_files", "Walker-v0.json")
    world = EvoWorld.from_json(scene)
    world.add_from_array("robot", BENCH25, 1, 1)
    sim = EvoSim(world)
    sim.reset()
    return sim


def run_sine(sim: EvoSim, steps: int, episode: int) -> int:
    n = sim.get_dim_action_space("robot")
    unstable = 0
    for _ in range(steps):
        sim.set_action("robot", sine_action(sim.get_time(), n))
        if sim.step():
            unstable += 1
            sim.reset()
        elif sim.get_time() >= episode:
            sim.reset()
    return unstable


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000, help="env steps per timed run")
    p.add_argument("--repeats", type=int, default=3, help="timed runs; the best is reported")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    a = p.parse_args()
    sim = build()
    run_sine(sim, 100, 500)  # warm-up
    best = 0.0
    unstable = 0
    for _ in range(max(a.repeats, 1)):
        sim = build()
        t = time.perf_counter()
        unstable += run_sine(sim, a.steps, 500)
        best = max(best, a.steps / (time.perf_counter() - t))
    out = {
        "engine": "EvoGym " + importlib.metadata.version("evogym"),
        "steps_per_sec": best,
        "steps": a.steps,
        "repeats": a.repeats,
        "unstable_steps": unstable,
    }
    print(json.dumps(out) if a.json else f"EvoGym: {best:.0f} env steps/s (best of {a.repeats} x {a.steps})")


if __name__ == "__main__":
    main()
