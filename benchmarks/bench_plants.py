"""Throughput of the plants: env-steps/s and ms per step (dt = 0.1 s) at several batch sizes.

    python benchmarks/bench_plants.py                 # eager: dynamic, kinematic at B=1,64,4096; commonroad_mb at B=1
    python benchmarks/bench_plants.py --compile       # also the torch.compile'd step
    python benchmarks/bench_plants.py --threads 1 --batches 1 16 4096

Each figure is the median over ``--repeats`` timed blocks of ``--steps`` steps, after warm-up, under
``torch.inference_mode``. B <= MATH_PATH_MAX_B runs the python-float path in eager mode.
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.plants import make_plant  # noqa: E402
from glc_torchrl.vehicles import make_params  # noqa: E402


def bench(name: str, batch: int, compile_: bool, steps: int, repeats: int, warmup: int, vehicle: str) -> dict:
    plant = make_plant(name, compile=compile_) if name != "commonroad_mb" else make_plant(name)
    params = make_params(vehicle, batch)
    pose = torch.zeros(batch, 3, dtype=torch.float64)
    state0 = plant.initial_state(pose, torch.full((batch,), 10.0, dtype=torch.float64), params)
    k = torch.arange(batch, dtype=torch.float64)
    action = torch.stack([0.2 * torch.sin(k), torch.full_like(k, 0.3), torch.zeros_like(k)], -1)
    t0 = time.perf_counter()
    state = state0
    for _ in range(warmup):  # includes compilation when compile_
        state = plant.step(state, action, params, 0.1)
    warm_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        state = state0
        t = time.perf_counter()
        for _ in range(steps):
            state = plant.step(state, action, params, 0.1)
        times.append((time.perf_counter() - t) / steps)
    assert bool(plant.is_finite(state).all()), f"{name} B={batch}: non-finite state"
    ms = statistics.median(times) * 1e3
    return dict(plant=name, B=batch, mode="compiled" if compile_ else "eager", ms_per_step=ms,
                env_steps_per_s=batch / (ms / 1e3), warmup_s=warm_s)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 4096])
    ap.add_argument("--plants", nargs="+", default=["dynamic", "kinematic", "commonroad_mb"])
    ap.add_argument("--compile", action="store_true", help="also time the torch.compile'd step")
    ap.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: torch's default)")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--mb-steps", type=int, default=10, help="steps per repeat for commonroad_mb (slow)")
    ap.add_argument("--vehicle", default="tesla_model3")
    args = ap.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, float64, dt 0.1 s")
    rows = []
    with torch.inference_mode():
        for name in args.plants:
            if name == "commonroad_mb":
                rows.append(bench(name, 1, False, args.mb_steps, max(3, args.repeats // 2), 2, args.vehicle))
                continue
            modes = [False, True] if args.compile else [False]
            for compile_ in modes:
                for b in args.batches:
                    rows.append(bench(name, b, compile_, args.steps, args.repeats, args.warmup, args.vehicle))
                    r = rows[-1]
                    print(f"  {r['plant']:<14} {r['mode']:<9} B={r['B']:<6} {r['ms_per_step']:9.3f} ms/step", flush=True)
    print()
    print(f"{'plant':<14} {'mode':<9} {'B':>6} {'ms/step':>10} {'env-steps/s':>13} {'warm-up s':>10}")
    for r in rows:
        print(f"{r['plant']:<14} {r['mode']:<9} {r['B']:>6} {r['ms_per_step']:>10.3f} "
              f"{r['env_steps_per_s']:>13,.0f} {r['warmup_s']:>10.2f}")
    if any(math.isnan(r["ms_per_step"]) for r in rows):
        sys.exit(1)


if __name__ == "__main__":
    main()
