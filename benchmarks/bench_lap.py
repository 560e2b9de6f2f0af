"""A lap as the user runs it, beside TorchRL's PendulumEnv through the same Collector, in one run.

    python benchmarks/bench_lap.py                      # Stanley, Kyalami, full lap, MCAP on
    python benchmarks/bench_lap.py --env-compile        # the same with env.compile=true
    python benchmarks/bench_lap.py --glc-steps 600      # also the online GLC (one frame per batch)

Prints, per run: steps/s of the whole loop, and where a step's time goes: the policy, the online
learners' updates, the recorder (trace, MCAP), and the env step with what drives it: the Collector,
or for online learners launch/run.py's OneFrameDriver ("outside the controller" = env + driver +
recorder; the per-step figures leave out the env's compile, printed beside them). Then the Collector alone: the same env driven by a
policy that only writes a constant command, through the Collector at the run's frames per batch,
at one frame per batch (online learners), and by a plain ``env.step`` / ``step_mdp`` loop; and
PendulumEnv with a random policy through the Collector at the run's frames per batch, before the
first of ``--laps`` Stanley laps and after each (each lap's ratio is against the mean of the two
beside it, and the median over the laps is the figure: the speed of a shared machine drifts
between minutes). Tracks from GLC_TRACKS_DIR; one torch thread.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402


def _compose(overrides: list[str]):
    from hydra import compose, initialize_config_dir

    import glc_torchrl.config  # noqa: F401  (registers the structured configs)

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        return compose("config", overrides=overrides)


def run_lap(overrides: list[str]) -> dict:
    from launch.run import run

    cfg = _compose(["run.progress=false", *overrides])
    with tempfile.TemporaryDirectory() as d:
        res = run(cfg, Path(d) / "out")
    t = res["timing"]
    n = max(1, res["steps"])
    return {"steps": res["steps"], "wall_s": t["wall_s"], "steps_per_s": res["steps"] / t["wall_s"],
            "env_compile_s": t["env_compile_s"],
            "steady_steps_per_s": res["steps"] / (t["wall_s"] - t["env_compile_s"]),
            "policy_ms": 1e3 * t["policy_s"] / n, "update_ms": 1e3 * t["learner_update_s"] / n,
            "recorder_ms": 1e3 * t["recorder_s"] / n, "env_driver_ms": t["env_and_driver_ms_per_step"],
            "outside_ms": t["outside_controller_ms_per_step"], "reason": res["terminated_reason"],
            "p50": {k: v for k, v in t.items() if k.endswith("_ms_p50")},
            "compile_s": {k: v.get("compile_s") for k, v in ((res.get("glc") or {}).get("compiled") or {}).items()}}


def _steps_per_s(env, policy, frames_per_batch: int, steps: int) -> float:
    from torchrl.collectors import Collector

    from launch.run import collector_options

    batches = max(2, steps // frames_per_batch)
    # the options of launch/run.py's make_collector, for TrackEnv and PendulumEnv alike
    col = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=frames_per_batch * batches,
                    **collector_options(env, policy))
    it = iter(col)
    next(it)  # the first batch pays the set-up
    t0 = time.perf_counter()
    n = sum(b.numel() for b in it)
    el = time.perf_counter() - t0
    col.shutdown()
    return n / el


def collector_costs(env_compile: bool, frames_per_batch: int, steps: int) -> dict:
    """TrackEnv (Kyalami, dynamic, B = 1) under a policy that costs next to nothing."""
    from tensordict.nn import TensorDictModule
    from torchrl.envs.utils import step_mdp

    from envs.builders import make_perturbed_params
    from envs.plants import make_plant
    from envs.track_env import TrackEnv
    from glc_torchrl.reference import build_reference
    from glc_torchrl.tracks import load_track
    from glc_torchrl.vehicles import get_vehicle

    track = load_track("kyalami")

    def make():
        return TrackEnv(track, build_reference(track), make_plant("dynamic"),
                        make_perturbed_params(get_vehicle("tesla_model3"), "none", 1),
                        compile_observation=env_compile)

    def constant(speed):  # a straight-ahead command with a little throttle
        z = torch.zeros_like(speed)
        return z, z + 0.3, z

    policy = TensorDictModule(constant, in_keys=["speed_m_s"], out_keys=["steer_cmd_rad", "throttle", "brake"])
    out = {f"collector_fpb{frames_per_batch}": _steps_per_s(make(), policy, frames_per_batch, steps),
           "collector_fpb1": _steps_per_s(make(), policy, 1, steps)}
    env = make()
    td = policy(env.reset())
    for _ in range(3):
        td = policy(step_mdp(env.step(td)))
    t0 = time.perf_counter()
    for _ in range(steps):
        td = policy(step_mdp(env.step(td)))
    out["plain_loop"] = steps / (time.perf_counter() - t0)
    return out


def pendulum(frames_per_batch: int, steps: int) -> float:
    from torchrl.envs import PendulumEnv
    from torchrl.envs.utils import RandomPolicy

    env = PendulumEnv()
    return _steps_per_s(env, RandomPolicy(env.action_spec), frames_per_batch, steps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--track", default="kyalami")
    ap.add_argument("--env-compile", action="store_true", help="env.compile=true for the laps and the Collector runs")
    ap.add_argument("--glc-steps", type=int, default=0, help="also run controller=glc for this many steps (0: no)")
    ap.add_argument("--steps", type=int, default=1500, help="steps of the Collector-only and Pendulum runs")
    ap.add_argument("--laps", type=int, default=3, help="Stanley laps, each between two PendulumEnv runs")
    args = ap.parse_args()
    torch.set_num_threads(1)
    env_o = [f"env.compile={str(args.env_compile).lower()}"]
    fpb = int(_compose([]).run.steps_per_batch)
    print(f"torch {torch.__version__}, 1 thread, track {args.track}, env.compile={args.env_compile}, "
          f"run.steps_per_batch={fpb}")
    # PendulumEnv before the first Stanley lap and after each: this machine's speed drifts between
    # minutes, so each lap's ratio is taken against the mean of the two runs beside it
    pends = [pendulum(fpb, args.steps)]
    laps, ratios = {}, []
    for i in range(args.laps):
        lap = run_lap(["controller=stanley", f"track={args.track}", *env_o])
        pends.append(pendulum(fpb, args.steps))
        laps[f"stanley (full lap {i + 1}, MCAP on)"] = lap
        ratios.append((lap["steps_per_s"], lap["steady_steps_per_s"], 0.5 * (pends[-2] + pends[-1])))
    if args.glc_steps:
        laps[f"glc ({args.glc_steps} steps, MCAP on)"] = run_lap(
            ["controller=glc", f"track={args.track}", f"run.max_steps={args.glc_steps}", *env_o])
    print("| run | steps | steps/s | env compile s | steps/s, env compile left out | policy ms | learner update ms | "
          "recorder ms | env + driver ms | outside the controller ms |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, r in laps.items():
        print(f"| {name} | {r['steps']} ({r['reason']}) | {r['steps_per_s']:.0f} | {r['env_compile_s']:.1f} | "
              f"{r['steady_steps_per_s']:.0f} | {r['policy_ms']:.3f} | {r['update_ms']:.3f} | {r['recorder_ms']:.3f} | "
              f"{r['env_driver_ms']:.3f} | {r['outside_ms']:.3f} |")
    for name, r in laps.items():
        if r["compile_s"]:
            print(f"{name}: p50 {', '.join(f'{k} {v:.3f}' for k, v in r['p50'].items())}; compile s "
                  f"{', '.join(f'{k} {v:.1f}' for k, v in r['compile_s'].items() if v is not None)} (in the first update)")
    costs = collector_costs(args.env_compile, fpb, args.steps)
    print()
    print("| loop (constant policy, B = 1) | steps/s | ms/step |")
    print("|---|---|---|")
    for name, v in costs.items():
        print(f"| TrackEnv, {name} | {v:.0f} | {1e3 / v:.3f} |")
    for i, v in enumerate(pends):
        when = "before the first Stanley lap" if i == 0 else f"after Stanley lap {i}"
        print(f"| PendulumEnv + RandomPolicy, collector_fpb{fpb}, {when} | {v:.0f} | {1e3 / v:.3f} |")
    print("\nStanley lap / PendulumEnv steps/s (the mean of the runs before and after that lap; "
          "the env's compile, once per process, left out in the second figure):")
    for i, (stan, steady, pend) in enumerate(ratios):
        print(f"  lap {i + 1}: {stan:.0f} / {pend:.0f} = {stan / pend:.2f}; without the env's compile "
              f"{steady:.0f} / {pend:.0f} = {steady / pend:.2f}")
    med = statistics.median(steady / pend for _, steady, pend in ratios)
    print(f"  median over the {len(ratios)} laps, the env's compile left out: {med:.2f} (goal >= 0.5)")

if __name__ == "__main__":
    main()
