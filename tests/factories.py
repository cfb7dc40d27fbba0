"""Small problem factories shared by the tests (rockit-style: known geometry, no files)."""
from bwim.problem import problem_from_dict


def geometry_problem(bridge, sensors, spacings, speed, sampling_rate=100.0, extra_ident=None):
    """A geometry-only problem (no vehicle model): ``bridge`` (BridgeParameters), sensor positions
    [m], axle spacings [m], speed [m/s]; ``extra_ident`` an ``[identification]`` table."""
    data = {"bridge": {"span": bridge.span, "flexural_rigidity": bridge.flexural_rigidity,
                       "mass_per_length": bridge.mass_per_length,
                       "damping_ratio": bridge.damping_ratio, "elements": bridge.elements},
            "vehicle": {"axle_spacings": list(spacings), "speed": speed},
            "sensors": {"positions": list(sensors)},
            "measurement": {"sampling_rate": sampling_rate}}
    if extra_ident:
        data["identification"] = dict(extra_ident)
    return problem_from_dict(data)


def with_passage(problem, **changes):
    """``problem`` with its one passage changed (``speed``, ``entry_time``, ``vehicle``, ...)."""
    import dataclasses

    (passage,) = problem.passages
    return dataclasses.replace(problem, passages=(dataclasses.replace(passage, **changes),))
