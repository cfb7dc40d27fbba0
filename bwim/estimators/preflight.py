"""What a method's settings are checked for before any record is read or any solve starts.

Every path that identifies (``bwim.identify``, ``bwim identify``, a study before its first
scenario) calls :func:`check_method`: Method I's bounds and B against the problem's axles and
sensors, a file of influence lines, and the solver with its options, built on a tiny problem (an
unknown ``qpsol`` or solver option is refused by CasADi when a solver is built, with a traceback and
a page of suggestions, not when it solves); the MHE's QP solver and its options likewise.  Errors
are ValueErrors of one line naming the setting and the value.
"""
from __future__ import annotations

import re

from bwim.validation import shorten


def one_line(exc: BaseException, limit: int = 300) -> str:
    """One line of an error: CasADi's last located message (".../file.cpp:123: what") without its
    location and its list of suggestions, or the first line."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    located = [m.group(1) for ln in lines if (m := re.match(r"^\.\.\./\S+?:\d+: (.*)$", ln))]
    text = located[-1] if located else (lines[0] if lines else type(exc).__name__)
    return shorten(text, limit)


def check_method(method: str, settings, problem) -> None:
    """Refuse ``settings`` of ``method`` that cannot work for ``problem``, before any record."""
    import casadi as ca

    if method == "static":
        from bwim.estimators import static

        static.check_settings(problem, settings)
        try:
            static.build_solver(2, len(problem.sensor_positions), problem.n_axles, settings.solver,
                                settings.qpsol, settings.solver_options)
        except RuntimeError as exc:
            raise ValueError(f"identification.solver_options = {shorten(str(settings.solver_options))} "
                             f"({settings.solver}): {one_line(exc)}") from None
    elif method == "lfm":
        from bwim.estimators.lfm.likelihood import LFMStructure

        if settings.hyperparameters is None and not ca.has_nlpsol("ipopt"):
            raise ValueError("identification.lfm_hyperparameters: none given and Ipopt, which fits them, "
                             "is not available in this CasADi build")
        if settings.hyperparameters is not None and problem is not None:
            st = LFMStructure(tuple(settings.components), problem.n_axles, len(problem.sensor_positions),
                              settings.sharing == "shared", settings.sharing == "coupled")
            if settings.sharing == "delayed":       # the count does not depend on the delays' values
                from bwim.estimators.lfm.estimator import road_components

                st = LFMStructure(st.kinds, st.n_axles, st.n_sensors, False, False, (0.0,) * st.n_axles,
                                  road_components(settings))
            if len(settings.hyperparameters) != st.n_theta:
                raise ValueError(f"identification.lfm_hyperparameters: {st.n_theta} values needed "
                                 f"({', '.join(st.names())}), got {len(settings.hyperparameters)}")
    elif method == "mhe":
        from bwim.estimators.mhe import tuned_solver_options

        name = settings.solver
        plugin = "osqp" if name == "direct" else name          # direct's bounded windows: OSQP
        if not (ca.has_nlpsol(name) if name == "ipopt" else ca.has_conic(plugin)):
            raise ValueError(f"identification.mhe_solver: {name!r} is not available in this CasADi build")
        if settings.solver_options and name in ("osqp", "ipopt", "direct"):
            # a one-variable problem of the same plugin (hpipm needs its stage structure, and
            # qpOASES prints a banner, so their options are checked when the windows are built)
            opts = tuned_solver_options(name, settings.solver_options)
            x = ca.MX.sym("x")
            try:
                if name == "ipopt":
                    ca.nlpsol("bwim_check", "ipopt", {"x": x, "f": x * x}, opts)
                else:
                    ca.conic("bwim_check", plugin, {"h": ca.Sparsity.dense(1, 1), "a": ca.Sparsity(0, 1)}, opts)
            except RuntimeError as exc:
                raise ValueError(f"identification.mhe_solver_options = {shorten(str(settings.solver_options))} "
                                 f"({name}): {one_line(exc)}") from None
