"""``bwim explain``: the optimisation problem an estimator builds, as text and as a spy plot
(:func:`bwim.plots.plot_sparsity`).

For teaching: what the decision variables are and how many, which terms make the objective, the
constraints and bounds, the solver and its options, and the sparsity of the constraint Jacobian
and of the Hessian of the Lagrangian.

* ``static`` (Method I, Eqs. 3.57-3.59): the CasADi ``nlpsol`` that
  :func:`bwim.estimators.static.build_solver` builds for the record (the cached object the
  estimator itself solves); the sizes and the sparsity patterns are read from it (its oracle
  ``(x, p) -> (f, g)`` and its ``nlp_hess_l``), not re-derived.
* ``dp`` / ``dp-usc`` (Method II, Eqs. 3.72-3.85): the regularised least-squares problem the
  dynamic programme solves, over the stages :func:`bwim.model.statespace.record_stages` builds for
  the record from the state-space model (:func:`bwim.model.statespace.model_for_problem`): the loads of
  the axles on the span at each sample and the bridge states, tied by the model's equations; shown
  in its sparse form (states as variables, a banded KKT system) and in its condensed form (states
  eliminated: the dense stacked system ``Z = Phi P``).  DP solves it without forming either.
* ``mhe``: the window QP the estimator builds once and solves window after window (its own
  :class:`bwim.estimators.mhe.WindowQP`, from the estimator's cache,
  :func:`bwim.estimators.mhe.window_qp`, for the structure the estimate reports): blocks of
  variables and parameters, and the sparsity of its Hessian and constraint matrix.
* ``lfm``: the latent force model's augmented state-space model (bridge, static weights,
  dynamic-load states; the sparsity of ``A_j`` and ``C_j``) and its hyperparameter NLP (the
  prediction-error likelihood under bounds).

The options are the estimator's (:func:`bwim.estimators.settings.settings_for`): the problem's
``[identification]`` table and the options given, an option the method does not take refused
before anything is simulated or built.

The record is the measurements file if given, else the problem simulated (vehicle or forces), else
the problem's time grid over the crossing (geometry-only problems: sizes need no data).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

PATTERN_ROWS, PATTERN_COLS = 24, 64
"""Size of the text rendering of a sparsity pattern (larger matrices are shown downsampled)."""


# ====================================================================== patterns
@dataclass
class Pattern:
    """A sparsity pattern: ``shape``, ``nnz`` and either the nonzeros (``rows``, ``cols``) or
    dense ``blocks`` (r0, r1, c0, c1) whose union it is (for patterns too large to list)."""

    name: str
    shape: tuple[int, int]
    nnz: int
    rows: np.ndarray | None = None
    cols: np.ndarray | None = None
    blocks: list | None = None
    note: str = ""

    @classmethod
    def from_casadi(cls, name, sp, note=""):
        r, c = sp.get_triplet()
        return cls(name, (sp.size1(), sp.size2()), sp.nnz(), np.asarray(r, int), np.asarray(c, int), note=note)

    @property
    def density(self) -> float:
        n = self.shape[0] * self.shape[1]
        return self.nnz / n if n else 0.0

    def occupancy(self, nr: int, nc: int) -> np.ndarray:
        """(min(nr, rows), min(nc, cols)) booleans: a cell is True if it holds a nonzero."""
        m, n = self.shape
        nr, nc = max(1, min(nr, m)), max(1, min(nc, n))
        occ = np.zeros((nr, nc), dtype=bool)
        if m == 0 or n == 0:
            return occ
        if self.rows is not None:
            occ[(self.rows * nr) // m, (self.cols * nc) // n] = True
        for r0, r1, c0, c1 in self.blocks or []:
            if r1 > r0 and c1 > c0:
                occ[(r0 * nr) // m:((r1 - 1) * nr) // m + 1, (c0 * nc) // n:((c1 - 1) * nc) // n + 1] = True
        return occ

    def text(self, nr: int = PATTERN_ROWS, nc: int = PATTERN_COLS) -> str:
        m, n = self.shape
        if m == 0 or n == 0:
            return "    (empty)"
        occ = self.occupancy(nr, nc)
        scale = "" if occ.shape == (m, n) else f"    (downsampled: a character is a {m / occ.shape[0]:.3g} x {n / occ.shape[1]:.3g} cell)\n"
        return scale + "\n".join("    " + "".join("*" if v else "." for v in row) for row in occ)


@dataclass
class Explanation:
    """The problem an estimator solves, as :func:`format_text` prints it.

    ``variables``, ``parameters``, ``objective`` and ``constraints`` are lists of dicts with at
    least ``name``, ``size`` and ``meaning``; ``patterns`` the sparsity patterns (Jacobian of the
    constraints, Hessian of the Lagrangian, ...); ``solver`` and ``options`` what solves it.
    """

    method: str
    title: str
    record: str
    variables: list = field(default_factory=list)
    parameters: list = field(default_factory=list)
    objective: list = field(default_factory=list)
    constraints: list = field(default_factory=list)
    solver: str = ""
    options: dict = field(default_factory=dict)
    patterns: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    @property
    def n_variables(self) -> int:
        return int(sum(v["size"] for v in self.variables))

    def sizes(self) -> dict:
        """{block name: size} of the decision variables."""
        return {v["name"]: int(v["size"]) for v in self.variables}

    def pattern(self, name) -> Pattern:
        for p in self.patterns:
            if p.name == name:
                return p
        raise KeyError(name)

    def __str__(self) -> str:
        return format_text(self)


def _fmt_options(opts: dict, indent: str = "    ") -> list[str]:
    # Ipopt's own options as CasADi users write them, "ipopt.tol" (the estimators hold them nested)
    opts = {**{k: v for k, v in opts.items() if k != "ipopt" or not isinstance(v, dict)},
            **({f"ipopt.{k}": v for k, v in opts["ipopt"].items()} if isinstance(opts.get("ipopt"), dict) else {})}
    out = []
    for k in sorted(opts):
        v = opts[k]
        if isinstance(v, dict):
            out.append(f"{indent}{k}:")
            out += _fmt_options(v, indent + "  ")
        else:
            out.append(f"{indent}{k} = {v!r}")
    return out


def format_text(ex: Explanation) -> str:
    """The explanation as plain text."""
    lines = [ex.title, f"record: {ex.record}", ""]

    def table(title, items):
        lines.append(title)
        if not items:
            lines.append("    (none)")
        w = max([len(str(i["name"])) for i in items] + [4])
        for i in items:
            lines.append(f"    {str(i['name']):<{w}}  {int(i['size']):>9}  {i['meaning']}")
        lines.append("")

    table(f"Decision variables ({ex.n_variables} in all)", ex.variables)
    if ex.parameters:
        table("Parameters (data, not unknowns)", ex.parameters)
    table("Objective terms", ex.objective)
    table("Constraints and bounds", ex.constraints)
    lines.append(f"Solver: {ex.solver}")
    lines += _fmt_options(ex.options)
    lines.append("")
    for p in ex.patterns:
        lines.append(f"Sparsity of {p.name}: {p.shape[0]} x {p.shape[1]}, {p.nnz} nonzeros "
                     f"({100 * p.density:.3g} % dense){'; ' + p.note if p.note else ''}")
        lines.append(p.text())
        lines.append("")
    for n in ex.notes:
        lines.append(f"Note: {n}")
    return "\n".join(lines).rstrip() + "\n"


# ====================================================================== the record
def record_for(problem, measurements=None):
    """The record to size the problem on: the file, the problem simulated, or its time grid."""
    from bwim.record import Record

    if measurements is not None:
        from bwim.io import read_measurements

        return read_measurements(measurements, problem), f"measurements file {measurements}"
    if problem.crosses != "geometry":
        from bwim import api

        rec = api.simulate(problem)
        how = "the problem simulated"
    else:
        fs = problem.measurement.sampling_rate
        t0, t1 = problem.time_on_bridge
        t = t0 + np.arange(int(np.ceil((t1 - t0) * fs)) + 1) / fs
        rec = Record(t=t, measured_moments=np.zeros((t.size, len(problem.sensor_positions))),
                     sensor_positions=np.asarray(problem.sensor_positions))
        how = "the problem's time grid over the crossing (no data: sizes only)"
    return rec, how


def _record_text(record, how, problem) -> str:
    return (f"{how}: {record.n_samples} samples at {record.sampling_rate:.4g} Hz, "
            f"{record.n_sensors} sensor(s), {problem.n_axles} axle(s)")


# ====================================================================== generic CasADi solvers
def describe_casadi_solver(fn) -> tuple[list[Pattern], dict]:
    """Sparsity patterns and sizes of a built CasADi ``nlpsol`` or ``conic``/``qpsol``."""
    if fn.is_a("Nlpsol"):
        oracle = fn.oracle()
        nx, ng, npar = oracle.size1_in(0), oracle.size1_out(1), oracle.size1_in(1)
        jac = oracle.sparsity_jac(0, 1)
        if fn.has_function("nlp_hess_l"):
            hs = fn.get_function("nlp_hess_l").sparsity_out(0)
            up = hs.is_triu() and not hs.is_diag()
            note = "upper triangle, as the solver stores it" if up else "as the solver stores it"
        else:
            import casadi as ca

            x, p, lam = ca.MX.sym("x", nx), ca.MX.sym("p", npar), ca.MX.sym("lam", ng)
            f, g = oracle(x, p)
            hs = ca.hessian(f + ca.dot(lam, g), x)[0].sparsity()
            note = "from the oracle"
        pats = [Pattern.from_casadi("Jacobian of the constraints g", jac),
                Pattern.from_casadi("Hessian of the Lagrangian", hs, note)]
        return pats, {"x": nx, "g": ng, "p": npar}
    if fn.is_a("Conic"):
        h, a = fn.sparsity_in("h"), fn.sparsity_in("a")
        return ([Pattern.from_casadi("constraint matrix A", a), Pattern.from_casadi("Hessian H", h)],
                {"x": h.size1(), "g": a.size1()})
    raise ValueError(f"explain: {fn.name()} is neither an nlpsol nor a conic ({fn.class_name()})")


# ====================================================================== Method I
def explain_static(problem, record, how="record", settings=None) -> Explanation:
    """The Method I NLP (Eq. 3.58) as the estimator builds it for ``record`` with ``settings``
    (:class:`~bwim.estimators.settings.StaticSettings`, default the problem's)."""
    from bwim.estimators import static
    from bwim.estimators.settings import resolve

    settings = resolve("static", problem, settings)
    solver = settings.solver
    data = static.prepare(problem, record, settings)
    nt, k, n = data.influence_matrix.shape
    fn, _, cached = static.build_solver(nt, k, n, solver, settings.qpsol, settings.solver_options)
    pats, sizes = describe_casadi_solver(fn)
    z = data.measured.ravel()
    a_max = float(np.max(np.abs(data.influence_matrix)))
    z_max = float(np.max(np.abs(z)))
    s = z_max / a_max if z_max > 0 else 1.0
    m = nt * k
    ex = Explanation(
        method="static",
        title=f"bwim explain: Method I, constant axle weights from influence lines (Eqs. 3.57-3.59), "
              f"{problem.source.name if problem.source else 'problem'}",
        record=_record_text(record, how, problem),
        variables=[{"name": "y", "size": sizes["x"],
                    "meaning": f"scaled axle weights y_i = N_i / s, one an axle (s = {s:.4g} N: the load "
                               f"that explains the peak moment)"}],
        parameters=[
            {"name": "Z", "size": m, "meaning": f"measured moments Z_t at {k} sensors x {nt} samples [N m]"},
            {"name": "A", "size": m * n, "meaning": f"influence matrix A(t)[j, i] = IL_j(x_i(t)) [m] (Eq. 3.57), "
                                                    f"{m} x {n}, from {data.influence_source}"},
            {"name": "B", "size": k * k, "meaning": "weight matrix of Eq. 3.58 (identity by default)"},
            {"name": "s, c", "size": 2, "meaning": "variable scale s [N] and objective scale c = sum Z^T B Z"},
        ],
        objective=[{"name": "E(N)/c", "size": m,
                    "meaning": f"sum over {nt} samples of (Z_t - A(t) N)^T B (Z_t - A(t) N), {k} residuals a "
                               f"sample (Eq. 3.58), divided by c"}],
        constraints=[{"name": "g", "size": sizes["g"], "meaning": "no general constraints"},
                     {"name": "bounds", "size": sizes["x"],
                      "meaning": f"{data.lower.min():g} <= N_i <= {data.upper.max():g} N "
                                 f"(identification.weight_cap), i.e. lbx = lower/s, ubx = upper/s"}],
        solver=f"casadi.nlpsol {fn.name()!r}, plugin {solver} ({fn.class_name()}); "
               f"{'taken from the estimator cache' if cached else 'built now and cached for the estimator'}",
        options=static.solver_options(solver, settings.qpsol, settings.solver_options),
        patterns=pats,
        notes=[f"a convex QP: the Hessian {2 * s * s:.3g} A^T B A / c is constant and dense ({n} x {n}); "
               "Ipopt is told so (hessian_constant) and converges in a few iterations",
               f"the solver is built once per (samples {nt}, sensors {k}, axles {n}, solver) and reused "
               "for every record of that length: the data are parameters"])
    ex.solver_function = fn
    return ex


# ====================================================================== Method II (DP)
def explain_dp(problem, record, how="record", usc=True, settings=None) -> Explanation:
    """The regularised least-squares problem DP (and DP+USC) solves for ``record`` with
    ``settings`` (:class:`~bwim.estimators.settings.DPSettings`, default the problem's)."""
    from bwim.estimators import method_two
    from bwim.estimators.settings import resolve

    settings = resolve("dp-usc" if usc else "dp", problem, settings)
    rm = method_two.record_model(problem, record, settings)   # the estimator's own model and stages
    stages, h = rm.stages, rm.h
    lam, modes = settings.regularization, settings.modes
    static_correction, load_position = settings.static_correction, settings.load_position
    N, k, ns, a = stages.n_stages, stages.n_outputs, stages.n_states, stages.n_axles
    act = stages.active
    n_loads = int(act.sum())
    per_axle = act.sum(axis=0)
    nnz_F = int(np.count_nonzero(stages.F))
    nnz_Q = int(np.count_nonzero(stages.Q))
    # sparse form: w = [X_1..X_N, P], equality constraints X_{j+1} - F X_j - G_j P_j = 0
    rows_c = N * ns
    jac_blocks, nnz_jac = [], 0
    col_p = np.cumsum(np.concatenate([[0], act.sum(axis=1)]))   # first load column of stage j
    for j in range(N):
        r0 = j * ns
        jac_blocks.append((r0, r0 + ns, r0, r0 + ns))                              # I on X_{j+1}
        nnz_jac += ns
        if j > 0:
            jac_blocks.append((r0, r0 + ns, r0 - ns, r0))                         # -F on X_j
            nnz_jac += nnz_F
        idx = np.flatnonzero(act[j])
        if idx.size:
            c0 = N * ns + col_p[j]
            jac_blocks.append((r0, r0 + ns, c0, c0 + idx.size))                   # -G_j on P_j
            nnz_jac += int(np.count_nonzero(stages.G[j][:, idx]))
    n_w = N * ns + n_loads
    # Hessian of the Lagrangian (the constraints are linear): Q^T Q on X_j, D_j^T D_j + rho I on P_j,
    # Q^T D_j between them; listed entry by entry (it is small)
    qtq = np.argwhere(stages.Q.T @ stages.Q != 0)
    hr, hc = [], []
    for j in range(N):
        idx = np.flatnonzero(act[j])
        x0 = (j - 1) * ns                           # X_j (j >= 1) enters residual j
        if j > 0:
            hr.append(x0 + qtq[:, 0])
            hc.append(x0 + qtq[:, 1])
        if idx.size:
            c0 = N * ns + col_p[j]
            pp = np.arange(idx.size)
            hr.append(np.repeat(c0 + pp, idx.size))
            hc.append(np.tile(c0 + pp, idx.size))
            if j > 0:
                qd = np.argwhere(stages.Q.T @ stages.D[j][:, idx] != 0)
                hr += [x0 + qd[:, 0], c0 + qd[:, 1]]
                hc += [c0 + qd[:, 1], x0 + qd[:, 0]]
    hr = np.concatenate(hr) if hr else np.zeros(0, int)
    hc = np.concatenate(hc) if hc else np.zeros(0, int)
    # condensed form: Phi (N k x n_loads), block (j, l) = Q F^(j-1-l) G_l (j > l), D_l (j = l)
    phi_blocks, nnz_phi = [], 0
    for l in range(N):
        idx = np.flatnonzero(act[l])
        if not idx.size:
            continue
        c0 = col_p[l]
        nd = int(np.count_nonzero(stages.D[l][:, idx]))
        if nd:
            phi_blocks.append((l * k, (l + 1) * k, c0, c0 + idx.size))
        phi_blocks.append(((l + 1) * k, N * k, c0, c0 + idx.size))
        nnz_phi += nd + k * idx.size * (N - 1 - l)
    usc_txt = ("Pref_j = the static component P_s (each axle's time average, Figure 3.7): only the "
               "dynamic part is regularised" if usc else "Pref_j = 0 (zeroth-order Tikhonov, Eq. 3.73)")
    lam_txt = (f"lambda by {lam} over a grid of {len(settings.lambda_grid)} values"
               if isinstance(lam, str) else f"lambda = {lam:g}")
    model_txt = "all FE DOFs" if int(modes) == 0 else f"the first {int(modes)} modes"
    ex = Explanation(
        method="dp-usc" if usc else "dp",
        title=f"bwim explain: Method II, time-varying axle loads by Tikhonov regularisation and dynamic "
              f"programming{' with USC' if usc else ''} (Eqs. 3.72-3.85), "
              f"{problem.source.name if problem.source else 'problem'}",
        record=_record_text(record, how, problem),
        variables=[
            {"name": "P", "size": n_loads,
             "meaning": f"loads P_j[i] of the axles on the span, per sample: {N} samples x {a} axle(s), "
                        f"{', '.join(f'axle {i + 1}: {c}' for i, c in enumerate(per_axle))} (inactive loads "
                        f"are not unknowns)"},
            {"name": "X", "size": N * ns,
             "meaning": f"bridge states X_1..X_{N}, {ns} each ({model_txt}, scaled; X_0 = 0, the bridge at "
                        f"rest); eliminated by the recursion"},
        ],
        objective=[
            {"name": "misfit", "size": N * k,
             "meaning": f"sum_j ||Z_j - Q X_j - D_j P_j||^2 over {N} samples x {k} sensors (Eqs. 3.74, 3.76)"},
            {"name": "penalty", "size": n_loads,
             "meaning": f"rho ||P_j - Pref_j||^2, rho = lambda k g^2 ({lam_txt}); {usc_txt}"},
        ],
        constraints=[
            {"name": "dynamics", "size": rows_c,
             "meaning": f"X_(j+1) = F X_j + G_j P_j (Eqs. 3.62-3.68): {N} x {ns} equalities, F = exp(K* h)"},
            {"name": "bounds", "size": 0, "meaning": "none (DP cannot impose bounds; the MHE can)"},
        ],
        solver="dp-riccati: backward Riccati recursion for R_j, S_j with Cholesky solves of H_j "
               "(a_j x a_j a stage, Eq. 3.82), forward sweep P_j = K_j X_j + k_j (Eq. 3.83); "
               f"O(N n^3) = {N} x {ns}^3",
        options={"regularization": lam, "modes": int(modes), "static_correction": bool(static_correction),
                 "load_position": load_position, "usc": bool(usc),
                 **({"usc_tolerance": settings.usc_tolerance} if usc else {})},
        patterns=[
            Pattern("Jacobian of the dynamics constraints", (rows_c, n_w), nnz_jac, blocks=jac_blocks,
                    note="sparse form, variables [X_1..X_N, P]: banded in time"),
            Pattern("Hessian of the Lagrangian", (n_w, n_w), int(hr.size), rows=hr, cols=hc,
                    note="sparse form: block diagonal in time (Q^T Q, D^T D + rho I, Q^T D)"),
            Pattern("condensed system Phi (Z = Phi P)", (N * k, n_loads), nnz_phi, blocks=phi_blocks,
                    note="states eliminated: dense block lower triangular (causal)"),
        ],
        notes=[f"the same stages as the estimator: model_for_problem(h = {h:g} s, modes = {int(modes)}) and "
               f"record_stages(load_position = {load_position!r})",
               f"F has {nnz_F} nonzeros, Q {nnz_Q}; the normal equations of the condensed form would be a "
               f"dense {n_loads} x {n_loads} matrix, which DP never forms"])
    ex.stages = stages
    return ex


# ====================================================================== MHE
def explain_mhe(problem, record, how="record", settings=None) -> Explanation:
    """The window QP the moving-horizon estimator builds and solves for ``record`` with
    ``settings`` (:class:`~bwim.estimators.settings.MHESettings`, default the problem's): its blocks
    of variables and parameters, and the sparsity of its Hessian and constraint matrix, read from
    the estimator's own problem (:func:`bwim.estimators.mhe.window_qp` for the structure
    ``Estimate.horizon`` reports, :class:`bwim.estimators.mhe.WindowQP`)."""
    from bwim.estimators.mhe import identify_mhe, window_qp

    est = identify_mhe(problem, record, settings)
    info = est.info
    # the window problem the estimator built and solved: its cache holds it under the structure
    qp, _ = window_qp(est.horizon.structure)
    ex = Explanation(method="mhe",
                     title=f"bwim explain: moving-horizon estimation, the problem of one window "
                           f"({info.get('window', '?')} samples, {info.get('formulation', '')} form), "
                           f"{problem.source.name if problem.source else 'problem'}",
                     record=_record_text(record, how, problem), solver=f"{est.solver} (one solve a window, "
                     f"{info.get('windows', '?')} windows, warm started)",
                     options={k: v for k, v in info.items()
                              if k in ("lambda", "lambda_selection", "window", "step", "solver", "formulation",
                                       "arrival_cost", "load_bounds_N", "rate_penalty", "mhe_regularization")})
    meaning = {"P": "loads of the window's samples x axles (scaled)",
               "c": "static component of each axle (USC carried into the horizon)",
               "e": "deviation of the window's first state from the arrival-cost prior",
               "stages": "per sample: state, static component, previous load, loads",
               "terminal": "state after the window's last sample",
               "residuals": "moment residuals r = Z - Q X - D P as variables (diagonal Hessian)"}
    for name, blk in sorted(qp.layout_x.items(), key=lambda kv: kv[1][0]):
        lo, hi = blk[0], blk[1]
        if hi > lo:
            ex.variables.append({"name": name, "size": hi - lo, "meaning": meaning.get(name, "block")})
    layout = getattr(qp, "layout", None)
    for name, blk in sorted(getattr(layout, "blocks", {}).items(), key=lambda kv: kv[1][0]):
        shape = blk[2] if len(blk) > 2 else (blk[1] - blk[0], 1)
        ex.parameters.append({"name": name, "size": blk[1] - blk[0],
                              "meaning": f"window data, {shape[0]} x {shape[1]} (a parameter, not an unknown)"})
    pats, sizes = describe_casadi_solver(qp.solver) if not qp.solver.is_a("Conic") else (
        [Pattern.from_casadi("constraint matrix A", qp.a_sparsity), Pattern.from_casadi("Hessian H", qp.h_sparsity)],
        {"x": qp.n_x, "g": qp.n_g})
    ex.constraints.append({"name": "g", "size": sizes["g"],
                           "meaning": "window equalities (model steps, arrival) and bounds rows"})
    W, k, a, n = (getattr(qp, q, 0) for q in ("W", "k", "a", "n"))
    ex.objective += [
        {"name": "misfit", "size": W * k, "meaning": f"||Z - Q X - D P||^2 over the window's {W} samples x {k} "
                                                      f"sensors (Eq. 3.76)"},
        {"name": "penalty", "size": W * a, "meaning": f"rho ||P - Pref||^2 ({info.get('mhe_regularization', '')}: "
                                                       f"Pref the static component, or 0)"},
        {"name": "arrival", "size": n, "meaning": "arrival cost ||e||^2 tying the first state to the previous "
                                                  "windows (information form)"}]
    ex.patterns += pats
    ex.window_solver = qp
    return ex


def explain_lfm(problem, record, how="record", settings=None) -> Explanation:
    """The latent force model (:mod:`bwim.estimators.lfm`) for ``record`` with ``settings``
    (:class:`~bwim.estimators.settings.LFMSettings`, default the problem's): the blocks of the
    augmented state (bridge, static weights, dynamic-load states) and the sparsity of its
    transition ``A_j`` and measurement ``C_j`` at the record's middle sample, and the
    hyperparameter NLP the estimator solves: theta (logs) under bounds, the record's matrices as
    parameters, the prediction-error negative log-likelihood as the objective (the estimator's
    own cached graph, :func:`bwim.estimators.lfm.estimator.graph_for`)."""
    from bwim.estimators.lfm import estimator as E
    from bwim.estimators.lfm.augmented import augmented_model
    from bwim.estimators.lfm.likelihood import LFMStructure
    from bwim.estimators.method_two import record_model

    est = E.identify_lfm(problem, record, settings)
    d = est.details
    settings = settings if settings is not None else E.resolve("lfm", problem, None, {})
    rm = record_model(problem, record, settings)
    st, h, g = rm.stages, rm.h, rm.model.moment_scale
    k, a = st.n_outputs, st.n_axles
    structure = LFMStructure(tuple(settings.components), a, k, settings.sharing == "shared",
                             settings.sharing == "coupled")
    if settings.sharing == "delayed":
        structure = E.delayed_structure(settings, st, h, k)
    L0 = d["lfm_load_scale_N"]
    priors, noise = E.priors_from_values(structure, d["lfm_hyperparameters"], 1.0, 1.0)
    am = augmented_model(st, h, priors, noise, settings.weight_prior_std, g, L0)
    N, n = st.n_stages, am.n_states
    blocks = am.blocks()
    ex = Explanation(method="lfm",
                     title=f"bwim explain: latent force model, the hyperparameter likelihood over the augmented "
                           f"state-space model, {problem.source.name if problem.source else 'problem'}",
                     record=_record_text(record, how, problem),
                     solver=(f"ipopt (limited-memory Hessian) on -log p(Z | theta), then the Kalman filter and "
                             f"smoother of the augmented model ({d.get('lfm_hyperparameter_rule')})"),
                     options={"modes": settings.modes, "components": list(settings.components),
                              "sharing": settings.sharing, "starts": settings.starts})
    per = structure.per_group
    for grp in range(structure.groups):
        who = ("delayed road" if structure.delayed else "coupled" if structure.coupled else
               ("all axles" if structure.shared else f"axle {grp + 1}"))
        ex.variables.append({"name": f"theta[{who}]", "size": per,
                             "meaning": "log frequency, damping, sigma of each resonant mode (log length scale, "
                                        "sigma of a Matern component)"})
    ex.variables.append({"name": "theta[noise]", "size": k, "meaning": "log noise standard deviation of each sensor"})
    nb = am.n_bridge
    ex.parameters += [
        {"name": "F, Q", "size": nb * nb + k * nb, "meaning": f"the bridge's exact ZOH transition and output "
                                                             f"({nb} states, Eq. 3.75)"},
        {"name": "G_j, D_j", "size": (nb + k) * a * N, "meaning": f"the loads' input and feedthrough at each of "
                                                                 f"{N} samples (the axles' positions)"},
        {"name": "Z", "size": k * N, "meaning": "the record's moments"},
        {"name": "s_w", "size": 1, "meaning": "the static weights' diffuse prior standard deviation"}]
    ex.objective.append({"name": "-log p(Z | theta) / (N k)", "size": N * k,
                         "meaning": "prediction-error decomposition: sum_j log det S_j + e_j^T S_j^-1 e_j over "
                                    "the Kalman filter's innovations (Sarkka 2013, Eq. 12.8)"})
    ex.constraints.append({"name": "bounds", "size": structure.n_theta,
                           "meaning": "lower <= theta <= upper (lfm_*_bounds); no constraint function g"})
    ex.notes += [f"augmented state x_j = [{', '.join(f'{b} ({v})' for b, v in blocks.items())}], {n} in all: "
                 f"x_(j+1) = A_j x_j + w_j, Z_j = C_j x_j + v_j",
                 "A_j = [[F, G_j Hl], [0, blockdiag(I, expm(F_l h))]], Cov w_j = blockdiag(0, 0, Van Loan Q_l); "
                 "the loads P_j = Hl x_j (static weight + the first state of each component)",
                 f"fitted in {d.get('lfm_fit_iterations')} Ipopt iterations "
                 f"({', '.join(d.get('lfm_fit_statuses') or ['not fitted'])})"]
    j = N // 2
    for name, M in ((f"transition A_j (sample {j})", am.A[j]), (f"measurement C_j (sample {j})", am.C[j])):
        r, c = np.nonzero(M)
        ex.patterns.append(Pattern(name, M.shape, int(r.size), r, c))
    th = structure.n_theta
    rr, cc = np.nonzero(np.ones((th, th)))
    ex.patterns.append(Pattern("Hessian of -log p in theta", (th, th), th * th, rr, cc,
                               note="dense: every hyperparameter enters every filter step; approximated by L-BFGS"))
    return ex


# ====================================================================== entry points
# ====================================================================== the joint geometry NLP
def explain_geometry(problem, record, how="record", settings=None) -> Explanation:
    """The joint geometry-and-weight NLP (:mod:`bwim.estimators.geometry`) as :func:`fit_geometry`
    builds it for ``record``: the vehicles the detection (:func:`bwim.axle_detection.detect_axles`)
    finds in it, else the problem's passages, with the closed-form lines (Eq. 3.56)."""
    from bwim.axle_detection import detect_axles
    from bwim.estimators import geometry
    from bwim.estimators.settings import GeometrySettings
    from bwim.influence import closed_form

    settings = settings or GeometrySettings()
    span = problem.bridge.span
    det = detect_axles(record, span, axle_detectors=problem.axle_detectors,
                       sensor_positions=problem.sensor_positions)
    counts = tuple(v.axles for v in det.vehicles) or tuple(len(p.axle_offsets) for p in problem.passages) or (2,)
    found = "found by the detection" if det.vehicles else "the problem's passages (the detection found none)"
    il = closed_form(span, problem.sensor_positions)
    ev = geometry._event_data(record, det, il, settings)
    nb, k, m = ev.t_rel.size, ev.z.shape[1], ev.knots.size
    fn, _, _, cached = geometry.build_solver(counts, nb, k, m, settings.acceleration, settings.solver_options)
    pats, sizes = describe_casadi_solver(fn)
    nveh = sizes["x"] - 2 * k
    acc = " a [m/s^2]," if settings.acceleration else ""
    ex = Explanation(
        method="geometry",
        title=f"bwim explain: the joint geometry-and-weight NLP (Eq. 3.57 with unknown "
              f"geometry), {problem.source.name if problem.source else 'problem'}",
        record=f"{how}: {record.n_samples} samples at {record.sampling_rate:.4g} Hz, {record.n_sensors} "
               f"sensor(s); vehicles {found}: {', '.join(map(str, counts))} axle(s)",
        variables=[{"name": "vehicles", "size": nveh,
                    "meaning": f"per vehicle: T [s], v [m/s],{acc} spacings d_1..d_(K-1) [m], scaled weights "
                               f"y_i = w_i / s (s = {ev.s:.4g} N)"},
                   {"name": "AR(2)", "size": 2 * k,
                    "meaning": f"a_1j, a_2j: each gauge's residual prewhitening "
                               f"({'fitted' if settings.whitening == 'ar2' else 'fixed at 0'})"}],
        parameters=[{"name": "t, Z, W", "size": nb * (1 + 2 * k),
                     "meaning": f"{ev.n} samples (decimated by {ev.step}, padded to {nb}): times, moments "
                                f"[N m], residual weights 1/sigma_j (Eq. 3.55's B)"},
                    {"name": "p, c", "size": m * (1 + k),
                     "meaning": f"influence lines as hinges: {m} knots [m] and their slope changes"},
                    {"name": "g, s, scale, tw, wmin", "size": k + 4, "meaning": "gains, scales, kink smoothing"}],
        objective=[{"name": "E / scale", "size": (nb - 2) * k,
                    "meaning": "sum_jt (e_jt - a_1j e_j,t-1 - a_2j e_j,t-2)^2, e_jt = (Z_j(t) - sum_i w_i "
                               "IL_j(x_i(t))) / sigma_j, x_i(t) = v (t - T) - (d_1 + .. + d_(i-1))"}],
        constraints=[{"name": "g", "size": sizes["g"], "meaning": "no general constraints"},
                     {"name": "bounds", "size": sizes["x"],
                      "meaning": f"{settings.min_spacing:g} <= d <= {settings.max_spacing:g} m, 0 <= w <= "
                                 f"{settings.weight_cap:g} N, v within {100 * settings.speed_range:g} % and T "
                                 f"within {settings.entry_range:g} s of the start, |a_1| <= 1.99, |a_2| <= 0.99"}],
        solver=f"casadi.nlpsol {fn.name()!r}, plugin ipopt ({fn.class_name()}); "
               f"{'taken from the estimator cache' if cached else 'built now and cached for the estimator'}",
        options=geometry.merge_options(dict(geometry._IPOPT_OPTIONS), settings.solver_options),
        patterns=pats,
        notes=["nonconvex: the influence lines are evaluated at unknown positions; Ipopt runs from the "
               f"detection's estimate, {settings.starts} start(s) at the chosen counts",
               "the axle count of each vehicle: K - 1, K, K + 1 around the detection's, chosen by "
               f"BIC = m ln(E/m) + c q ln(m), c = {settings.criterion_penalty:g} (1 is Schwarz's)",
               f"built once per (axle counts, {nb} samples, {k} gauges, {m} knots): the data are parameters"])
    ex.solver_function = fn
    return ex


def explain(problem, record=None, method: str = "static", how: str = "record", **options) -> Explanation:
    """The :class:`Explanation` of ``method`` on ``problem`` (``record`` by default from
    :func:`record_for`) with the estimator's settings: the problem's, with ``options``
    (:func:`bwim.estimators.settings.settings_for`, checked before the record is made): the
    variables, parameters, objective and constraints the estimator builds, and the solver;
    ``print()`` it for the text :func:`format_text` gives."""
    from bwim.estimators.settings import settings_for

    if method not in ("static", "dp", "dp-usc", "mhe", "lfm", "geometry"):
        raise ValueError(f"explain: method must be static, dp, dp-usc, mhe, lfm or geometry, got {method!r}")
    if method == "geometry":
        from bwim.estimators.settings import GeometrySettings

        if record is None:
            record, how = record_for(problem)
        return explain_geometry(problem, record, how, GeometrySettings(**options))
    settings = settings_for(method, problem, **options)
    if record is None:
        record, how = record_for(problem)
    if method == "static":
        return explain_static(problem, record, how, settings)
    if method in ("dp", "dp-usc"):
        return explain_dp(problem, record, how, usc=(method == "dp-usc"), settings=settings)
    if method == "lfm":
        return explain_lfm(problem, record, how, settings)
    return explain_mhe(problem, record, how, settings)
