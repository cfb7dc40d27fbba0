"""The compiled backend (generated C called through ctypes) gives the MX graph's record."""
from __future__ import annotations

import dataclasses
from pathlib import Path
import shutil

import numpy as np
import pytest

import bwim
from bwim.model.interaction import simulate_crossing
from factories import with_passage

REFERENCE = Path(__file__).resolve().parents[1] / "problems" / "reference.toml"

needs_cc = pytest.mark.skipif(not any(shutil.which(c) for c in ("cc", "gcc", "clang")),
                              reason="no C compiler on PATH")


@needs_cc
def test_compiled_backend_reproduces_the_casadi_graph(tmp_path, monkeypatch):
    monkeypatch.setenv("BWIM_CACHE", str(tmp_path))
    problem = bwim.load_problem(REFERENCE)
    problem = dataclasses.replace(problem, road=dataclasses.replace(problem.road, profile="ISO-B"))
    compiled = dataclasses.replace(problem, simulation=dataclasses.replace(
        problem.simulation, backend="compiled"))
    a = simulate_crossing(problem)
    b = simulate_crossing(compiled)
    for key in ("axle_forces", "moments", "R", "Y"):
        assert np.abs(a[key] - b[key]).max() <= 1e-12 * np.abs(a[key]).max(), key
    assert list(tmp_path.glob("bwim_chunk_*.so")), "the library is kept in the cache folder"
    # another speed: the same structure, no new compilation
    faster = with_passage(compiled, speed=27.0)
    c = simulate_crossing(faster)
    assert c["build_time"] < 0.5
    assert np.abs(c["moments"] - simulate_crossing(with_passage(problem, speed=27.0))["moments"]).max() \
        <= 1e-12 * np.abs(c["moments"]).max()


def test_unknown_backend_names_the_field():
    problem = bwim.load_problem(REFERENCE)
    with pytest.raises(ValueError, match="simulation.backend"):
        dataclasses.replace(problem.simulation, backend="gpu")
