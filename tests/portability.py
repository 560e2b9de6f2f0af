"""`make test-portability`: the numerics-sensitive tests under other CPU kernel paths, on one machine.

The tests that compare computations across shapes, batch sizes, threads or code paths (the rule of
tests/numerics.py) pass on the CPU they were written on whatever their tolerances; this runs them
again where torch and MKL take other kernels, as another machine would:

* ``ATEN_CPU_CAPABILITY=default`` / ``=avx2``: ATen's non-vectorised / AVX2 kernels (reductions,
  softmax, elementwise maths); the avx2 pass is skipped where AVX2 already is the native capability
  (the same kernels as ``make test``);
* ``MKL_ENABLE_INSTRUCTIONS=SSE4_2 MKL_CBWR=COMPATIBLE``: MKL's instruction cap and its
  conditional-numerical-reproducibility branch (other GEMM kernels and blockings);
* ``GLC_TEST_THREADS=2``: two torch threads per test (tests/conftest.py), other reduction splits.

Each pass first checks that the setting took (torch's CPU capability, MKL's CNR mode, the thread
count) and whether its kernels give other bits than the native ones on a few probes, then runs
pytest on TEST_FILES with ``-m "not slow"``, and reports the counts, the worst use of a tolerance
(GLC_NUMERICS_LOG) and the wall time. Exit status 1 if a pass fails or a setting did not take.

    python tests/portability.py              # what `make test-portability` runs
    python tests/portability.py --only threads2
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the test files with cross-path comparisons (and the one run test of rows against jobs)
TEST_FILES = [
    "tests/test_online_learner.py",  # E learners vs single ones, a toy loss at E = 1 / 4, E = 3 runs vs B = 1
    "tests/test_g2o.py",  # ours vs PyG, vmap vs separate models, float32 vs float64
    "tests/test_gvm.py",
    "tests/test_glc.py",  # rollout vs iterate; checkpoint round trips stay exact under every setting
    "tests/test_plants.py",  # batched torch path vs the python-float path, permuted batches
    "tests/test_graphs.py",
    "tests/test_frenet.py",
    "tests/test_mpc.py",  # every offered solver on the same QPs, recursion vs casadi AD
    "tests/test_run.py::test_batched_mode_rows_equal_one_job_per_cell",
]

#: tests of those files without float comparisons across paths (CLI subprocesses), left out for time
DESELECT = ["tests/test_glc.py::test_pretrain_cli_writes_the_checkpoint_run_loads"]

#: name -> (environment, the torch CPU capability it must give or None for the native one)
SETTINGS = {
    "aten_default": ({"ATEN_CPU_CAPABILITY": "default"}, "DEFAULT"),
    "aten_avx2": ({"ATEN_CPU_CAPABILITY": "avx2"}, "AVX2"),
    "mkl_sse42_cbwr": ({"MKL_ENABLE_INSTRUCTIONS": "SSE4_2", "MKL_CBWR": "COMPATIBLE"}, None),
    "threads2": ({"GLC_TEST_THREADS": "2"}, None),
}

_PROBE = r"""
import hashlib, json, os, torch
torch.set_num_threads(int(os.environ.get("GLC_TEST_THREADS", "1")))
g = torch.Generator().manual_seed(0)
h = lambda t: hashlib.md5(t.contiguous().numpy().tobytes()).hexdigest()[:8]
a = torch.randn(33, 33, generator=g, dtype=torch.float64)
b = torch.randn(300, 300, generator=g)
x = torch.randn(1 << 20, generator=g)
out = {"capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads(),
       "probes": {"dgemm33": h(a @ a), "sgemm300": h(b @ b), "bmm": h(torch.bmm(b[:3, None].expand(3, 40, 300),
                  b[:300, :40].expand(3, 300, 40))), "sum": h(x.sum()), "softmax": h(torch.softmax(b, -1)),
                  "tanh": h(torch.tanh(x))}}
print(json.dumps(out))
"""


def _probe(env: dict) -> tuple[dict, str]:
    """(capability, threads, probe hashes) under env, and MKL's verbose banner of one GEMM."""
    full = {**os.environ, **env}
    out = subprocess.run([sys.executable, "-c", _PROBE], env=full, capture_output=True, text=True, check=True)
    info = json.loads(out.stdout.strip().splitlines()[-1])
    verbose = subprocess.run([sys.executable, "-c", "import torch; a = torch.ones(9, 9, dtype=torch.float64); a @ a"],
                             env={**full, "MKL_VERBOSE": "1"}, capture_output=True, text=True, check=True).stdout
    return info, verbose


def _pytest(env: dict, log: Path, extra: list[str]) -> tuple[int, str, float]:
    cmd = [sys.executable, "-m", "pytest", "-q", "-m", "not slow", "-p", "no:cacheprovider", *TEST_FILES,
           *(f"--deselect={t}" for t in DESELECT), *extra]
    t0 = time.perf_counter()
    # a torch.compile cache of its own: inductor's cache keys miss the CPU capability, so C++ cached
    # by a native (AVX2) run does not build under ATEN_CPU_CAPABILITY=default
    cache = log.with_suffix(".inductor")
    proc = subprocess.run(cmd, cwd=ROOT, env={**os.environ, **env, "GLC_NUMERICS_LOG": str(log),
                                              "TORCHINDUCTOR_CACHE_DIR": str(cache)},
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    tail = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else proc.stderr[-500:]
    if proc.returncode != 0:
        print(proc.stdout[-6000:], proc.stderr[-2000:], sep="\n")
    return proc.returncode, tail, wall


def _worst(log: Path) -> str:
    if not log.exists():
        return "-"
    worst: dict[str, tuple[float, str]] = {}
    for line in log.read_text().splitlines():
        r = json.loads(line)
        if r["used"] >= worst.get(r["kind"], (-1.0, ""))[0]:
            worst[r["kind"]] = (r["used"], r["test"].split("::", 1)[-1])
    return "; ".join(f"{k} {u:.2f} ({t})" for k, (u, t) in sorted(worst.items()))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", nargs="+", choices=list(SETTINGS), help="run these settings only")
    ap.add_argument("pytest_args", nargs="*", help="more pytest arguments (after --)")
    args = ap.parse_args()
    native, _ = _probe({})
    print(f"native: CPU capability {native['capability']}; tests: {' '.join(TEST_FILES)}", flush=True)
    rows, bad = [], False
    t_all = time.perf_counter()
    for name in args.only or list(SETTINGS):
        env, want_cap = SETTINGS[name]
        setting = " ".join(f"{k}={v}" for k, v in env.items())
        if want_cap is not None and want_cap == native["capability"]:
            rows.append((setting, f"skipped: {want_cap} is the native capability (the kernels of `make test`)",
                         "", "", ""))
            print(f"== {setting}: skipped ({want_cap} is native)", flush=True)
            continue
        info, verbose = _probe(env)
        took = []
        if want_cap is not None and info["capability"] != want_cap:
            took.append(f"capability {info['capability']} != {want_cap}")
        if env.get("MKL_CBWR") and f"CNR:{env['MKL_CBWR']}" not in verbose:
            took.append(f"MKL_VERBOSE shows no CNR:{env['MKL_CBWR']}")
        if "GLC_TEST_THREADS" in env and info["threads"] != int(env["GLC_TEST_THREADS"]):
            took.append(f"threads {info['threads']}")
        changed = [k for k, v in info["probes"].items() if v != native["probes"][k]]
        cnr = re.search(r"CNR:\S+", verbose)
        check = (f"capability {info['capability']}, threads {info['threads']}" + (f", {cnr.group(0)}" if cnr else "")
                 + f"; other bits than native: {', '.join(changed) or 'none of the probes'}")
        print(f"== {setting}: {check}", flush=True)
        if took:
            bad = True
            rows.append((setting, "setting did not take: " + "; ".join(took), "", "", ""))
            continue
        with tempfile.TemporaryDirectory() as tmp:
            log = Path(tmp) / "numerics.jsonl"
            rc, tail, wall = _pytest(env, log, args.pytest_args)
            worst = _worst(log)
        bad |= rc != 0
        print(f"   {tail}  [{wall:.0f} s]  worst use of a tolerance: {worst}", flush=True)
        rows.append((setting, check, tail, f"{wall:.0f} s", worst))
    print("\n| setting | checked | result | wall | worst use of a tolerance (1 = at the limit) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    print(f"\ntest-portability: {'FAILED' if bad else 'ok'} in {time.perf_counter() - t_all:.0f} s")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
