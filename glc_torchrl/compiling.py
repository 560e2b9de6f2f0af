"""``torch.compile`` with an eager fallback, for the online learner and the env.

``MaybeCompiled(fn, eager, name)`` runs ``fn`` through ``torch.compile`` (``dynamic=False``, guards
reduced to the call's tensors, inductor's C++ wrapper); if compiling fails (no C++ compiler, an
unsupported op) it warns once and runs ``eager``, the same maths. Nothing here imports the compiler
until something is compiled.

**Compiled functions on disk** (``MaybeCompiled(..., cache_key=...)``, the online learner's). A
second process would otherwise trace ``fn`` with dynamo again (torch.compile's own disk caches keep
only what comes after tracing): about 10 s for the GLC's online step on a 2-core machine. With a
``cache_key`` the function is compiled ahead of time (``torch.compile(fn, fullgraph=True)
.aot_compile``), saved (``save_compiled_function``) under ``$GLC_CACHE_DIR/compiled`` (else the user
cache; ``GLC_COMPILE_CACHE`` names another folder, ``off`` turns it off), and a later process loads
it (``torch.compiler.load_compiled_function``) instead of tracing. The file's name is a hash of
everything the compiled graph depends on: the key (the caller's settings), the source of every
module of this package and of the modules the caller names (so an edit of the maths never runs a
stale graph), the call's tensor shapes, dtypes and strides, the grad mode, the torch thread count,
torch's version, the CPU's vector capability and the compiler options. A file that does not load, or a function that
cannot be compiled ahead of time, falls back to ``torch.compile`` as above (warned once).
"""
from __future__ import annotations

import hashlib
import itertools
import os
import platform
import shutil
import sys
import time
import types
import warnings
from pathlib import Path
from typing import Any, Callable, Iterable

import torch
from torch import nn

__all__ = ["MaybeCompiled", "compiler_available", "cxx_on_path", "own_code", "input_guards", "INDUCTOR_OPTIONS",
           "compiled_cache_dir", "source_digest", "structure_digest"]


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


def _torch_compile(fn: Callable, options: dict[str, Any] | None = None, **kwargs):
    """``torch.compile`` as every function here is compiled: static shapes, input guards only,
    ``INDUCTOR_OPTIONS`` and the caller's ``options`` (inductor options, over them)."""
    return torch.compile(fn, dynamic=False, options={"guard_filter_fn": input_guards, **INDUCTOR_OPTIONS, **(options or {})},
                         **kwargs)


def compiled_cache_dir() -> Path | None:
    """Where compiled functions are kept (``MaybeCompiled(cache_key=...)``): ``$GLC_COMPILE_CACHE``
    (``off`` / ``0`` / empty: nowhere, compile in every process), else ``compiled/`` in the project's
    cache (``$GLC_CACHE_DIR``, else the user cache)."""
    value = os.environ.get("GLC_COMPILE_CACHE")
    if value is not None:
        return None if value.strip().lower() in ("", "0", "off", "none", "false") else Path(value).expanduser()
    from glc_torchrl.tracks.download import cache_root

    return cache_root() / "compiled"


_PACKAGE_DIR = Path(__file__).resolve().parent
_SOURCE_DIGESTS: dict[str, str] = {}


def _file_digest(path: Path) -> str:
    key = str(path)
    if key not in _SOURCE_DIGESTS:
        _SOURCE_DIGESTS[key] = hashlib.sha256(path.read_bytes()).hexdigest()
    return _SOURCE_DIGESTS[key]


def source_digest(objects: Iterable[Any] = ()) -> str:
    """sha256 over the source of every ``.py`` file of this package and of the modules that define
    ``objects`` (classes or instances, e.g. a LossModule subclass in a user's script) and their bases;
    a module among ``objects`` adds its file, a package every ``.py`` file under it."""
    files = set(_PACKAGE_DIR.rglob("*.py"))
    for obj in objects:
        if isinstance(obj, types.ModuleType):
            f = getattr(obj, "__file__", None)
            if f and f.endswith("__init__.py"):
                files.update(p.resolve() for p in Path(f).parent.rglob("*.py"))
            elif f and f.endswith(".py"):
                files.add(Path(f).resolve())
            continue
        cls = obj if isinstance(obj, type) else type(obj)
        for c in cls.__mro__:
            f = getattr(sys.modules.get(c.__module__), "__file__", None)
            if f and f.endswith(".py"):
                files.add(Path(f).resolve())
    h = hashlib.sha256()
    for f in sorted(files):
        h.update(str(f.relative_to(_PACKAGE_DIR) if f.is_relative_to(_PACKAGE_DIR) else f.name).encode())
        h.update(_file_digest(f).encode())
    return h.hexdigest()


def structure_digest(*objects: Any) -> str:
    """sha256 of what a traced function may read from ``objects`` besides its inputs, for a
    ``cache_key``: Python numbers, strings and bools (a trace bakes them in), tensors' shapes, dtypes
    and values, through lists, tuples, dicts and the public attributes of objects (names without a
    leading underscore: the private ones of tracks and references are caches of the public ones);
    functions and methods are left out (their source is ``source_digest``'s)."""
    h = hashlib.sha256()
    seen: set[int] = set()

    def walk(x, depth: int) -> None:
        if x is None or isinstance(x, (bool, int, float, str, torch.dtype, torch.device)):
            h.update(f"{type(x).__name__}:{x!r};".encode())
        elif isinstance(x, torch.Tensor):
            t = x.detach().cpu().contiguous()
            h.update(f"T{tuple(t.shape)}{t.dtype};".encode())
            h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(x, (types.FunctionType, types.MethodType, types.BuiltinFunctionType, types.ModuleType)):
            h.update(b"fn;")
        elif id(x) in seen or depth > 8:
            h.update(b"seen;")
        elif isinstance(x, (list, tuple)):
            seen.add(id(x))
            h.update(f"{type(x).__name__}[{len(x)}](".encode())
            for v in x:
                walk(v, depth + 1)
            h.update(b")")
        elif isinstance(x, dict):
            seen.add(id(x))
            h.update(f"dict[{len(x)}](".encode())
            for k in sorted(x, key=repr):
                h.update(f"{k!r}=".encode())
                walk(x[k], depth + 1)
            h.update(b")")
        elif isinstance(x, type):
            h.update(f"class:{x.__module__}.{x.__qualname__};".encode())
        else:
            seen.add(id(x))
            cls = type(x)
            h.update(f"obj:{cls.__module__}.{cls.__qualname__}(".encode())
            for k in sorted(getattr(x, "__dict__", {})):
                if not k.startswith("_"):
                    h.update(f"{k}=".encode())
                    walk(vars(x)[k], depth + 1)
            h.update(b")")

    walk(list(objects), 0)
    return h.hexdigest()


def _call_signature(x) -> str:
    """Shapes, dtypes, strides and devices of the call's tensors (nested dicts / tuples / lists), in order."""
    if isinstance(x, torch.Tensor):
        return f"T{tuple(x.shape)}{x.dtype}{x.stride()}{x.device}{int(x.requires_grad)}"
    if isinstance(x, dict):
        return "{" + ",".join(f"{k!r}:{_call_signature(v)}" for k, v in x.items()) + "}"
    if isinstance(x, (tuple, list)):
        return "(" + ",".join(_call_signature(v) for v in x) + ")"
    return repr(x)


def _guard_failure(e: BaseException) -> bool:
    """Whether ``e`` is a loaded compiled function refusing its inputs (another shape, dtype, grad mode)."""
    return isinstance(e, RuntimeError) and "GuardManager check failed" in str(e)


class MaybeCompiled:
    """``fn`` through ``torch.compile``; after a failure to compile, ``eager`` (the same maths, warned once).

    ``cache_key`` (a string of the settings the traced graph depends on beyond its inputs' shapes) and
    ``source_of`` (objects whose modules' source the graph depends on, besides this package): keep the
    compiled function on disk (module docstring; without a cache folder, torch.compile as above).
    ``fn`` must then be a bound method (its object is passed again to the loaded function).
    ``options``: inductor options for this function, over ``INDUCTOR_OPTIONS`` (part of the key).
    ``loaded`` counts the compiled functions read from disk, ``compile_s`` is the first call's time
    (compiling or loading included).
    """

    def __init__(self, fn: Callable, eager: Callable, name: str, cache_key: str | None = None,
                 source_of: Iterable[Any] = (), options: dict[str, Any] | None = None):
        self.fn, self.name = eager, name
        self._method = fn
        self.options = dict(options or {})
        self.compiled = _torch_compile(own_code(fn), self.options)
        self.failed: BaseException | None = None
        self.compile_s: float | None = None
        self.cache_key = cache_key
        self._source_of = tuple(source_of)
        self._ahead: dict[str, Callable] = {}  # compiled-ahead functions by call signature
        self._current: Callable | None = None  # the one the last call used
        self._ahead_failed: BaseException | None = None
        self.loaded = 0
        #: where the compiled-ahead functions are kept; None: compile with torch.compile in each process
        self._root = compiled_cache_dir() if cache_key is not None else None

    def __call__(self, *args):
        if self.failed is not None:
            return self.fn(*args)
        first = self.compile_s is None
        t0 = time.perf_counter()
        try:
            out = self._call_compiled(args)
        except Exception as e:  # noqa: BLE001 -- any compiler failure: the eager function is the same maths
            self.failed = e
            warnings.warn(f"compiling the {self.name} failed ({type(e).__name__}: {str(e)[:200]}); "
                          "running it eagerly", RuntimeWarning, stacklevel=2)
            return self.fn(*args)
        if first:
            self.compile_s = time.perf_counter() - t0
        return out

    def __getstate__(self) -> dict:
        """Without the compiled-ahead functions (they belong to this process): a pickled or copied
        object, or torch.compile pickling its inputs for its guards, gets none (they load again)."""
        state = self.__dict__.copy()
        state["_ahead"], state["_current"] = {}, None
        return state

    # ------------------------------------------------------------------ compiled ahead, on disk
    def _call_compiled(self, args):
        if self._root is None or self._ahead_failed is not None:
            return self.compiled(*args)
        obj = self._method.__self__
        if self._current is not None:
            try:
                return self._current(obj, *args)
            except Exception as e:  # noqa: BLE001
                if not _guard_failure(e):  # guards run before the graph: a refused call changed nothing
                    raise
        sig = f"grad={int(torch.is_grad_enabled())}" + _call_signature(args)
        if sig in self._ahead:
            self._current = self._ahead[sig]
            return self._current(obj, *args)
        try:
            fn, out = self._ahead_call(args, sig)
        except Exception as e:  # noqa: BLE001 -- torch.compile (dynamo) may still compile what aot_compile cannot
            self._ahead_failed = e
            warnings.warn(f"compiling the {self.name} ahead of time failed ({type(e).__name__}: {str(e)[:200]}); "
                          "torch.compile compiles it in each process", RuntimeWarning, stacklevel=3)
            return self.compiled(*args)
        self._ahead[sig] = self._current = fn
        return out

    def _path(self, sig: str) -> Path:
        # inductor's CPU kernels are specialised on the thread count (``cpp.dynamic_threads`` off)
        key = "\n".join([self.cache_key or "", self.name, source_digest(self._source_of), sig,
                         f"threads={torch.get_num_threads()}", torch.version.__version__, platform.python_version(),
                         platform.machine(), torch.backends.cpu.get_cpu_capability(),
                         repr({**INDUCTOR_OPTIONS, **self.options})])
        slug = "".join(c if c.isalnum() else "_" for c in self.name)
        return self._root / f"{slug}-{hashlib.sha256(key.encode()).hexdigest()[:24]}.pt"

    def _ahead_call(self, args, sig: str) -> tuple[Callable, Any]:
        """(the compiled-ahead function for calls like ``args``, its output on ``args``): read from
        disk if its file exists and takes these inputs, else compiled now and saved."""
        obj = self._method.__self__
        path = self._path(sig)
        if path.is_file():
            try:
                with open(path, "rb") as f:
                    fn = torch.compiler.load_compiled_function(f)
                out = fn(obj, *args)
                self.loaded += 1
                return fn, out
            except Exception as e:  # noqa: BLE001 -- a stale or broken file: compile anew and overwrite it
                warnings.warn(f"{path} did not load ({type(e).__name__}: {str(e)[:200]}); compiling the "
                              f"{self.name} anew", RuntimeWarning, stacklevel=4)
        # the plain function with its object as the first input: the saved file then holds the
        # compiled graph and its guards, not a pickled copy of the object
        fn = _torch_compile(self._method.__func__, self.options, fullgraph=True).aot_compile(((obj, *args), {}))
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            fn.save_compiled_function(str(tmp))
            os.replace(tmp, path)  # atomic: the processes of a sweep may write the same file
        except OSError as e:
            warnings.warn(f"could not save the compiled {self.name} to {path} ({e}); the next process "
                          "compiles it again", RuntimeWarning, stacklevel=4)
        return fn, fn(obj, *args)
