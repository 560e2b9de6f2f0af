"""LTV-MPC solve time per step over a full lap, for each available casadi QP solver.

    python benchmarks/bench_mpc.py                          # kyalami, kinematic plant, all solvers
    python benchmarks/bench_mpc.py --plant dynamic --solvers osqp qpoases --horizon 40

Prints one row per solver: the QP solver call alone (``solve``: what results.json reports as
``timing.mpc_solve_ms_p50/p99``), the whole MPC step of one row (``step``: reference sampling,
rollout and jacobian, condensation, QP), iterations (where the plugin reports them), failures, and
the lap's lateral RMSE. Not a timed test: on a shared machine read the medians.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from envs.builders import make_perturbed_params  # noqa: E402
from envs.plants import make_plant  # noqa: E402
from envs.track_env import TERMINATION_REASONS, TrackEnv  # noqa: E402
from glc_torchrl.controllers import compose, make_pid  # noqa: E402
from glc_torchrl.controllers.mpc import SOLVER_NAMES, available_solvers, check_solver, make_mpc  # noqa: E402
from glc_torchrl.reference import build_reference  # noqa: E402
from glc_torchrl.tracks import load_track  # noqa: E402
from glc_torchrl.vehicles import get_vehicle  # noqa: E402


def _ms(xs, q):
    return 1e3 * float(np.percentile(xs, q)) if len(xs) else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--track", default="kyalami")
    ap.add_argument("--plant", default="kinematic")
    ap.add_argument("--perturb", default="none")
    ap.add_argument("--solvers", nargs="+", default=None, help="default: every available one")
    ap.add_argument("--horizon", type=int, default=40)
    ap.add_argument("--max-steps", type=int, default=None, help="default: one lap (plus margin)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    avail = available_solvers()
    solvers = args.solvers or avail
    for name in solvers:  # an unknown or withdrawn name (e.g. qrqp) is an error, not a table row
        if name not in SOLVER_NAMES:
            try:
                check_solver(name)
            except ValueError as err:
                ap.error(str(err))
    track = load_track(args.track)
    ref = build_reference(track)
    print(f"track {args.track} ({track.length_m:.0f} m), plant {args.plant}, perturb {args.perturb}, "
          f"horizon {args.horizon}, torch threads {torch.get_num_threads()}, cpus {os.cpu_count()}")
    print(f"solvers known: {', '.join(SOLVER_NAMES)}; available in this casadi: {', '.join(avail)}")
    print("| solver | steps | end | RMSE m | solve p50 ms | solve p99 ms | step p50 ms | step p99 ms "
          "| iters p50 | iters max | failures | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in solvers:
        if name not in avail:
            print(f"| {name} | - | not available in this casadi build | | | | | | | | | |")
            continue
        params = make_perturbed_params(get_vehicle("tesla_model3"), args.perturb, 1)
        env = TrackEnv(track, ref, make_plant(args.plant), params, horizon=args.horizon, seed=0,
                       max_steps=args.max_steps or int(1.5 * ref.lap_waypoints) + 100)
        mpc = make_mpc(solver=name, horizon=args.horizon)
        policy = compose(mpc, make_pid())
        t0 = time.perf_counter()
        ro = env.rollout(env.max_steps, policy, break_when_any_done=True)
        wall = time.perf_counter() - t0
        ctrl = mpc.module
        st, s = ctrl.stats_, ctrl.stats()
        e = ro["next", "lateral_error_m"][0].numpy()
        end = TERMINATION_REASONS[int(ro["next", "terminated_reason"][0, -1])]
        fmt = lambda v: "n/a" if v is None else f"{v:g}"  # noqa: E731
        print(f"| {name} | {len(e)} | {end} | {np.sqrt(np.mean(e * e)):.4f} | {_ms(st.solve_times_s, 50):.3f} "
              f"| {_ms(st.solve_times_s, 99):.3f} | {_ms(st.step_times_s, 50):.3f} | {_ms(st.step_times_s, 99):.3f} "
              f"| {fmt(s['iterations_p50'])} | {fmt(s['iterations_max'])} | {s['solver_failures']} | {wall:.1f} |",
              flush=True)


if __name__ == "__main__":
    main()
