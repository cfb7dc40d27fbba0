"""The one cache mechanism (bwim.cache): LRU order, bound, counts, the registry, and that the
package's caches are keyed on structure, never on data."""
from __future__ import annotations

import dataclasses
import threading

import pytest

import bwim
import bwim.cache
from bwim.cache import StructureCache
from bwim.estimators import static
from bwim.model import interaction
from bwim.model.bridge import beam_for
from bwim.problem import problem_from_dict

PACKAGE_CACHES = {"beam", "crossing_graph", "crossing_function", "statespace_model",
                  "mhe_window_qp", "static_solver", "fe_influence_lines"}


def small_problem(**changes):
    """A short moving-force crossing of a coarse beam (quick to build)."""
    data = {"bridge": {"span": 20.0, "flexural_rigidity": 5.0e10, "mass_per_length": 1.0e4,
                       "elements": 6},
            "vehicle": {"speed": 25.0},
            "forces": [{"offset": 0.0, "static": 1.0e5}, {"offset": 4.0, "static": 1.5e5}],
            "sensors": {"positions": [10.0]},
            "measurement": {"sampling_rate": 200.0, "noise_level": 0.0}}
    for section, values in changes.items():
        data[section] = {**data[section], **values}
    return problem_from_dict(data)


def private(maxsize):
    return StructureCache("test", maxsize, register=False)


# ----------------------------------------------------------------------------- the mechanism
def test_the_least_recently_used_entry_is_dropped_first():
    c = private(2)
    c.get_or_build("a", lambda: 1)
    c.get_or_build("b", lambda: 2)
    c.get_or_build("a", lambda: pytest.fail("a is cached"))   # a is now the most recent
    c.get_or_build("c", lambda: 3)                            # drops b, not a
    assert "a" in c and "c" in c and "b" not in c


def test_a_cache_never_holds_more_than_maxsize_entries():
    c = private(3)
    for i in range(10):
        c.get_or_build(i, lambda i=i: i)
        assert len(c) <= 3
    assert [k for k in range(10) if k in c] == [7, 8, 9]
    c.maxsize = 1                  # a lowered bound applies at the next insertion
    c.get_or_build("x", lambda: 0)
    assert len(c) == 1 and "x" in c


def test_info_counts_hits_misses_and_size():
    c = private(4)
    assert c.get_or_build("k", lambda: "built") == "built"
    assert c.lookup("k", lambda: "again") == ("built", True)
    assert c.lookup("j", lambda: "other") == ("other", False)
    assert "k" in c                # a membership test is neither a hit nor a miss
    assert c.info() == bwim.cache.CacheInfo(hits=1, misses=2, size=2, maxsize=4)
    c.clear()
    assert c.info() == bwim.cache.CacheInfo(hits=0, misses=0, size=0, maxsize=4)


def test_a_failed_build_stores_nothing():
    c = private(2)

    def fails():
        raise RuntimeError("no")

    with pytest.raises(RuntimeError):
        c.get_or_build("k", fails)
    assert "k" not in c and c.info().misses == 1
    assert c.get_or_build("k", lambda: 5) == 5


def test_threads_that_miss_the_same_key_together_get_one_entry():
    c = private(2)
    meet = threading.Barrier(2)
    got = []

    def build():
        meet.wait(timeout=10)      # both threads are inside the build at once
        return object()

    threads = [threading.Thread(target=lambda: got.append(c.get_or_build("k", build)))
               for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 2 and got[0] is got[1] and len(c) == 1


def test_bad_names_and_sizes_and_a_second_cache_of_a_registered_name_are_rejected():
    with pytest.raises(ValueError, match="maxsize"):
        StructureCache("t", 0, register=False)
    with pytest.raises(ValueError, match="maxsize"):
        StructureCache("t", 2.5, register=False)
    with pytest.raises(ValueError, match="name"):
        StructureCache("", 2, register=False)
    with pytest.raises(ValueError, match="'beam' is already registered"):
        StructureCache("beam", 2)
    with pytest.raises(ValueError, match="no cache named 'beams'.*beam"):
        bwim.cache.get("beams")


# ----------------------------------------------------------------------------- the registry
def test_every_package_cache_is_registered():
    assert PACKAGE_CACHES <= set(bwim.cache.info())
    assert bwim.cache.get("crossing_graph") is interaction.GRAPH_CACHE
    assert bwim.cache.get("static_solver") is static.SOLVER_CACHE


def test_clear_empties_every_registered_cache():
    p = small_problem()
    record = bwim.simulate(p)
    static.identify_static(p, record)
    interaction.crossing_graph(p, interaction.crossing_grid(p, beam_for(p.bridge))).crossing_function(5)
    filled = {name for name, i in bwim.cache.info().items() if i.size}
    assert {"beam", "crossing_graph", "crossing_function", "static_solver", "fe_influence_lines"} <= filled
    bwim.cache.clear()
    assert all(i.size == 0 and i.hits == 0 and i.misses == 0 for i in bwim.cache.info().values())


# ----------------------------------------------------------------------------- structure keys
def graph_counts():
    i = bwim.cache.info()["crossing_graph"]
    return i.hits, i.misses


def test_a_second_simulation_of_one_structure_is_a_hit_and_another_structure_a_miss():
    bwim.cache.clear()
    bwim.simulate(small_problem())
    assert graph_counts() == (0, 1)
    bwim.simulate(small_problem())
    assert graph_counts() == (1, 1)
    bwim.simulate(small_problem(sensors={"positions": [8.0]}))        # sensors: structure
    assert graph_counts() == (1, 2)
    bwim.simulate(small_problem(bridge={"elements": 8}))              # element count: structure
    assert graph_counts() == (1, 3)


def test_problems_that_differ_only_in_stiffness_or_noise_share_the_built_graph():
    bwim.cache.clear()
    base = small_problem()
    bwim.simulate(base)
    stiffer = dataclasses.replace(base, bridge=dataclasses.replace(base.bridge, flexural_rigidity=4.0e10))
    bwim.simulate(stiffer)                                            # EI is an input of the graph
    bwim.simulate(small_problem(measurement={"noise_level": 0.02, "noise_seed": 3}))
    assert graph_counts() == (2, 1)
    assert bwim.cache.info()["beam"].size == 2                        # the beam itself depends on EI


def test_records_that_differ_only_in_noise_share_the_static_solver():
    bwim.cache.clear()
    clean = small_problem()
    noisy = small_problem(measurement={"noise_level": 0.02, "noise_seed": 3})
    first = static.identify_static(clean, bwim.simulate(clean))
    second = static.identify_static(noisy, bwim.simulate(noisy))
    assert not first.info["solver_cached"] and second.info["solver_cached"]
    assert bwim.cache.info()["static_solver"] == bwim.cache.CacheInfo(hits=1, misses=1, size=1, maxsize=16)
