"""The output folder of a command (``--out DIR``) and how the command line writes into it.

* ``--out`` is a folder for every command: an existing file there is refused before any work.
* A rerun into an existing folder **removes** the previous run's outputs of the same command when
  it starts (rerunning into the same folder is the ordinary way to redo a run, so it is not
  refused): a rerun that then fails leaves none of the earlier run's files that could pass for
  its result.  Only the files the command writes (its ``OUTPUTS``) are removed, never an input
  of the run, files of other commands or anything else in the folder.
* Every file is written atomically (:func:`bwim.io.replacing`: a temporary name in the same
  folder, then ``os.replace``), and the files that mark a finished run (``summary.json``, the
  calibration's ``IL.json``) are written last, once every other file is on disk.  If writing
  fails half-way, the outputs of this run written so far are removed again.

Used by the commands of :mod:`bwim.cli` (simulate, identify, calibrate, explain).
"""
from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

from bwim.validation import shorten


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


class OutputFolder:
    """``--out DIR`` of one command run.

    Parameters
    ----------
    out : str or Path
        The folder; created by :meth:`create` (not here: a run refused before its work leaves
        no folder behind).
    outputs : sequence of str
        The file names the command writes there.
    inputs : paths, optional
        The run's input files: never removed, even when one has an output's name.
    """

    def __init__(self, out, outputs, inputs=()):
        self.path = Path(out)
        self.outputs = tuple(outputs)
        if self.path.exists() and not self.path.is_dir():
            raise ValueError(f"--out {shorten(str(self.path))} is a file; --out is a folder (the "
                             f"command writes {', '.join(self.outputs)} into it)")
        self.inputs = [Path(p) for p in inputs if p is not None]
        self.removed = self._remove_outputs(temporaries=True)

    def _remove_outputs(self, temporaries: bool = False) -> list[Path]:
        """Remove the command's outputs found in the folder (and the temporaries an interrupted
        write left), never an input of the run; returns what was removed."""
        if not self.path.is_dir():
            return []
        removed = []
        for name in self.outputs:
            found = [self.path / name]
            if temporaries:
                found += sorted(self.path.glob(f".{name}.*.tmp*"))
            for f in found:
                if f.is_file() and not any(_same_file(f, p) for p in self.inputs):
                    f.unlink()
                    removed.append(f)
        return removed

    def create(self) -> Path:
        """Create the folder (and its parents); an OSError names it if that is not possible."""
        self.path.mkdir(parents=True, exist_ok=True)
        return self.path

    def file(self, name: str) -> Path:
        """The path of output ``name``, one of the command's outputs."""
        if name not in self.outputs:
            raise AssertionError(f"{name} is not one of the outputs {self.outputs}")  # a bug
        return self.path / name

    @contextmanager
    def writing(self):
        """Write the run's files inside this block.  If it fails, every output of the command in
        the folder is removed again (the previous run's were removed at the start, so these are
        this run's): a failed run leaves no partial set of outputs."""
        try:
            yield self
        except BaseException:
            try:
                self._remove_outputs()
            except OSError:
                pass
            raise
