"""Full env step (plant + Frenet observation + reference look-up) with Stanley + PID, per batch size.

    python benchmarks/bench_env.py                    # kinematic and dynamic at B = 1, 64, 4096
    python benchmarks/bench_env.py --plants dynamic --batch 1 4096 --threads 1
    python benchmarks/bench_env.py --plants dynamic --batch 1 4096 --compile   # env.compile + plant.compile

Prints medians over repeats of: the whole ``env.step`` (TorchRL's step: ``_step`` and its wrapper;
the same input TensorDict each time, its "next" replaced), ``env.step`` followed by ``step_mdp``
(a rollout's step), the plant step alone, the policy alone (ms), and env-steps/s of ``env.step``.
With ``--compile`` a ``traceable`` plant's step and the observation run as one compiled graph
(``TrackEnv(compile_observation=True)``). As launch/run.py does, glibc keeps freed memory mapped
(``glc_torchrl.allocator``; ``--return-freed-memory`` leaves it). Runs on Kyalami from GLC_TRACKS_DIR.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from torchrl.envs.utils import step_mdp

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # this checkout's code, not the installed one (a worktree of an old commit)
    sys.path.insert(0, str(ROOT))

from envs.builders import make_perturbed_params  # noqa: E402
from envs.plants import make_plant  # noqa: E402
from envs.track_env import TrackEnv  # noqa: E402
from glc_torchrl.allocator import keep_freed_memory  # noqa: E402
from glc_torchrl.controllers import compose, make_pid, make_stanley  # noqa: E402
from glc_torchrl.reference import build_reference  # noqa: E402
from glc_torchrl.tracks import load_track  # noqa: E402
from glc_torchrl.vehicles import get_vehicle  # noqa: E402


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", nargs="+", default=["kinematic", "dynamic"])
    ap.add_argument("--batch", nargs="+", type=int, default=[1, 64, 4096])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--track", default="kyalami")
    ap.add_argument("--compile", action="store_true",
                    help="env.compile (a traceable plant's step with the observation as one compiled graph) "
                         "and plant.compile (the plant's own compiled step, used where the env does not fuse)")
    ap.add_argument("--return-freed-memory", action="store_true",
                    help="leave glibc's malloc thresholds as they are (launch/run.py's run.keep_freed_memory=false)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    kept = False if args.return_freed_memory else keep_freed_memory()
    track = load_track(args.track)
    ref = build_reference(track)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, track {args.track}, "
          f"compiled: {args.compile}, freed memory kept mapped (glibc): {kept}")
    print("| plant | B | env.step ms | env-steps/s | env.step + step_mdp ms | plant ms | policy ms | warm-up s |")
    print("|---|---|---|---|---|---|---|---|")
    for plant_name in args.plants:
        for B in args.batch:
            plant_kw = {"compile": True} if args.compile and plant_name != "commonroad_mb" else {}
            env = TrackEnv(track, ref, make_plant(plant_name, **plant_kw),
                           make_perturbed_params(get_vehicle("tesla_model3"), "none", B), compile_observation=args.compile)
            policy = compose(make_stanley(), make_pid())
            t0 = time.perf_counter()
            td = policy(env.reset())
            for _ in range(5):  # warm-up (compiling, where asked), and move off the start line
                td = policy(step_mdp(env.step(td)))
            warm_s = time.perf_counter() - t0
            repeats = 200 if B <= 64 else 30
            t_env = _median_ms(lambda: env.step(td), repeats)  # reads the root, writes td["next"] anew
            t_loop = _median_ms(lambda: step_mdp(env.step(td)), repeats)
            action = torch.stack([td["steer_cmd_rad"], td["throttle"], td["brake"]], -1)
            t_plant = _median_ms(lambda: env.plant.step(td["plant_state"], action, td["params"], env.dt_s), repeats)
            t_pol = _median_ms(lambda: policy(td.clone()), repeats)
            print(f"| {plant_name} | {B} | {t_env:.3f} | {B / t_env * 1e3:,.0f} | {t_loop:.3f} | {t_plant:.3f} | "
                  f"{t_pol:.3f} | {warm_s:.1f} |")


if __name__ == "__main__":
    main()
