"""Latency of the GLC's online step (inference + GVM update + GLC update) and the throughput of B
independent learners in one process.

    python benchmarks/bench_glc.py                      # variant improved, B = 64
    python benchmarks/bench_glc.py --variant paper --steps 300 --batch 64 --threads 1

Inputs are real transitions: a TrackEnv rollout (dynamic plant, tesla_model3) on a procedural
circuit driven by a dithered Stanley + PID; the learners are built as ``controller=glc`` builds
them (online learning rates 1e-3 GVM, 1e-5 GLC). Per-step latency at batch 1 on one thread,
median and p90 over ``--steps`` steps after a warm-up, of ``OnlineGLCLearner`` + ``make_glc_policy``
(what a B = 1 run does):

- eager (``compile=False``; where no C++ compiler is found this is what runs);
- compiled (``compile=True``, ``controller=glc``'s default where a C++ compiler is found); the first
  step compiles and saves the compiled functions (``$GLC_CACHE_DIR/compiled``, or ``GLC_COMPILE_CACHE``),
  a second process loads them; that first step's time is printed below the table.

"inference" is the policy call, "update" the learner's ``update`` (both networks' gradients and
Adam steps, one compiled graph; reading the batch included; the batch is one frame of the rows,
``[B]``, as launch/run.py's ``OneFrameDriver`` gives it to the learners), "online step" the wall time of
inference + update. The yardstick: one plain eager training step (forward, backward, Adam) of a 48-64-64-4 MLP
at batch 1, timed in the same run. Throughput: one online step of B learners on B env rows in one
process (``OnlineGLCLearner(num_learners=B)``, compiled where ``--compiled-throughput``) against B
sequential single learners (each its policy call and its update), learner-steps/s and their ratio.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from envs.builders import make_perturbed_params  # noqa: E402
from envs.perturbations.steer_offset import SteerOffset  # noqa: E402
from envs.plants import make_plant  # noqa: E402
from envs.track_env import TrackEnv  # noqa: E402
from glc_torchrl.controllers import compose, make_pid  # noqa: E402
from glc_torchrl.controllers.glc import (  # noqa: E402
    GLC_IN_KEYS,
    GLC_VARIANTS,
    GraphLateralController,
    OnlineGLCLearner,
    make_glc_policy,
)
from glc_torchrl.controllers.online import DitheredStanley  # noqa: E402
from glc_torchrl.models.gvm import GraphVehicleModel  # noqa: E402
from glc_torchrl.reference import build_reference  # noqa: E402
from glc_torchrl.tracks import generate_procedural_track  # noqa: E402
from glc_torchrl.vehicles import get_vehicle  # noqa: E402

PAPER_INFERENCE_MS, PAPER_TRAINING_MS = 15.0, 29.0  # the paper's compute times (RTX 3070)


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = ", load average %.2f %.2f %.2f" % os.getloadavg() if hasattr(os, "getloadavg") else ""
    return (f"{cpu}, {os.cpu_count()} logical CPUs{load}; torch {torch.__version__}, "
            f"{torch.get_num_threads()} torch thread(s), MKL {torch.backends.mkl.is_available()}")


def make_learner(variant: str, seed: int = 0, E: int = 1, compile: bool = False) -> OnlineGLCLearner:
    v = GLC_VARIANTS[variant]
    torch.manual_seed(seed)
    return OnlineGLCLearner(GraphVehicleModel(bias=bool(v["gvm_bias"]), frame=v["gvm_frame"]),
                            GraphLateralController(), 0.1, num_learners=E, lr_gvm=1e-3, lr_glc=1e-5,
                            glc_error=v["error"], desired=v["desired"], lookahead_steps=float(v["lookahead_steps"]),
                            rate_weight=float(v["rate_weight"]), horizon_steps=int(v["horizon_steps"]),
                            compile=compile)


def rollout(track, B: int, steps: int):
    """[B, steps] transitions; B > 1 rows get steering offsets in [-0.04, 0.04] rad."""
    offsets = torch.linspace(-0.04, 0.04, B).tolist() if B > 1 else [0.0]
    params = make_perturbed_params(get_vehicle("tesla_model3"),
                                   [[SteerOffset(offset_deg=math.degrees(o))] if B > 1 else [] for o in offsets], B)
    env = TrackEnv(track, build_reference(track), make_plant("dynamic"), params, seed=0, start_s_m=0.0)
    return env.rollout(steps, compose(DitheredStanley(), make_pid()), break_when_any_done=False)


def _obs(ro, k: int):
    return ro[:, k].select(*GLC_IN_KEYS)


def step_times(learner: OnlineGLCLearner, ro, warmup: int, steps: int) -> dict[str, np.ndarray]:
    """Per-step times (ms) of the policy call and the update on ``ro``'s rows (E = rows)."""
    pol = make_glc_policy(learner)
    T = ro.shape[1]
    out = {k: [] for k in ("inference", "update", "total")}
    for i in range(warmup + steps):
        k = i % T
        obs, tr = _obs(ro, k).clone(), ro[:, k]
        t0 = time.perf_counter()
        pol(obs)
        t1 = time.perf_counter()
        info = learner.update(tr)
        t2 = time.perf_counter()
        if i >= warmup:
            out["inference"].append(1e3 * (t1 - t0))
            out["update"].append(info["update_ms"])
            out["total"].append(1e3 * (t2 - t0))
    return {k: np.asarray(x) for k, x in out.items()}


def mlp_yardstick_ms(steps: int = 300) -> float:
    """Median ms of one eager training step (forward, backward, Adam) of a 48-64-64-4 MLP at batch 1."""
    torch.manual_seed(0)
    mlp = torch.nn.Sequential(torch.nn.Linear(48, 64), torch.nn.ReLU(), torch.nn.Linear(64, 64), torch.nn.ReLU(),
                              torch.nn.Linear(64, 4))
    opt = torch.optim.Adam(mlp.parameters(), lr=1e-3)
    x, y = torch.randn(1, 48), torch.randn(1, 4)
    times = []
    for i in range(30 + steps):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        torch.nn.functional.mse_loss(mlp(x), y).backward()
        opt.step()
        if i >= 30:
            times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def throughput(variant: str, ro, warmup: int, steps: int, seq_steps: int, compile: bool) -> tuple[float, float]:
    """(learner-steps/s of one learner of B, learner-steps/s of B sequential single learners)."""
    B = ro.shape[0]
    batched = step_times(make_learner(variant, E=B, compile=compile), ro, warmup, steps)["total"]
    singles = [make_learner(variant) for _ in range(B)]
    pols = [make_glc_policy(s) for s in singles]
    T = ro.shape[1]
    times = []
    for i in range(1 + seq_steps if seq_steps > 0 else 0):
        k = i % T
        obs, tr = _obs(ro, k).clone(), ro[:, k]
        t0 = time.perf_counter()
        for e in range(B):
            pols[e](obs[e:e + 1])
            singles[e].update(tr[e:e + 1])
        if i >= 1:
            times.append(time.perf_counter() - t0)
    return B / (1e-3 * float(np.median(batched))), (B / float(np.median(times)) if times else math.nan)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", default="improved", choices=list(GLC_VARIANTS))
    ap.add_argument("--steps", type=int, default=300, help="timed steps at batch 1 (after --warmup)")
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--batch", type=int, default=64, help="learners for the throughput comparison")
    ap.add_argument("--batch-steps", type=int, default=40)
    ap.add_argument("--seq-steps", type=int, default=5, help="timed steps of the B sequential learners")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--track-seed", type=int, default=3)
    ap.add_argument("--compiled-throughput", action="store_true",
                    help="also the B learners' step compiled (compiles graphs for E = --batch: minutes)")
    ap.add_argument("--modes", nargs="+", default=["eager", "compiled"], choices=["eager", "compiled"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    track = generate_procedural_track(args.track_seed)
    print(f"machine: {machine()}")
    print(f"variant {args.variant} ({GLC_VARIANTS[args.variant]}), procedural track seed {args.track_seed} "
          f"({track.length_m:.0f} m), dynamic plant, tesla_model3\n")
    ro1 = rollout(track, 1, 120)
    names = {"eager": "OnlineGLCLearner + make_glc_policy, eager (`compile=False`)",
             "compiled": "the same, compiled (`compile=True`; the default where a C++ compiler is found)"}
    print(f"Batch 1, one thread, {args.steps} steps after {args.warmup} warm-up (ms, median / p90):\n")
    print("| path | inference | update (GVM + GLC) | online step |")
    print("|---|---|---|---|")
    compile_s = None
    for mode in args.modes:
        learner = make_learner(args.variant, compile=mode == "compiled")
        r = step_times(learner, ro1, args.warmup, args.steps)
        if mode == "compiled":
            compile_s = {k: c.compile_s for k, c in learner.compiled.items()}
            failed = {k: c.failed for k, c in learner.compiled.items() if c.failed is not None}
            if failed:
                print(f"(compiling failed: {failed}; the row is the eager fallback)")
        cell = lambda x: f"{np.median(x):.3f} / {np.percentile(x, 90):.3f}"  # noqa: E731
        print(f"| {names[mode]} | {cell(r['inference'])} | {cell(r['update'])} | {cell(r['total'])} |")
    print(f"| yardstick: eager training step of a 48-64-64-4 MLP, batch 1 | | | {mlp_yardstick_ms():.3f} |")
    print(f"| paper (RTX 3070) | {PAPER_INFERENCE_MS:.0f} | {PAPER_TRAINING_MS:.0f} (training) | "
          f"{PAPER_INFERENCE_MS + PAPER_TRAINING_MS:.0f} |")
    if compile_s is not None:
        loaded = [k for k, c in learner.compiled.items() if c.loaded]
        print(f"\ncompiled: {sum(v or 0.0 for v in compile_s.values()):.1f} s compiling or loading in the first step ("
              + ", ".join(f"{k} {v or 0.0:.1f} s" for k, v in compile_s.items())
              + (f"; loaded from disk: {', '.join(loaded)}" if loaded else "; compiled here and saved, so a second "
                 "process loads them") + ")")
    if args.batch > 1:
        roB = rollout(track, args.batch, 60)
        print(f"\n{args.batch} independent learners, one online step each (inference + GVM + GLC update), "
              "one thread:\n")
        print("| path | learner-steps/s | ms per step of all learners |")
        print("|---|---|---|")
        b, s = throughput(args.variant, roB, 5, args.batch_steps, args.seq_steps, compile=False)
        print(f"| OnlineGLCLearner(num_learners={args.batch}), eager | {b:.0f} | {1e3 * args.batch / b:.2f} |")
        if args.compiled_throughput:
            c, _ = throughput(args.variant, roB, 5, args.batch_steps, 0, compile=True)
            print(f"| OnlineGLCLearner(num_learners={args.batch}), compiled | {c:.0f} | {1e3 * args.batch / c:.2f} |")
        print(f"| {args.batch} sequential OnlineGLCLearner, eager | {s:.0f} | {1e3 * args.batch / s:.2f} |")
        print(f"| ratio (eager) | {b / s:.1f}x | |")


if __name__ == "__main__":
    main()
