"""Finite-element Euler-Bernoulli beam for the bridge (chapter section 3.2.3).

A simply supported span of ``N`` equal two-node Hermite elements (Eq. 3.17), with the
consistent element mass matrix (Eq. 3.21) and stiffness matrix (Eq. 3.24), pinned-pinned
supports (the translation DOFs of the end nodes removed) and classical modal damping
(Eqs. 3.25-3.33).  Global DOFs are ordered node by node ``[w_0, w'_0, w_1, w'_1, ...]`` and then
the constrained ones dropped; :attr:`Beam.free_dofs` gives the map.

Because the beam is uniform, every matrix is a scalar multiple of a constant "unit" matrix::

    M_b = rhoA * M_unit,   K_b = EI * K_unit,   C_b = sqrt(EI * rhoA) * C_unit,

and the mode shapes do not depend on ``EI`` or ``rhoA``.  The interaction module uses this to
keep the crossing a differentiable function of ``EI`` and ``rhoA``.

Signs and units: :mod:`bwim.conventions`.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
import math

import numpy as np
import scipy.linalg

from bwim.cache import StructureCache
from bwim.validation import check_positive, check_finite_array, shown


@dataclass(frozen=True)
class BridgeParameters:
    """Parameters of a uniform simply supported beam.

    Parameters
    ----------
    span : float
        L [m].
    flexural_rigidity : float
        EI [N m^2].
    mass_per_length : float
        rho*A [kg/m].
    damping_ratio : float or tuple of float
        xi, one ratio for every mode, or ``(xi_1, xi_2, ...)`` for modes 1, 2, ...; modes beyond
        the list take its last value (Eq. 3.31).
    elements : int
        Number of beam elements N.
    support_rotational_stiffness : float or (float, float)
        k_r [N m/rad] of a rotational spring at each support (left, right); 0 (default) is a
        pin, a large value approaches a clamp.
    support_vertical_stiffness : float or (float, float)
        k_v [N/m] of a vertical spring at each support, positive; ``inf`` (default) is a rigid
        support.
    """

    span: float
    flexural_rigidity: float
    mass_per_length: float
    damping_ratio: float | tuple[float, ...] = 0.02
    elements: int = 30
    support_rotational_stiffness: float | tuple[float, float] = 0.0
    support_vertical_stiffness: float | tuple[float, float] = math.inf

    def __post_init__(self):
        check_positive("bridge.span", self.span)
        check_positive("bridge.flexural_rigidity", self.flexural_rigidity)
        check_positive("bridge.mass_per_length", self.mass_per_length)
        if isinstance(self.elements, bool) or not isinstance(self.elements, (int, np.integer)):
            raise ValueError(f"bridge.elements must be an integer, got {shown(self.elements)}")
        if self.elements < 2:
            raise ValueError(f"bridge.elements must be at least 2, got {self.elements}")
        ratios = np.atleast_1d(check_finite_array("bridge.damping_ratio", self.damping_ratio))
        if ratios.ndim != 1:
            raise ValueError(f"bridge.damping_ratio must be a number or a flat list, "
                             f"got {shown(self.damping_ratio)}")
        if ratios.size == 0 or np.any(ratios < 0) or np.any(ratios >= 1):
            raise ValueError(
                f"bridge.damping_ratio must be in [0, 1) for every mode, got {shown(self.damping_ratio)}")
        if not isinstance(self.damping_ratio, (int, float)):
            object.__setattr__(self, "damping_ratio", tuple(float(r) for r in ratios))
        for name in ("support_rotational_stiffness", "support_vertical_stiffness"):
            object.__setattr__(self, name, _support_pair(f"bridge.{name}", getattr(self, name)))
        if 0.0 in self.support_vertical_stiffness:
            # a support without vertical stiffness does not carry the beam: K_b would be singular
            raise ValueError(f"bridge.support_vertical_stiffness must be positive at each support "
                             f"(0 leaves the beam unsupported there: its stiffness matrix is "
                             f"singular); give k_v [N/m], or inf (the default) for a rigid support, "
                             f"got {shown(self.support_vertical_stiffness)}")

    @property
    def is_simply_supported(self) -> bool:
        """Pinned, rigid supports (the closed forms of Eqs. 3.56 and of the frequencies hold)."""
        return (self.support_rotational_stiffness == (0.0, 0.0)
                and self.support_vertical_stiffness == (math.inf, math.inf))


def _support_pair(name: str, value) -> tuple[float, float]:
    arr = np.atleast_1d(np.asarray(value, dtype=float)) if not isinstance(value, str) else None
    if arr is None or arr.ndim != 1 or arr.size not in (1, 2) or np.any(np.isnan(arr)) \
            or np.any(arr < 0) or np.any(arr == -np.inf):
        raise ValueError(f"{name} must be a non-negative number or [left, right], got {shown(value)}")
    if arr.size == 1:
        arr = np.repeat(arr, 2)
    return (float(arr[0]), float(arr[1]))


def element_mass_matrix(length: float) -> np.ndarray:
    """Consistent mass matrix of a unit-rhoA Hermite element, Eq. 3.21 divided by rho*A."""
    l = length
    return (l / 420.0) * np.array([
        [156.0, 22 * l, 54.0, -13 * l],
        [22 * l, 4 * l**2, 13 * l, -3 * l**2],
        [54.0, 13 * l, 156.0, -22 * l],
        [-13 * l, -3 * l**2, -22 * l, 4 * l**2],
    ])


def element_stiffness_matrix(length: float) -> np.ndarray:
    """Stiffness matrix of a unit-EI Hermite element, Eq. 3.24 divided by EI."""
    l = length
    return (1.0 / l**3) * np.array([
        [12.0, 6 * l, -12.0, 6 * l],
        [6 * l, 4 * l**2, -6 * l, 2 * l**2],
        [-12.0, -6 * l, 12.0, -6 * l],
        [6 * l, 2 * l**2, -6 * l, 4 * l**2],
    ])


def element_shapes(xi, length: float):
    """The Hermite shape functions N1..N4 of an element (Eq. 3.17) and their slopes d/dx.

    ``xi`` is the local coordinate in [0, 1] (x = x_left + xi l), ``length`` the element length
    l [m].  Arithmetic only: ``xi`` may be a float, a NumPy array or a CasADi expression.

    Returns
    -------
    ((N1, N2, N3, N4), (dN1, dN2, dN3, dN4))
        Translation and rotation shapes of the left and the right node [-, m, -, m] and their
        slopes [1/m, -, 1/m, -].
    """
    l = length
    shape = (1 - 3 * xi**2 + 2 * xi**3, l * xi * (1 - xi)**2,
             3 * xi**2 - 2 * xi**3, l * xi**2 * (xi - 1))
    slope = (6 * xi * (xi - 1) / l, (1 - xi) * (1 - 3 * xi),
             6 * xi * (1 - xi) / l, xi * (3 * xi - 2))
    return shape, slope


def _modal_damping_ratios(ratio, n_modes: int) -> np.ndarray:
    ratios = np.atleast_1d(np.asarray(ratio, dtype=float))
    out = np.full(n_modes, ratios[-1])
    out[: min(n_modes, ratios.size)] = ratios[:n_modes]
    return out


class Beam:
    """The assembled FE model of a :class:`BridgeParameters` beam.

    Attributes are computed once on first use.  ``x`` arguments are positions [m] from the left
    support; every shape function is zero off the span (``x < 0`` or ``x > L``).
    """

    def __init__(self, params: BridgeParameters):
        from bwim.sizes import check_beam

        check_beam(params)          # refuse a model that cannot fit before assembling anything
        self.params = params
        self.span = float(params.span)
        self.elements = int(params.elements)
        self.element_length = self.span / self.elements
        self.node_positions = np.linspace(0.0, self.span, self.elements + 1)
        n_all = 2 * (self.elements + 1)
        # translations of the end nodes are removed at rigid supports, kept (on springs) otherwise
        kv = params.support_vertical_stiffness
        constrained = {d for d, k in ((0, kv[0]), (n_all - 2, kv[1])) if math.isinf(k)}
        self.free_dofs = np.array([d for d in range(n_all) if d not in constrained])
        self.n_dof = self.free_dofs.size
        self._all_to_free = -np.ones(n_all, dtype=int)
        self._all_to_free[self.free_dofs] = np.arange(self.n_dof)

    # ------------------------------------------------------------------ assembly
    def _assemble(self, element_matrix: np.ndarray) -> np.ndarray:
        n_all = 2 * (self.elements + 1)
        out = np.zeros((n_all, n_all))
        for e in range(self.elements):
            idx = slice(2 * e, 2 * e + 4)
            out[idx, idx] += element_matrix
        return out[np.ix_(self.free_dofs, self.free_dofs)]

    @cached_property
    def mass_unit(self) -> np.ndarray:
        """M_unit with M_b = rho*A * M_unit (assembled Eq. 3.21, supports applied)."""
        return self._assemble(element_mass_matrix(self.element_length))

    @cached_property
    def stiffness_unit(self) -> np.ndarray:
        """K_unit with K_b = EI * K_unit (assembled Eq. 3.24, supports applied).

        Support springs enter as k / EI, so K_b = EI K_unit holds at the given EI; derivatives
        with respect to EI (:mod:`bwim.model.interaction`) then keep the supports' relative fixity
        k / EI fixed.
        """
        k = self._assemble(element_stiffness_matrix(self.element_length))
        n_all = 2 * (self.elements + 1)
        ei = self.params.flexural_rigidity
        kr = self.params.support_rotational_stiffness
        kv = self.params.support_vertical_stiffness
        for dof, spring in ((1, kr[0]), (n_all - 1, kr[1]), (0, kv[0]), (n_all - 2, kv[1])):
            j = self._all_to_free[dof]
            if j >= 0 and spring > 0 and math.isfinite(spring):
                k[j, j] += spring / ei
        return k

    @cached_property
    def _unit_modes(self):
        # K_unit phi = lam M_unit phi, phi normalised to M_unit: omega_i^2 = (EI/rhoA) lam_i.
        lam, phi = scipy.linalg.eigh(self.stiffness_unit, self.mass_unit)
        # fix the sign of each mode so that its largest translation is positive (downward)
        trans = phi[self._translation_rows]
        sign = np.sign(trans[np.argmax(np.abs(trans), axis=0), np.arange(phi.shape[1])])
        sign[sign == 0] = 1.0
        return lam, phi * sign

    @cached_property
    def _translation_rows(self) -> np.ndarray:
        return np.array([i for i, d in enumerate(self.free_dofs) if d % 2 == 0])

    @cached_property
    def modal_damping_ratios(self) -> np.ndarray:
        """xi_i for every FE mode (Eq. 3.31)."""
        return _modal_damping_ratios(self.params.damping_ratio, self.n_dof)

    @cached_property
    def unit_eigenvalues(self) -> np.ndarray:
        """lam_i of K_unit phi = lam M_unit phi, so omega_i = sqrt(EI/rhoA * lam_i)."""
        return self._unit_modes[0]

    @cached_property
    def unit_mode_shapes(self) -> np.ndarray:
        """Columns phi_i normalised so that phi^T M_unit phi = I (independent of EI, rhoA)."""
        return self._unit_modes[1]

    @cached_property
    def damping_unit(self) -> np.ndarray:
        """C_unit with C_b = sqrt(EI rhoA) * C_unit (Eqs. 3.31-3.33).

        With V normalised to M_b, C_b = M_b V diag(2 xi_i omega_i) V^T M_b; with V = phi/sqrt(rhoA)
        and omega_i = sqrt(EI/rhoA lam_i) this is sqrt(EI rhoA) M_unit phi diag(2 xi_i sqrt(lam_i))
        phi^T M_unit.
        """
        mphi = self.mass_unit @ self.unit_mode_shapes
        d = 2.0 * self.modal_damping_ratios * np.sqrt(self.unit_eigenvalues)
        c = (mphi * d) @ mphi.T
        return 0.5 * (c + c.T)

    @property
    def mass_matrix(self) -> np.ndarray:
        """M_b [kg, kg m, kg m^2 by DOF]."""
        return self.params.mass_per_length * self.mass_unit

    @property
    def stiffness_matrix(self) -> np.ndarray:
        """K_b [N/m, N, N m by DOF]."""
        return self.params.flexural_rigidity * self.stiffness_unit

    @property
    def damping_matrix(self) -> np.ndarray:
        """C_b, classical modal damping (Eq. 3.33)."""
        return math.sqrt(self.params.flexural_rigidity * self.params.mass_per_length) * self.damping_unit

    @cached_property
    def angular_frequencies(self) -> np.ndarray:
        """omega_i [rad/s] of every FE mode, ascending."""
        ratio = self.params.flexural_rigidity / self.params.mass_per_length
        return np.sqrt(ratio * self.unit_eigenvalues)

    @property
    def natural_frequencies(self) -> np.ndarray:
        """f_i = omega_i / (2 pi) [Hz], ascending."""
        return self.angular_frequencies / (2 * np.pi)

    @property
    def mode_shapes(self) -> np.ndarray:
        """Mass-normalised mode shapes V (columns), V^T M_b V = I."""
        return self.unit_mode_shapes / math.sqrt(self.params.mass_per_length)

    # ------------------------------------------------------------------ load shape H(x)
    def _node_shapes(self, x):
        """Hermite shape functions of every node for a load at x (Eqs. 3.36, 3.37).

        Written per node, with s = (x - x_node)/l: the element on either side sees the node as
        its left end at xi = |s|, by the symmetry N3(xi) = N1(1 - xi), N4(xi) = -N2(1 - xi) of
        :func:`element_shapes`; the translation shape is even in s, the rotation shape odd, and
        both are zero for |s| > 1, so one vector expression covers every element.
        """
        s = (x - self.node_positions) / self.element_length
        (n1, n2, _, _), (dn1, dn2, _, _) = element_shapes(abs(s), self.element_length)
        w = (abs(s) <= 1) * ((x >= 0) * (x <= self.span))
        right, left = s >= 0, s < 0
        return n1 * w, (n2 * right - n2 * left) * w, (dn1 * right - dn1 * left) * w, dn2 * w

    def load_vector(self, x) -> np.ndarray:
        """H(x): equivalent nodal loads of a unit downward force at x (Eqs. 3.35-3.37).

        ``x`` scalar gives shape (n_dof,); an array of positions gives (len(x), n_dof).
        """
        return self._shape_numpy(x, slope=False)

    def load_vector_slope(self, x) -> np.ndarray:
        """dH/dx at x [1/m] (used in Eq. 3.45: the deflection rate under a moving wheel)."""
        return self._shape_numpy(x, slope=True)

    def _shape_numpy(self, x, slope: bool) -> np.ndarray:
        xs = np.asarray(x, dtype=float)
        scalar = xs.ndim == 0
        xs = np.atleast_1d(xs)[:, None]
        phi, psi, dphi, dpsi = self._node_shapes(xs)
        a, b = (dphi, dpsi) if slope else (phi, psi)
        full = np.empty((xs.shape[0], 2 * (self.elements + 1)))
        full[:, 0::2] = a
        full[:, 1::2] = b
        out = full[:, self.free_dofs]
        return out[0] if scalar else out

    def load_vector_symbolic(self, x):
        """H(x) and dH/dx as CasADi column vectors for a symbolic scalar position ``x``."""
        import casadi as ca

        phi, psi, dphi, dpsi = self._node_shapes(x)
        n_nodes = self.elements + 1
        h = ca.reshape(ca.vertcat(ca.reshape(phi, 1, n_nodes), ca.reshape(psi, 1, n_nodes)), 2 * n_nodes, 1)
        dh = ca.reshape(ca.vertcat(ca.reshape(dphi, 1, n_nodes), ca.reshape(dpsi, 1, n_nodes)), 2 * n_nodes, 1)
        return h[self.free_dofs.tolist()], dh[self.free_dofs.tolist()]

    def deflection_at(self, x, displacements) -> np.ndarray:
        """w(x, t) = H(x)^T R(t) (Eq. 3.44); ``displacements`` is (n_dof,) or (n_t, n_dof)."""
        return np.asarray(displacements) @ self.load_vector(x).T

    # ------------------------------------------------------------------ moments at sensors
    def _sensor_elements(self, positions):
        """(element, local xi, weight) terms for each sensor; a sensor on an interior node is
        read as the mean of its two elements (FE curvature jumps across nodes)."""
        pos = np.atleast_1d(np.asarray(positions, dtype=float))
        check_finite_array("sensors.positions", pos)
        for p in pos:
            if not (0.0 < p < self.span):
                raise ValueError(
                    f"sensors.positions: sensor at {p} m is outside the open span (0, {self.span}) m")
        terms = []
        tol = 1e-9 * self.element_length
        for p in pos:
            u = p / self.element_length
            k = round(u)
            if abs(u - k) * self.element_length < tol and 0 < k < self.elements:
                terms.append([(k - 1, 1.0, 0.5), (k, 0.0, 0.5)])
            else:
                e = min(int(math.floor(u)), self.elements - 1)
                terms.append([(e, u - e, 1.0)])
        return terms

    def moment_rows(self, positions) -> np.ndarray:
        """Q: the rows giving the sagging moment at each sensor from R (Eqs. 3.51-3.54, 3.75).

        Returns (k, n_dof) so that M = Q @ R [N m].  Q scales with EI.
        """
        return self.params.flexural_rigidity * self.moment_rows_unit(positions)

    def moment_rows_unit(self, positions) -> np.ndarray:
        """Q / EI (curvature rows with the sign of a sagging moment)."""
        l = self.element_length
        terms = self._sensor_elements(positions)
        q = np.zeros((len(terms), 2 * (self.elements + 1)))
        for j, sensor_terms in enumerate(terms):
            for e, xi, weight in sensor_terms:
                # -d2N/dx2 of the four Hermite shapes at local xi (Eq. 3.54)
                row = -np.array([(-6 + 12 * xi) / l**2, (-4 + 6 * xi) / l,
                                 (6 - 12 * xi) / l**2, (-2 + 6 * xi) / l])
                q[j, 2 * e: 2 * e + 4] += weight * row
        return q[:, self.free_dofs]

    def _fixed_end_moment(self, sensor_terms, x, xp):
        """Moment at a sensor from a unit load at x inside the sensor's element, with the element's
        nodes held fixed (clamped-clamped element).  Added to Q R it gives the exact static
        Euler-Bernoulli moment, since Hermite elements give exact nodal displacements."""
        l = self.element_length
        total = 0
        for e, xi, weight in sensor_terms:
            a = x - e * l
            inside = (a >= 0) * (a <= l)
            b = l - a
            s = xi * l
            after = (s - a) * ((s - a) > 0)
            m = -a * b**2 / l**2 + b**2 * (3 * a + b) / l**3 * s - after
            total = total + weight * m * inside
        return total

    def section_correction(self, positions, x) -> np.ndarray:
        """D(x): local moment at each sensor per unit load at x, for loads in a sensor's element.

        The sagging moment at the sensors is Q R + D(x) P.  Shape (len(x), k) [m].
        """
        xs = np.atleast_1d(np.asarray(x, dtype=float))
        terms = self._sensor_elements(positions)
        out = np.zeros((xs.size, len(terms)))
        l = self.element_length
        for j, t in enumerate(terms):
            # zero outside the sensor's element(s): evaluate only the loads inside them
            # (the test of _fixed_end_moment, a = x - e l in [0, l], so the same loads are inside)
            near = np.flatnonzero(np.any([(xs - e * l >= 0) & (xs - e * l <= l) for e, _, _ in t], axis=0))
            out[near, j] = self._fixed_end_moment(t, xs[near], np)
        return out

    def section_correction_symbolic(self, positions, x):
        """D(x) as a CasADi row (1, k) for a symbolic scalar ``x``."""
        import casadi as ca

        terms = self._sensor_elements(positions)
        return ca.horzcat(*[self._fixed_end_moment(t, x, ca) for t in terms])

    def static_displacements(self, loads) -> np.ndarray:
        """R = K_b^{-1} P for nodal load vector(s) ``loads`` (n_dof,) or (n_dof, m)."""
        return scipy.linalg.solve(self.stiffness_matrix, loads, assume_a="pos")


BEAM_CACHE = StructureCache("beam", maxsize=64)
"""Assembled beams by parameters: a beam is small (n_dof^2 matrices), and a calibration or a
study over EI and supports asks for many."""


def beam_for(params: BridgeParameters) -> Beam:
    """The :class:`Beam` of ``params``, assembled once (and its modes solved once) per set of
    parameters; parameters are frozen, so the model can be shared."""
    return BEAM_CACHE.get_or_build(params, lambda: Beam(params))


def simply_supported_frequencies(params: BridgeParameters, modes) -> np.ndarray:
    """Closed-form omega_i = (i pi / L)^2 sqrt(EI / rhoA) [rad/s] for i in ``modes``."""
    i = np.asarray(modes, dtype=float)
    return (i * np.pi / params.span) ** 2 * math.sqrt(params.flexural_rigidity / params.mass_per_length)
