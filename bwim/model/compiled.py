"""The crossing chunk as compiled C: CasADi code generation, the machine's C compiler, ctypes.

The default backend (``[simulation] backend = "auto"``) when a C compiler is on PATH; ``"compiled"``
asks for it explicitly, ``"casadi"`` for the MX graph alone.  A chunk of ``CHUNK_STEPS`` calls of
the Newmark step of :class:`bwim.model.interaction.CrossingGraph` (:func:`_with_constant_columns`)
is generated as C
by ``casadi.CodeGenerator``, compiled once per structure with ``cc -O3`` into a shared library
kept in a cache folder (named by a hash of the generated code, the flags and the CPU, so a rebuild
of the same structure, in this process or a later one, costs no compilation), and called through ctypes
directly on NumPy buffers.  The ctypes call avoids the conversion of every input and output
value between NumPy and CasADi that dominates a CasADi ``Function`` call of this size;
``scripts/benchmark_forward.py`` measures both.  Results equal the MX graph's
(:data:`COMPILER_FLAGS`).

On-disk cache
-------------
The folder is ``$BWIM_CACHE``, else ``$XDG_CACHE_HOME/bwim``, else ``~/.cache/bwim``.  A library is
written under a name of its own (``<name>_<hash>.so.<pid>.<n>.tmp``) and renamed into place by the
compiler's own shell command (``mv``, an atomic rename in one folder), so concurrent writers
(study workers, two shells) never load a partial file, and a compile finishes even if the Python
process that started it has exited.  A ``.lock`` file beside the library tells other processes
that it is being compiled, so they wait for it instead of compiling it again (a lock older than
:data:`STALE_LOCK_S` is ignored).

Background compilation
----------------------
``CompiledFunction(fun, wait=False)`` starts the compiler and returns at once; :attr:`ready`
says when the library has been loaded.  The default backend uses it: the first crossing of a
structure whose library is not yet on disk runs through the MX graph while the library compiles,
and the next crossing of that structure runs compiled.
"""
from __future__ import annotations

import ctypes
import hashlib
import itertools
import os
from pathlib import Path
import shlex
import shutil
import subprocess
import tempfile
import time

import casadi as ca
import numpy as np

COMPILER_FLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fPIC", "-shared")
"""``-march=native``: the machine's vector instructions (the library's name includes the CPU's, so
a cache folder shared by other machines gets one library per CPU); ``-ffp-contract=off``: no fused
multiply-add, so the compiled chunk does exactly the MX graph's floating-point operations and
their records are equal, not only close (no reassociation either: no ``-ffast-math`` and no
``-fassociative-math``, which would sum the step's dot products in vector lanes)."""
STALE_LOCK_S = 300.0
"""A compile lock older than this [s] is taken for one left by a process that died."""
_SERIAL = itertools.count()


def cache_folder() -> Path:
    """The folder of the compiled libraries (made if missing): ``$BWIM_CACHE``, else
    ``$XDG_CACHE_HOME/bwim``, else ``~/.cache/bwim``."""
    if os.environ.get("BWIM_CACHE"):
        folder = Path(os.environ["BWIM_CACHE"])
    else:
        base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
        folder = Path(base) / "bwim"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RuntimeError(f"compiled: cannot make the library cache folder {folder} ({exc.strerror}); "
                           f"set BWIM_CACHE to a writable folder") from None
    return folder


def find_c_compiler() -> str | None:
    """The C compiler bwim would use (``$CC``, cc, gcc or clang on PATH), or None."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def c_compiler() -> str:
    """:func:`find_c_compiler`, or a RuntimeError saying what to do."""
    found = find_c_compiler()
    if found is None:
        raise RuntimeError("simulation.backend = 'compiled' needs a C compiler (cc, gcc or clang) on "
                           "PATH; use backend = 'casadi' instead")
    return found


def _with_constant_columns(step: ca.Function, n_steps: int) -> ca.Function:
    """``n_steps`` calls of the Newmark step in a row, ``consts`` and ``v`` taken once: every
    call reads the same buffers (a ``mapaccum`` would copy them into one column a step)."""
    inner = next(k for k in (10, 5, 2, 1) if n_steps % k == 0)
    if inner > 1 and n_steps > inner:     # nested, so the generated code has few call sites
        step = _with_constant_columns(step, inner)
        n_steps //= inner
    s = ca.MX.sym("state", step.size1_in(0))
    X = ca.MX.sym("X", step.size1_in(1), step.size2_in(1) * n_steps)
    W = ca.MX.sym("road", step.size1_in(2), step.size2_in(2) * n_steps)
    c = ca.MX.sym("consts", step.size1_in(3))
    v = ca.MX.sym("v", step.size1_in(4))
    width = step.size2_in(1)
    state, outs = s, []
    for k in range(n_steps):
        cols = slice(k * width, (k + 1) * width)
        out = step(state, X[:, cols], W[:, cols], c, v)
        state = out[0] if width == 1 else out[0][:, -1]
        outs.append(out)
    return ca.Function("bwim_chunk", [s, X, W, c, v],
                       [ca.horzcat(*[o[i] for o in outs]) for i in range(3)])


def cpu_identity() -> str:
    """The machine and CPU the library is compiled for (``-march=native``): the architecture and,
    on Linux, the first processor's model name and instruction-set flags."""
    import platform

    parts = [platform.machine(), platform.processor()]
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key = line.split(":", 1)[0].strip()
            if key in ("model name", "flags", "Features", "CPU part"):
                parts.append(line)
            elif not line.strip() and len(parts) > 2:
                break                                  # the first processor is enough
    except OSError:
        pass
    return "\n".join(parts)


def _lock_is_fresh(lock: Path) -> bool:
    try:
        return time.time() - lock.stat().st_mtime < STALE_LOCK_S
    except FileNotFoundError:
        return False


class CompiledFunction:
    """A generated, compiled CasADi Function called through ctypes on NumPy buffers.

    CasADi stores dense matrices column by column, so an (r, n) argument is the C-contiguous
    NumPy array of shape (n, r).

    Parameters
    ----------
    fun : casadi.Function with dense inputs.
    wait : bool
        Compile now if the library is not in the cache folder (default); ``False`` starts the
        compiler in the background and returns (see :attr:`ready`, :meth:`wait`).
    """

    def __init__(self, fun: ca.Function, wait: bool = True):
        for i in range(fun.n_in()):
            if not fun.sparsity_in(i).is_dense():
                raise ValueError(f"compiled: input {fun.name_in(i)} must be dense")
        t0 = time.perf_counter()
        self.name = fun.name()
        self._nnz_in = [fun.nnz_in(i) for i in range(fun.n_in())]
        self._nnz_out = [fun.nnz_out(i) for i in range(fun.n_out())]
        self._f = None
        self._job = None
        self.error = None
        folder = cache_folder()
        tmp = Path(tempfile.mkdtemp(prefix="bwim_codegen_"))
        try:
            cg = ca.CodeGenerator(f"{self.name}.c", {"with_header": False})
            cg.add(fun)
            cg.generate(str(tmp) + "/")
            self._code = (tmp / f"{self.name}.c").read_bytes()   # written again only to compile
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        key = "\n".join([" ".join(COMPILER_FLAGS), cpu_identity()]).encode()
        digest = hashlib.sha256(self._code + key).hexdigest()[:16]
        self.library = folder / f"{self.name}_{digest}.so"
        self._lock = self.library.with_name(self.library.name + ".lock")
        if self.library.exists():
            self._load()
        elif wait or not _lock_is_fresh(self._lock):   # else another process compiles it
            self._start()
            if wait:
                self.wait()
        self.compile_time = time.perf_counter() - t0

    def _start(self) -> None:
        """Start the compiler: it writes a file of its own and renames it into place (``mv``:
        atomic within the folder), then removes the lock and the generated source."""
        compiler = c_compiler()                        # before the lock: no compiler, no lock
        tmp = Path(tempfile.mkdtemp(prefix="bwim_codegen_"))
        source = tmp / f"{self.name}.c"
        source.write_bytes(self._code)
        partial = self.library.with_name(f"{self.library.name}.{os.getpid()}.{next(_SERIAL)}.tmp")
        try:
            fd = os.open(self._lock, os.O_CREAT | os.O_WRONLY | os.O_TRUNC)
            os.close(fd)
        except OSError:
            pass                                       # no lock: the rename keeps it safe anyway
        q = shlex.quote
        compile_cmd = " ".join(q(a) for a in (compiler, *COMPILER_FLAGS, str(source), "-o",
                                              str(partial), "-lm"))
        self._stderr = partial.with_name(partial.name[:-len(".tmp")] + ".err")
        err = q(str(self._stderr))
        # the shell, not Python, renames and cleans up: a compile outlives the process that began it
        script = (f"{compile_cmd} 2> {err} && mv -f {q(str(partial))} {q(str(self.library))}; "
                  f"status=$?; rm -f {q(str(partial))} {q(str(self._lock))}; rm -rf {q(str(tmp))}; "
                  f"if [ $status -eq 0 ]; then rm -f {err}; fi; exit $status")
        self._job = subprocess.Popen(["/bin/sh", "-c", script], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     start_new_session=True)   # a Ctrl-C of the run lets it finish

    @property
    def ready(self) -> bool:
        """Whether the library is loaded; loads it if its compilation has finished meanwhile
        (here or in another process).  A failed compilation sets :attr:`error` and stays not
        ready."""
        if self._f is not None:
            return True
        if self.error is not None:
            return False
        if self._job is not None and self._job.poll() is None:
            return False
        if self._job is not None:
            self._finish()
            return self._f is not None
        if self.library.exists():                      # compiled by another process
            self._load()
            return True
        if not _lock_is_fresh(self._lock):             # that process stopped: compile it here
            self._start()
        return False

    def wait(self) -> None:
        """Block until the library is loaded; a RuntimeError if the compiler failed."""
        if self._f is not None:
            return
        if self._job is None:                          # another process compiles it
            if self.library.exists():
                self._load()
                return
            self._start()                              # do not wait on it: the rename keeps both safe
        self._job.wait()
        self._finish()
        if self.error is not None:
            raise self.error

    def _finish(self) -> None:
        job, self._job = self._job, None
        if job.returncode == 0 and self.library.exists():
            self._load()
            return
        try:
            stderr = self._stderr.read_text()[-2000:]
            self._stderr.unlink()
        except OSError:
            stderr = ""
        self.error = RuntimeError(f"compiled: the C compiler failed on the generated crossing "
                                  f"chunk (exit {job.returncode}); it said\n{stderr}")

    def _load(self) -> None:
        self._code = None                              # the generated source is no longer needed
        self._lib = ctypes.CDLL(str(self.library))
        name = self.name
        f = getattr(self._lib, name)
        f.restype = ctypes.c_int
        f.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_void_p),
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
        self._f = f

    def __call__(self, args, results):
        """``args``, ``results``: C-contiguous float64 arrays of the dense sizes, in order."""
        if self._f is None:
            self.wait()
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
    """:meth:`bwim.model.interaction.CrossingGraph.run` through the compiled chunk.

    ``wait=False`` compiles in the background (:attr:`ready`); :meth:`run` waits if it must.
    """

    def __init__(self, graph, chunk_steps: int, wait: bool = True):
        self.graph = graph
        self.chunk_steps = chunk_steps
        self.function = CompiledFunction(_with_constant_columns(graph.step, chunk_steps), wait=wait)
        self.compile_time = self.function.compile_time
        self._sizes = [graph.step.size1_out(i) for i in range(3)]

    @property
    def ready(self) -> bool:
        return self.function.ready

    @property
    def error(self):
        return self.function.error

    def run(self, p, X, W, v, progress=None):
        """As :meth:`~bwim.model.interaction.CrossingGraph.run`: NumPy ``(states, P, M)`` with
        n_steps+1 columns.  Each chunk writes straight into one preallocated array per output
        (CasADi's column-major (r, n) block is NumPy's C-contiguous (n, r)), so nothing is copied
        or joined after the loop; the last chunk is padded by repeating the last step's inputs,
        as :func:`~bwim.model.interaction.run_in_chunks` does."""
        graph, n_chunk = self.graph, self.chunk_steps
        X = np.asarray(X, dtype=float)
        W = np.asarray(W, dtype=float)
        consts, *first = graph.start(p, X[:, 0], W[:, 0], v)
        first = [out.ravel() for out in first]
        consts = np.ascontiguousarray(consts.ravel())
        speed = np.ascontiguousarray(np.asarray(v, dtype=float).ravel())
        n_steps = X.shape[1] - 1
        n_chunks = max(1, -(-n_steps // n_chunk))
        rows = np.minimum(np.arange(1 + n_chunks * n_chunk), n_steps)
        Xt, Wt = X.T[rows], W.T[rows]                     # C-contiguous (rows, n_axles), padded
        outs = [np.empty((rows.size, size)) for size in self._sizes]
        for out, column in zip(outs, first):
            out[0] = column
        for c in range(n_chunks):
            a, b = 1 + c * n_chunk, 1 + (c + 1) * n_chunk
            self.function([outs[0][a - 1], Xt[a:b], Wt[a:b], consts, speed],
                          [out[a:b] for out in outs])
            if progress is not None:
                progress(c + 1, n_chunks)
        return tuple(out[:n_steps + 1].T for out in outs)
