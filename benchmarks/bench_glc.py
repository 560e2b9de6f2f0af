"""Latency of the GLC's online step (inference + GVM update + GLC update) and the throughput of B
independent learners in one process.

    python benchmarks/bench_glc.py                      # variant improved, B = 64
    python benchmarks/bench_glc.py --variant paper --steps 300 --batch 64 --threads 1

Inputs are real transitions: a TrackEnv rollout (dynamic plant, tesla_model3) on a procedural
circuit driven by a dithered Stanley + PID; the learners are built as ``controller=glc`` builds
them (online learning rates 1e-3 GVM, 1e-5 GLC). Per-step latency at batch 1 on one thread,
median and p90 over ``--steps`` steps after a warm-up, for:

- ``OnlineGLCLearner`` + ``make_glc_policy``: what a B = 1 run does (``OnlineLearningPolicy``); the
  update runs on the fused engine (``OnlineGLCLearner.fast``), the policy call on the same engine
  and the update reuses its forward;
- the same compiled (opt-in, ``controllers.batched.compile_online_step``: inductor, C++; the same
  maths to float rounding); the first step compiles, its time is printed below the table;
- the same with ``fast = False``: the GVMLoss / GLCLoss (LossModule) path;
- ``BatchedOnlineLearningPolicy`` with E = 1 (the B > 1 path at B = 1; its update reuses the
  policy call's GLC forward).

"inference" is the policy call, "GVM update" / "GLC update" the learner's own split of
``update`` (reading the batch counts to the GVM part), "online step" the wall time of inference +
update. Throughput: one online step of B learners on B env rows in one process
(``BatchedOnlineLearningPolicy``; ``--compiled-throughput``: also compiled) against B sequential
single learners (each its policy call and its update), learner-steps/s and their ratio.
"""

from __future__ import annotations

import argparse
import copy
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
from envs.plants import make_plant  # noqa: E402
from envs.track_env import TrackEnv  # noqa: E402
from glc_torchrl.controllers import compose, make_pid  # noqa: E402
from glc_torchrl.controllers.batched import BatchedOnlineLearningPolicy, compile_online_step  # noqa: E402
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


def make_learner(variant: str, seed: int = 0) -> OnlineGLCLearner:
    v = GLC_VARIANTS[variant]
    torch.manual_seed(seed)
    gkw = {"bias": bool(v["gvm_bias"])}
    if "gvm_frame" in v:
        gkw["frame"] = v["gvm_frame"]
    kw = dict(glc_error=v["error"], desired=v["desired"], lookahead_steps=float(v["lookahead_steps"]),
              rate_weight=float(v["rate_weight"]))
    if "horizon_steps" in v:
        kw["horizon_steps"] = int(v["horizon_steps"])
    return OnlineGLCLearner(GraphVehicleModel(**gkw), GraphLateralController(), 0.1, lr_gvm=1e-3, lr_glc=1e-5, **kw)


def rollout(track, B: int, steps: int):
    """[B, steps] transitions; B > 1 rows get steering offsets in [-0.04, 0.04] rad."""
    params = make_perturbed_params(get_vehicle("tesla_model3"), "none", B)
    if B > 1:
        params.set_("steer_offset_rad", torch.linspace(-0.04, 0.04, B, dtype=torch.float64))
    env = TrackEnv(track, build_reference(track), make_plant("dynamic"), params, seed=0, start_s_m=0.0)
    return env.rollout(steps, compose(DitheredStanley(), make_pid()), break_when_any_done=False)


def _obs(ro, k: int):
    keys = [k_ if isinstance(k_, str) else k_ for k_ in GLC_IN_KEYS]
    return ro[:, k].select(*keys)


def latency(learner: OnlineGLCLearner, ro, warmup: int, steps: int, mode: str) -> dict[str, np.ndarray]:
    """Per-step times (ms) of ``mode``; for "compiled" also ``"compile"``: what compiling took."""
    learner = copy.deepcopy(learner)
    v = learner.glc_loss
    if mode == "batched":
        pol = BatchedOnlineLearningPolicy.from_learner(learner, 1)
    else:
        learner.fast = mode in ("fast", "compiled")
        if mode == "compiled":
            compile_online_step(learner)
        pol = make_glc_policy(learner.glc, 0.1, desired=v.desired, lookahead_steps=v.lookahead_steps)
    T = ro.shape[1]
    out = {k: [] for k in ("inference", "gvm", "glc", "total")}
    for i in range(warmup + steps):
        k = i % T
        obs, tr = _obs(ro, k).clone(), ro[:, k:k + 1]
        t0 = time.perf_counter()
        pol(obs)
        t1 = time.perf_counter()
        if mode == "batched":
            pol.online_update(tr)
            info = pol.updates[-1]
        else:
            info = learner.update(tr)
        t2 = time.perf_counter()
        if i >= warmup:
            out["inference"].append(1e3 * (t1 - t0))
            out["gvm"].append(info["gvm_update_ms"])
            out["glc"].append(info["glc_update_ms"])
            out["total"].append(1e3 * (t2 - t0))
    res = {k: np.asarray(x) for k, x in out.items()}
    if mode == "compiled":
        res["compile"] = learner._fast_state.compiled
    return res


def batched_throughput(learner: OnlineGLCLearner, ro, warmup: int, steps: int, compile: bool = False) -> float:
    """Learner-steps/s of one ``BatchedOnlineLearningPolicy`` step of B learners (``compile``: the
    compiled step; its first call compiles, inside the warm-up)."""
    B, T = ro.shape[0], ro.shape[1]
    pol = BatchedOnlineLearningPolicy.from_learner(learner, B, compile=compile)
    times = []
    for i in range(warmup + steps):
        k = i % T
        obs, tr = _obs(ro, k).clone(), ro[:, k:k + 1]
        t0 = time.perf_counter()
        pol(obs)
        pol.online_update(tr)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return B / float(np.median(times))


def throughput(learner: OnlineGLCLearner, ro, warmup: int, steps: int, seq_steps: int) -> tuple[float, float]:
    """(learner-steps/s batched, learner-steps/s sequential)."""
    B, T = ro.shape[0], ro.shape[1]
    batched = batched_throughput(learner, ro, warmup, steps)
    v = learner.glc_loss
    singles = [copy.deepcopy(learner) for _ in range(B)]
    pols = [make_glc_policy(s.glc, 0.1, desired=v.desired, lookahead_steps=v.lookahead_steps) for s in singles]
    times = []
    for i in range(1 + seq_steps):
        k = i % T
        obs, tr = _obs(ro, k).clone(), ro[:, k:k + 1]
        t0 = time.perf_counter()
        for e in range(B):
            pols[e](obs[e:e + 1])
            singles[e].update(tr[e:e + 1])
        if i >= 1:
            times.append(time.perf_counter() - t0)
    return batched, B / float(np.median(times))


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
                    help="also the B learners' step compiled (compiles graphs for E = --batch: a minute)")
    ap.add_argument("--modes", nargs="+", default=["fast", "compiled", "batched", "reference"],
                    choices=["fast", "compiled", "batched", "reference"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    track = generate_procedural_track(args.track_seed)
    print(f"machine: {machine()}")
    print(f"variant {args.variant} ({GLC_VARIANTS[args.variant]}), procedural track seed {args.track_seed} "
          f"({track.length_m:.0f} m), dynamic plant, tesla_model3\n")
    learner = make_learner(args.variant)
    ro1 = rollout(track, 1, 120)
    names = {"fast": "OnlineGLCLearner + make_glc_policy (B = 1 runs)",
             "compiled": "the same, compiled (`compile_online_step`)",
             "reference": "the same, LossModule path (`fast = False`)",
             "batched": "BatchedOnlineLearningPolicy, E = 1"}
    print(f"Batch 1, one thread, {args.steps} steps after {args.warmup} warm-up (ms, median / p90):\n")
    print("| path | inference | GVM update | GLC update | online step |")
    print("|---|---|---|---|---|")
    compiled = None
    for mode in args.modes:
        r = latency(learner, ro1, args.warmup, args.steps, mode)
        compiled = r.get("compile", compiled)
        cell = lambda x: f"{np.median(x):.3f} / {np.percentile(x, 90):.3f}"  # noqa: E731
        print(f"| {names[mode]} | {cell(r['inference'])} | {cell(r['gvm'])} | {cell(r['glc'])} | {cell(r['total'])} |")
    print(f"| paper (RTX 3070) | {PAPER_INFERENCE_MS:.0f} | {PAPER_TRAINING_MS:.0f} (training) | | "
          f"{PAPER_INFERENCE_MS + PAPER_TRAINING_MS:.0f} |")
    if compiled is not None:
        if compiled.failed is not None:
            print(f"\ncompiled: compiling failed ({type(compiled.failed).__name__}), its row is the eager engine")
        else:
            cs = compiled.compile_s
            print(f"\ncompiled: {sum(cs.values()):.1f} s compiling in the first step (inductor, C++ wrapper; "
                  + ", ".join(f"{k} {x:.1f} s" for k, x in cs.items()) + "; less with inductor's disk cache warm)")
    if args.batch > 1:
        roB = rollout(track, args.batch, 60)
        b, s = throughput(learner, roB, 5, args.batch_steps, args.seq_steps)
        print(f"\n{args.batch} independent learners, one online step each (inference + GVM + GLC update), "
              "one thread:\n")
        print("| path | learner-steps/s | ms per step of all learners |")
        print("|---|---|---|")
        print(f"| BatchedOnlineGLCLearner, E = {args.batch} | {b:.0f} | {1e3 * args.batch / b:.2f} |")
        if args.compiled_throughput:
            c = batched_throughput(learner, roB, 5, args.batch_steps, compile=True)
            print(f"| BatchedOnlineGLCLearner, E = {args.batch}, compiled | {c:.0f} | {1e3 * args.batch / c:.2f} |")
        print(f"| {args.batch} sequential OnlineGLCLearner | {s:.0f} | {1e3 * args.batch / s:.2f} |")
        print(f"| ratio | {b / s:.1f}x | |")


if __name__ == "__main__":
    main()
