"""The crossing chunk as compiled C: CasADi code generation, the machine's C compiler, ctypes.

Opt-in (``[simulation] backend = "compiled"``): for studies of many crossings of one structure.
The chunk Function of :class:`bwim.model.interaction.CrossingGraph` (``CHUNK_STEPS`` Newmark steps)
is generated as C by ``casadi.CodeGenerator``, compiled once per structure with ``cc -O3`` into
a shared library kept in a cache folder (named by a hash of the generated code, so a rebuild
of the same structure costs nothing), and called through ctypes directly on NumPy buffers.
The ctypes call avoids the conversion of every input and output value between NumPy and CasADi
that dominates a CasADi ``Function`` call of this size; ``scripts/benchmark_forward.py`` measures
both.  Results equal the MX graph's to round-off.

The cache folder is ``$BWIM_CACHE`` or ``~/.cache/bwim``.  Without a C compiler the backend
raises a clear error; the default backend ("casadi") needs none.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
from pathlib import Path
import shutil
import subprocess
import tempfile
import time

import casadi as ca
import numpy as np

COMPILER_FLAGS = ("-O3", "-fPIC", "-shared")


def cache_folder() -> Path:
    folder = Path(os.environ.get("BWIM_CACHE", Path.home() / ".cache" / "bwim"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def c_compiler() -> str:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    raise RuntimeError("simulation.backend = 'compiled' needs a C compiler (cc, gcc or clang) on "
                       "PATH; use backend = 'casadi' instead")


def _with_constant_columns(chunk: ca.Function, n_steps: int) -> ca.Function:
    """The chunk with ``consts`` and ``v`` taken once (repeated inside the generated code)."""
    s = ca.MX.sym("state", chunk.size1_in(0))
    X = ca.MX.sym("X", chunk.size_in(1))
    W = ca.MX.sym("road", chunk.size_in(2))
    c = ca.MX.sym("consts", chunk.size1_in(3))
    v = ca.MX.sym("v", chunk.size1_in(4))
    return ca.Function("bwim_chunk", [s, X, W, c, v],
                       chunk(s, X, W, ca.repmat(c, 1, n_steps), ca.repmat(v, 1, n_steps)))


class CompiledFunction:
    """A generated, compiled CasADi Function called through ctypes on NumPy buffers.

    CasADi stores dense matrices column by column, so an (r, n) argument is the C-contiguous
    NumPy array of shape (n, r).
    """

    def __init__(self, fun: ca.Function):
        for i in range(fun.n_in()):
            if not fun.sparsity_in(i).is_dense():
                raise ValueError(f"compiled: input {fun.name_in(i)} must be dense")
        t0 = time.perf_counter()
        folder = cache_folder()
        with tempfile.TemporaryDirectory() as tmp:
            cg = ca.CodeGenerator(f"{fun.name()}.c", {"with_header": False})
            cg.add(fun)
            cg.generate(tmp + "/")
            code = Path(tmp, f"{fun.name()}.c").read_bytes()
            digest = hashlib.sha256(code + " ".join(COMPILER_FLAGS).encode()).hexdigest()[:16]
            lib = folder / f"{fun.name()}_{digest}.so"
            if not lib.exists():
                partial = folder / f"{lib.name}.{os.getpid()}.tmp"
                done = subprocess.run([c_compiler(), *COMPILER_FLAGS,
                                       str(Path(tmp, f"{fun.name()}.c")), "-o", str(partial), "-lm"],
                                      capture_output=True, text=True)
                if done.returncode != 0:
                    raise RuntimeError(f"compiled: the C compiler failed on the generated crossing "
                                       f"chunk:\n{done.stderr[-2000:]}")
                partial.replace(lib)   # atomic: parallel workers may compile the same library
        self.compile_time = time.perf_counter() - t0
        self._lib = ctypes.CDLL(str(lib))
        name = fun.name()
        self._f = getattr(self._lib, name)
        self._f.restype = ctypes.c_int
        self._f.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_void_p),
                            ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        sizes = [ctypes.c_longlong() for _ in range(4)]
        work = getattr(self._lib, f"{name}_work")
        work.restype = ctypes.c_int
        work(*[ctypes.byref(s) for s in sizes])
        n_arg, n_res, n_iw, n_w = (s.value for s in sizes)
        self._iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(n_w, 1))
        self._arg = (ctypes.c_void_p * n_arg)()
        self._res = (ctypes.c_void_p * n_res)()
        self._nnz_in = [fun.nnz_in(i) for i in range(fun.n_in())]
        self._nnz_out = [fun.nnz_out(i) for i in range(fun.n_out())]

    def __call__(self, args, results):
        """``args``, ``results``: C-contiguous float64 arrays of the dense sizes, in order."""
        for i, a in enumerate(args):
            if a.size != self._nnz_in[i] or not a.flags.c_contiguous or a.dtype != np.float64:
                raise ValueError(f"compiled: input {i} has {a.size} values, needs {self._nnz_in[i]}")
            self._arg[i] = a.ctypes.data
        for i, r in enumerate(results):
            if r.size != self._nnz_out[i] or not r.flags.c_contiguous or r.dtype != np.float64:
                raise ValueError(f"compiled: output {i} has {r.size} values, needs {self._nnz_out[i]}")
            self._res[i] = r.ctypes.data
        if self._f(self._arg, self._res, self._iw.ctypes.data, self._w.ctypes.data, 0):
            raise RuntimeError("compiled crossing chunk failed")


class CompiledCrossing:
    """:meth:`bwim.model.interaction.CrossingGraph.run` through the compiled chunk."""

    def __init__(self, graph, chunk_steps: int):
        self.graph = graph
        self.chunk_steps = chunk_steps
        self.function = CompiledFunction(_with_constant_columns(graph.chunk, chunk_steps))
        self.compile_time = self.function.compile_time

    def run(self, p, X, W, v, progress=None):
        from bwim.model.interaction import run_in_chunks

        graph, n_chunk = self.graph, self.chunk_steps
        consts = graph.constants(p)
        first = tuple(np.asarray(out) for out in graph.initial(consts, X[:, 0], W[:, 0], v))
        consts = np.ascontiguousarray(np.asarray(consts, dtype=float).ravel())
        speed = np.ascontiguousarray(np.asarray(v, dtype=float).ravel())
        sizes = [graph.step.size1_out(i) for i in range(3)]

        def chunk(s, Xc, Wc):
            # CasADi's column-major (r, n) buffers are NumPy's C-contiguous (n, r)
            outs = [np.empty((n_chunk, size)) for size in sizes]
            self.function([np.ascontiguousarray(s, dtype=float).ravel(), np.ascontiguousarray(Xc.T),
                           np.ascontiguousarray(Wc.T), consts, speed], outs)
            return tuple(out.T for out in outs)

        return run_in_chunks(chunk, first, np.asarray(X, dtype=float), np.asarray(W, dtype=float),
                             n_chunk, progress=progress)
