"""The compiled backend (generated C called through ctypes) gives the MX graph's record."""
from __future__ import annotations

import dataclasses
from pathlib import Path
import shutil

import numpy as np
import pytest

import bwim
from bwim.model import compiled as compiled_module
from bwim.model import interaction
from bwim.model.interaction import BackendNote, simulate_crossing
from factories import with_passage

REFERENCE = Path(__file__).resolve().parents[1] / "problems" / "reference.toml"

needs_cc = pytest.mark.skipif(not any(shutil.which(c) for c in ("cc", "gcc", "clang")),
                              reason="no C compiler on PATH")


@needs_cc
def test_compiled_backend_reproduces_the_casadi_graph(tmp_path, monkeypatch):
    monkeypatch.setenv("BWIM_CACHE", str(tmp_path))
    interaction.GRAPH_CACHE.clear()      # a graph built by an earlier test keeps its own library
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


def _fresh(backend="auto", sensor=7.5):
    """A short crossing of a structure no other test builds (its own sensor position), so its
    graph and library are made here."""
    problem = bwim.load_problem(REFERENCE)
    problem = dataclasses.replace(
        problem, sensor_positions=(sensor, 15.0),
        bridge=dataclasses.replace(problem.bridge, elements=10),
        simulation=dataclasses.replace(problem.simulation, backend=backend),
        measurement=dataclasses.replace(problem.measurement, sampling_rate=500.0))
    return with_passage(problem, speed=30.0)


def test_default_backend_is_auto():
    assert bwim.load_problem(REFERENCE).simulation.backend == "auto"


@needs_cc
def test_auto_runs_the_mx_graph_while_the_library_compiles_then_compiled(tmp_path, monkeypatch):
    monkeypatch.setenv("BWIM_CACHE", str(tmp_path))
    problem = _fresh(sensor=7.3)
    first = bwim.simulate(problem)
    assert first.info["backend"] == "casadi"          # nothing on disk yet: no wait for the compiler
    graph = interaction.crossing_graph(problem, interaction.crossing_grid(
        problem, interaction.beam_for(problem.bridge)))
    graph.compiled().function.wait()
    second = bwim.simulate(problem)
    assert second.info["backend"] == "compiled"
    assert np.abs(second.moments - first.moments).max() <= 1e-12 * np.abs(first.moments).max()
    assert np.array_equal(second.info["static_peak_moments"], first.info["static_peak_moments"])
    # renamed into place: one library, no partial file, lock or compiler log left
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [".so"]


@needs_cc
def test_a_library_on_disk_is_used_at_once_by_a_new_graph(tmp_path, monkeypatch):
    monkeypatch.setenv("BWIM_CACHE", str(tmp_path))
    problem = _fresh(sensor=7.1)
    reference = simulate_crossing(dataclasses.replace(problem, simulation=dataclasses.replace(
        problem.simulation, backend="compiled")))
    interaction.GRAPH_CACHE.clear()                   # a new process: the library is on disk
    again = simulate_crossing(problem)
    assert again["backend"] == "compiled"
    assert np.array_equal(again["moments"], reference["moments"])


@needs_cc
def test_two_writers_of_one_library_leave_one_loadable_file(tmp_path, monkeypatch):
    monkeypatch.setenv("BWIM_CACHE", str(tmp_path))
    problem = _fresh(sensor=6.9)
    graph = interaction.crossing_graph(problem, interaction.crossing_grid(
        problem, interaction.beam_for(problem.bridge)))
    fun = compiled_module._with_constant_columns(graph.step, interaction.CHUNK_STEPS)
    background = compiled_module.CompiledFunction(fun, wait=False)    # takes the lock
    assert not background.ready
    # a second process that does not wait on the lock compiles the same library at the same time
    foreground = compiled_module.CompiledFunction(fun, wait=True)
    background.wait()
    assert background.ready and foreground.ready and background.library == foreground.library
    assert [p.name for p in tmp_path.iterdir()] == [background.library.name]


def test_cache_folder_honours_bwim_cache_then_xdg_cache_home(tmp_path, monkeypatch):
    monkeypatch.setenv("BWIM_CACHE", str(tmp_path / "mine"))
    assert compiled_module.cache_folder() == tmp_path / "mine"
    monkeypatch.delenv("BWIM_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compiled_module.cache_folder() == tmp_path / "xdg" / "bwim"
    assert (tmp_path / "xdg" / "bwim").is_dir()


def test_without_a_c_compiler_auto_runs_the_mx_graph_with_a_one_line_note(tmp_path, monkeypatch):
    monkeypatch.setenv("BWIM_CACHE", str(tmp_path))
    monkeypatch.setenv("PATH", str(tmp_path))          # no cc, gcc or clang
    monkeypatch.delenv("CC", raising=False)
    problem = _fresh(sensor=6.7)
    with pytest.warns(BackendNote, match="no C compiler") as caught:
        record = bwim.simulate(problem)
    assert record.info["backend"] == "casadi"
    assert len(caught) == 1 and "\n" not in str(caught[0].message)
    with pytest.raises(RuntimeError, match="needs a C compiler"):
        bwim.simulate(_fresh(backend="compiled", sensor=6.7))
    assert list(tmp_path.iterdir()) == []


def test_a_failing_compiler_leaves_auto_on_the_mx_graph_and_compiled_names_it(tmp_path, monkeypatch):
    monkeypatch.setenv("BWIM_CACHE", str(tmp_path / "cache"))
    fake = tmp_path / "cc"
    fake.write_text("#!/bin/sh\necho 'fake compiler: no' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    problem = _fresh(sensor=6.5)
    assert bwim.simulate(problem).info["backend"] == "casadi"
    graph = interaction.crossing_graph(problem, interaction.crossing_grid(
        problem, interaction.beam_for(problem.bridge)))
    with pytest.raises(RuntimeError, match="fake compiler: no"):
        graph.compiled().function.wait()
    with pytest.warns(BackendNote, match="C compiler failed"):
        assert bwim.simulate(problem).info["backend"] == "casadi"
    assert not list((tmp_path / "cache").glob("*.so"))
