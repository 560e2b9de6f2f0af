"""``torch.compile`` with an eager fallback, for the online learner and the env.

``MaybeCompiled(fn, eager, name)`` runs ``fn`` through ``torch.compile`` (``dynamic=False``, guards
reduced to the call's tensors, inductor's C++ wrapper); if compiling fails (no C++ compiler, an
unsupported op) it warns once and runs ``eager``, the same maths. Nothing here imports the compiler
until something is compiled.
"""
from __future__ import annotations

import itertools
import os
import shutil
import time
import types
import warnings
from typing import Callable

import torch
from torch import nn

__all__ = ["MaybeCompiled", "compiler_available", "cxx_on_path", "own_code", "input_guards", "INDUCTOR_OPTIONS"]


def compiler_available() -> bool:
    """Whether ``controller.compile=null`` (auto) compiles: ``GLC_COMPILE=0`` / ``1`` says so (the
    test suite sets 0), else whether ``torch.compile``'s CPU backend can build here, a C++
    compiler on PATH (``$CXX``, ``g++``, ``c++`` or ``clang++``)."""
    forced = os.environ.get("GLC_COMPILE", "").strip()
    if forced in ("0", "1"):
        return forced == "1"
    return cxx_on_path()


def cxx_on_path() -> bool:
    """Whether a C++ compiler for inductor's CPU backend is on PATH (``$CXX``, ``g++``, ``c++``, ``clang++``)."""
    return any(n and shutil.which(n) for n in (os.environ.get("CXX", ""), "g++", "c++", "clang++"))


_FUNCTION_IDS = itertools.count()
#: inductor's C++ wrapper: the compiled graph's buffer bookkeeping runs in C++, not Python (at batch 1
#: that bookkeeping, a few hundred buffer views a call, cost more than the kernels)
INDUCTOR_OPTIONS = {"cpp_wrapper": True}


def own_code(method: Callable) -> Callable:
    """``method`` (bound) with a code object of its own: torch.compile keeps its compiled graphs per
    code object, so a learner whose guards are reduced to its inputs (``input_guards``) never runs
    another learner's graph (other settings, other networks) that happens to take equal shapes."""
    f = method.__func__
    code = f.__code__.replace(co_name=f"{f.__name__}_{next(_FUNCTION_IDS)}")
    return types.MethodType(types.FunctionType(code, f.__globals__, code.co_name, f.__defaults__, f.__closure__),
                            method.__self__)


def input_guards(entries) -> list[bool]:
    """torch.compile's ``guard_filter_fn``: keep the guards on the call's tensors (shape, dtype,
    stride: another shape compiles anew) and the global state (grad mode etc.), drop the thousands on
    the learner's modules, layout names and settings, which are fixed for the learner's life (its
    compiled functions are its own, ``own_code``). Those cost ~0.3 ms a call at batch 1."""
    return [e.guard_type in ("GLOBAL_STATE", "SHAPE_ENV")
            or (e.guard_type == "TENSOR_MATCH" and not e.is_global and not isinstance(e.value, nn.Parameter))
            for e in entries]


class MaybeCompiled:
    """``fn`` through ``torch.compile``; after a failure to compile, ``eager`` (the same maths, warned once)."""

    def __init__(self, fn: Callable, eager: Callable, name: str):
        self.fn, self.name = eager, name
        self.compiled = torch.compile(own_code(fn), dynamic=False,
                                      options={"guard_filter_fn": input_guards, **INDUCTOR_OPTIONS})
        self.failed: BaseException | None = None
        self.compile_s: float | None = None

    def __call__(self, *args):
        if self.failed is not None:
            return self.fn(*args)
        first = self.compile_s is None
        t0 = time.perf_counter()
        try:
            out = self.compiled(*args)
        except Exception as e:  # noqa: BLE001 -- any compiler failure: the eager function is the same maths
            self.failed = e
            warnings.warn(f"compiling the {self.name} failed ({type(e).__name__}: {str(e)[:200]}); "
                          "running it eagerly", RuntimeWarning, stacklevel=2)
            return self.fn(*args)
        if first:
            self.compile_s = time.perf_counter() - t0
        return out
