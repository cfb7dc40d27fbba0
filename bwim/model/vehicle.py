"""Vehicle models (chapter section 3.2.2): the 4-DOF half-car.

The half-car has DOFs ``Y = [y_v, theta_v, y_1, y_2]`` (body bounce, body pitch, front and rear
axle hop; signs in :mod:`bwim.conventions`).  Its equations of motion (Eqs. 3.1-3.11, with the
corrections of ERRATA.md) are ``M_v Y'' + C_v Y' + K_v Y = P_v`` where ``C_v`` and ``K_v`` hold
the suspension only; the tyres, which connect axle DOF ``y_i`` to the road under axle ``i``, are
added by :mod:`bwim.model.interaction`.

A vehicle model exposes what the interaction needs, whatever its internal layout:

* ``axle_offsets``: distance of each axle behind the front axle [m];
* ``axle_dofs``: index of the vehicle DOF each tyre is attached to;
* ``parameter_names`` / ``parameter_values``: the parameters the crossing is differentiable in;
* ``matrices(p)``: ``M_v, C_v, K_v, k_t, c_t, N`` as expressions in a parameter vector ``p``
  (NumPy array or CasADi symbol), so the record is a differentiable function of them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bwim.conventions import GRAVITY
from bwim.validation import check_length, check_nonnegative, check_positive, shown


def _pair(name, value):
    arr = check_length(name, value, 2)
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class HalfCar:
    """The chapter's 4-DOF half-car (Figure 3.1).

    Parameters
    ----------
    body_mass : m_v [kg].
    pitch_inertia : I_v [kg m^2], about the centre of gravity.
    axle_masses : (m_1, m_2) [kg], front and rear unsprung masses.
    axle_spacing : S [m].
    cg_from_front_axle : a_1 S [m], distance of the centre of gravity behind the front axle.
    suspension_stiffness, suspension_damping : (K_s1, K_s2) [N/m], (C_s1, C_s2) [N s/m].
    tyre_stiffness, tyre_damping : (K_t1, K_t2) [N/m], (C_t1, C_t2) [N s/m].
    """

    body_mass: float
    pitch_inertia: float
    axle_masses: tuple[float, float]
    axle_spacing: float
    cg_from_front_axle: float
    suspension_stiffness: tuple[float, float]
    suspension_damping: tuple[float, float]
    tyre_stiffness: tuple[float, float]
    tyre_damping: tuple[float, float] = (0.0, 0.0)

    n_dof = 4
    dof_names = ("y_v", "theta_v", "y_1", "y_2")
    parameter_names = ("body_mass", "pitch_inertia", "m_1", "m_2", "cg_from_front_axle",
                       "K_s1", "K_s2", "C_s1", "C_s2", "K_t1", "K_t2", "C_t1", "C_t2")

    def __post_init__(self):
        check_positive("vehicle.body_mass", self.body_mass)
        check_positive("vehicle.pitch_inertia", self.pitch_inertia)
        check_positive("vehicle.axle_spacing", self.axle_spacing)
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        set_("axle_masses", _pair("vehicle.axle_masses", self.axle_masses))
        for k in ("suspension_stiffness", "tyre_stiffness"):
            set_(k, _pair(f"vehicle.{k}", getattr(self, k)))
        for k in ("suspension_damping", "tyre_damping"):
            set_(k, _pair(f"vehicle.{k}", getattr(self, k)))
        for i, m in enumerate(self.axle_masses):
            check_positive(f"vehicle.axle_masses[{i}]", m)
        for k in ("suspension_stiffness", "tyre_stiffness"):
            for i, v in enumerate(getattr(self, k)):
                check_positive(f"vehicle.{k}[{i}]", v)
        for k in ("suspension_damping", "tyre_damping"):
            for i, v in enumerate(getattr(self, k)):
                check_nonnegative(f"vehicle.{k}[{i}]", v)
        d = check_nonnegative("vehicle.cg_from_front_axle", self.cg_from_front_axle)
        if d > self.axle_spacing:
            raise ValueError(
                f"vehicle.cg_from_front_axle must lie between the axles (0..{self.axle_spacing} m), "
                f"got {d}")

    # ------------------------------------------------------------------ geometry
    @property
    def n_axles(self) -> int:
        return 2

    @property
    def axle_offsets(self) -> np.ndarray:
        """Distance of each axle behind the front axle [m]: (0, S)."""
        return np.array([0.0, self.axle_spacing])

    @property
    def axle_dofs(self) -> tuple[int, int]:
        """The tyre of axle i acts on DOF y_i."""
        return (2, 3)

    @property
    def parameter_values(self) -> np.ndarray:
        return np.array([self.body_mass, self.pitch_inertia, *self.axle_masses, self.cg_from_front_axle,
                         *self.suspension_stiffness, *self.suspension_damping,
                         *self.tyre_stiffness, *self.tyre_damping], dtype=float)

    # ------------------------------------------------------------------ matrices
    def matrices(self, p=None):
        """``(M_v, C_v, K_v, k_t, c_t, N)`` as nested lists of expressions in ``p``.

        ``M_v, C_v, K_v`` are Eq. 3.11 with the S^2 of Eq. 3.48 in entry (2,2) (ERRATA.md), from
        the free-body equations 3.1-3.10 with ``a_1 = cg/S`` and ``a_2 = 1 - a_1``;
        ``k_t, c_t`` the tyre stiffness and damping per axle; ``N`` the static axle loads
        N_f = (m_1 + a_2 m_v) g, N_r = (m_2 + a_1 m_v) g (Eq. 3.43).
        """
        if p is None:
            p = self.parameter_values
        mv, iv, m1, m2, d, ks1, ks2, cs1, cs2, kt1, kt2, ct1, ct2 = [p[i] for i in range(13)]
        s = self.axle_spacing
        l1 = d            # a_1 S: lever arm of the front suspension about the cg
        l2 = s - d        # a_2 S

        def suspension(k1, k2):
            return [[k1 + k2, -k1 * l1 + k2 * l2, -k1, -k2],
                    [-k1 * l1 + k2 * l2, k1 * l1**2 + k2 * l2**2, k1 * l1, -k2 * l2],
                    [-k1, k1 * l1, k1, 0],
                    [-k2, -k2 * l2, 0, k2]]

        mass = [[mv, 0, 0, 0], [0, iv, 0, 0], [0, 0, m1, 0], [0, 0, 0, m2]]
        static = [(m1 + mv * l2 / s) * GRAVITY, (m2 + mv * l1 / s) * GRAVITY]
        return mass, suspension(cs1, cs2), suspension(ks1, ks2), [kt1, kt2], [ct1, ct2], static

    def numeric_matrices(self):
        """``matrices()`` as NumPy arrays."""
        m, c, k, kt, ct, n = self.matrices()
        return (np.array(m, dtype=float), np.array(c, dtype=float), np.array(k, dtype=float),
                np.array(kt, dtype=float), np.array(ct, dtype=float), np.array(n, dtype=float))

    @property
    def static_axle_loads(self) -> np.ndarray:
        """(N_f, N_r) [N], Eq. 3.43."""
        return self.numeric_matrices()[5]


@dataclass(frozen=True)
class MovingForce:
    """A prescribed moving force (a vehicle replaced by known loads, for checking Method II).

    f(t) = static + sum_k amplitude_k sin(2 pi frequency_k t + phase_k) [N], t [s] from the
    moment the first force is at x = 0; or, with ``values``, interpolated from a table
    (``values_t`` [s], ``values`` [N]).  ``offset`` [m] is the distance behind the first force.
    """

    offset: float
    static: float
    harmonics: tuple[tuple[float, float, float], ...] = ()
    values_t: tuple[float, ...] | None = None
    values: tuple[float, ...] | None = None

    def __post_init__(self):
        check_nonnegative("forces.offset", self.offset)
        check_positive("forces.static", self.static)
        for k, hmn in enumerate(self.harmonics):
            if len(hmn) != 3:
                raise ValueError(f"forces.harmonics[{k}] must be (amplitude, frequency, phase), got {shown(hmn)}")
            check_length(f"forces.harmonics[{k}]", hmn, 3)

    def __call__(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        if self.values is not None:
            tt = np.asarray(self.values_t)
            if t.min() < tt[0] - 1e-9 or t.max() > tt[-1] + 1e-9:
                raise ValueError(f"forces.values cover t = {tt[0]}..{tt[-1]} s but the crossing "
                                 f"needs {t.min():.4g}..{t.max():.4g} s")
            return np.interp(t, tt, np.asarray(self.values))
        out = np.full_like(t, self.static)
        for amp, freq, phase in self.harmonics:
            out = out + amp * np.sin(2 * np.pi * freq * t + phase)
        return out


def moving_force_values(problem, t_rel) -> np.ndarray:
    """(len(t_rel), n_forces) values of the problem's prescribed forces [N]."""
    return np.column_stack([f(t_rel) for p in problem.passages for f in p.forces])


# --------------------------------------------------------------------------- vehicles from a description
@dataclass(frozen=True)
class RigidBody:
    """A rigid body of a vehicle: ``mass`` [kg], ``pitch_inertia`` [kg m^2] about its centre of
    gravity, which lies ``cg`` [m] behind the vehicle's front axle."""

    mass: float
    pitch_inertia: float
    cg: float

    def __post_init__(self):
        check_positive("bodies.mass", self.mass)
        check_positive("bodies.pitch_inertia", self.pitch_inertia)
        check_finite_number("bodies.cg", self.cg)


@dataclass(frozen=True)
class Axle:
    """An axle ``position`` [m] behind the front axle, hung from rigid body ``body`` (index) by
    a suspension spring-damper, on a tyre spring-damper.  Mass [kg], stiffness [N/m], damping
    [N s/m]."""

    position: float
    mass: float
    suspension_stiffness: float
    suspension_damping: float
    tyre_stiffness: float
    tyre_damping: float = 0.0
    body: int = 0

    def __post_init__(self):
        check_nonnegative("axles.position", self.position)
        check_positive("axles.mass", self.mass)
        check_positive("axles.suspension_stiffness", self.suspension_stiffness)
        check_nonnegative("axles.suspension_damping", self.suspension_damping)
        check_positive("axles.tyre_stiffness", self.tyre_stiffness)
        check_nonnegative("axles.tyre_damping", self.tyre_damping)


@dataclass(frozen=True)
class Articulation:
    """A hinge (fifth wheel) ``position`` [m] behind the front axle joining body ``front_body``
    to body ``rear_body``: the two bodies share the vertical displacement of that point and
    pitch freely."""

    position: float
    front_body: int = 0
    rear_body: int = 1


def check_finite_number(name, value):
    from bwim.validation import check_finite

    return check_finite(name, value)


@dataclass(frozen=True)
class RigidBodyVehicle:
    """A vehicle assembled from rigid bodies, axles and articulations.

    DOFs: per body its bounce ``y_b`` and pitch ``theta_b`` (signs as the half-car: a point
    ``d`` behind the front axle moves down by ``y_b + theta_b (d - cg_b)``), then one vertical DOF
    per axle.  An articulation removes the rear body's bounce: ``y_rear`` follows from the hinge
    condition, so the equations are written in the reduced DOFs ``z`` with ``Y_full = T z``
    (``M = T^T M_full T`` etc.).  Suspension spring of axle i on body b:
    ``f = k_s ((y_b + theta_b (d_i - cg_b)) - y_i)``, the free-body equations 3.1-3.10 for any
    number of axles.  The half-car is the case of one body and two axles.

    Static axle loads come from the static solution under gravity (the tyre forces), not from a
    lever-arm formula: a tridem under a rigid trailer shares its load by stiffness.
    """

    bodies: tuple[RigidBody, ...]
    axles: tuple[Axle, ...]
    articulations: tuple[Articulation, ...] = ()
    name: str = "vehicle"

    def __post_init__(self):
        if not self.bodies:
            raise ValueError(f"vehicle {self.name}: at least one body is needed")
        if len(self.axles) < 1:
            raise ValueError(f"vehicle {self.name}: at least one axle is needed")
        pos = [a.position for a in self.axles]
        if pos[0] != 0 or np.any(np.diff(pos) <= 0):
            raise ValueError(f"vehicle {self.name}: axle positions must start at 0 (the front axle) "
                             f"and increase, got {pos}")
        for i, a in enumerate(self.axles):
            if not 0 <= a.body < len(self.bodies):
                raise ValueError(f"vehicle {self.name}: axles[{i}].body = {a.body} is not a body index")
        for j, art in enumerate(self.articulations):
            if not (0 <= art.front_body < len(self.bodies) and 0 <= art.rear_body < len(self.bodies)) \
                    or art.front_body == art.rear_body:
                raise ValueError(f"vehicle {self.name}: articulations[{j}] joins bodies "
                                 f"{art.front_body} and {art.rear_body}")
        rear = [a.rear_body for a in self.articulations]
        if len(set(rear)) != len(rear):
            raise ValueError(f"vehicle {self.name}: a body is the rear body of two articulations")
        for b in range(len(self.bodies)):
            if not any(a.body == b for a in self.axles) and b not in rear:
                raise ValueError(f"vehicle {self.name}: body {b} has neither an axle nor an articulation")

    # ------------------------------------------------------------------ geometry
    @property
    def n_axles(self) -> int:
        return len(self.axles)

    @property
    def axle_offsets(self) -> np.ndarray:
        return np.array([a.position for a in self.axles])

    @property
    def _n_full(self) -> int:
        return 2 * len(self.bodies) + len(self.axles)

    @property
    def _transform(self) -> np.ndarray:
        """T with Y_full = T z: the rear body's bounce eliminated at each hinge."""
        n_full = self._n_full
        eliminated = {2 * art.rear_body: art for art in self.articulations}
        kept = [d for d in range(n_full) if d not in eliminated]
        T = np.zeros((n_full, len(kept)))
        col = {d: j for j, d in enumerate(kept)}
        # resolve hinges in order; a rear body's bounce may depend on another eliminated bounce
        rows = {}

        def row_of(d):
            if d in rows:
                return rows[d]
            r = np.zeros(len(kept))
            if d in col:
                r[col[d]] = 1.0
            else:
                art = eliminated[d]
                fb, rb = art.front_body, art.rear_body
                # y_r + th_r (p - cg_r) = y_f + th_f (p - cg_f)
                r = (row_of(2 * fb) + (art.position - self.bodies[fb].cg) * row_of(2 * fb + 1)
                     - (art.position - self.bodies[rb].cg) * row_of(2 * rb + 1))
            rows[d] = r
            return r

        for d in range(n_full):
            T[d] = row_of(d)
        return T

    @property
    def n_dof(self) -> int:
        return self._transform.shape[1]

    @property
    def axle_dofs(self) -> tuple[int, ...]:
        """Reduced DOF index of each axle's vertical displacement."""
        T = self._transform
        base = 2 * len(self.bodies)
        return tuple(int(np.argmax(T[base + i])) for i in range(len(self.axles)))

    @property
    def parameter_names(self) -> tuple[str, ...]:
        names = []
        for b in range(len(self.bodies)):
            names += [f"body{b}.mass", f"body{b}.pitch_inertia"]
        for i in range(len(self.axles)):
            names += [f"axle{i}.{k}" for k in ("mass", "suspension_stiffness", "suspension_damping",
                                               "tyre_stiffness", "tyre_damping")]
        return tuple(names)

    @property
    def parameter_values(self) -> np.ndarray:
        vals = []
        for b in self.bodies:
            vals += [b.mass, b.pitch_inertia]
        for a in self.axles:
            vals += [a.mass, a.suspension_stiffness, a.suspension_damping, a.tyre_stiffness,
                     a.tyre_damping]
        return np.array(vals, dtype=float)

    # ------------------------------------------------------------------ matrices
    def matrices(self, p=None):
        """``(M, C, K, k_t, c_t, N)`` in the reduced DOFs, as expressions in ``p`` (NumPy or
        CasADi); ``N`` the static axle loads [N] from the static solution under gravity."""
        if p is None:
            p = self.parameter_values
        symbolic = not isinstance(p, np.ndarray)
        if symbolic:
            import casadi as ca

            mat = lambda a: ca.DM(a)  # noqa: E731
            solve = ca.solve
            vcat = lambda xs: ca.vertcat(*xs)  # noqa: E731
        else:
            mat = lambda a: a  # noqa: E731
            solve = np.linalg.solve
            vcat = lambda xs: np.array(xs, dtype=float)  # noqa: E731
        n_full = self._n_full
        nb = len(self.bodies)
        T = self._transform
        mass_terms, k_terms, c_terms = [], [], []
        gravity = []
        for b, body in enumerate(self.bodies):
            m, inertia = p[2 * b], p[2 * b + 1]
            e = np.zeros(n_full); e[2 * b] = 1.0
            f = np.zeros(n_full); f[2 * b + 1] = 1.0
            mass_terms += [(m, np.outer(e, e)), (inertia, np.outer(f, f))]
            gravity.append((m * GRAVITY, e))
        kt, ct = [], []
        for i, axle in enumerate(self.axles):
            base = 2 * nb + 5 * i
            m, ks, cs, ktt, ctt = (p[base + j] for j in range(5))
            b = axle.body
            a = np.zeros(n_full)
            a[2 * b] = 1.0
            a[2 * b + 1] = axle.position - self.bodies[b].cg
            a[2 * nb + i] = -1.0
            e = np.zeros(n_full); e[2 * nb + i] = 1.0
            mass_terms.append((m, np.outer(e, e)))
            k_terms.append((ks, np.outer(a, a)))
            c_terms.append((cs, np.outer(a, a)))
            gravity.append((m * GRAVITY, e))
            kt.append(ktt)
            ct.append(ctt)

        def assemble(terms):
            total = 0
            for coef, outer in terms:
                total = total + coef * mat(T.T @ outer @ T)
            return total

        M, C, K = assemble(mass_terms), assemble(c_terms), assemble(k_terms)
        g = 0
        for coef, e in gravity:
            g = g + coef * mat(T.T @ e)
        # static deflection on the tyres under gravity; N_i = k_t,i y_i
        k_static = K
        for i, d in enumerate(self.axle_dofs):
            e = np.zeros(T.shape[1]); e[d] = 1.0
            k_static = k_static + kt[i] * mat(np.outer(e, e))
        y = solve(k_static, g)
        static = [kt[i] * y[d] for i, d in enumerate(self.axle_dofs)]
        return M, C, K, kt, ct, static

    def numeric_matrices(self):
        m, c, k, kt, ct, n = self.matrices()
        return (np.asarray(m, dtype=float), np.asarray(c, dtype=float), np.asarray(k, dtype=float),
                np.array(kt, dtype=float), np.array(ct, dtype=float), np.array(n, dtype=float).ravel())

    @property
    def static_axle_loads(self) -> np.ndarray:
        return self.numeric_matrices()[5]


def half_car_as_rigid_bodies(car: HalfCar) -> RigidBodyVehicle:
    """The half-car written in the general description (one body, two axles)."""
    axles = tuple(Axle(position=float(off), mass=car.axle_masses[i],
                       suspension_stiffness=car.suspension_stiffness[i],
                       suspension_damping=car.suspension_damping[i],
                       tyre_stiffness=car.tyre_stiffness[i], tyre_damping=car.tyre_damping[i])
                  for i, off in enumerate(car.axle_offsets))
    return RigidBodyVehicle((RigidBody(car.body_mass, car.pitch_inertia, car.cg_from_front_axle),),
                            axles, name="half-car")
