"""The rover: a kinematic bicycle, a cubic-spline reference path, and linear MPC tracking with OSQP.

State ``x = (px, py, yaw, v)``, input ``u = (a, steer)``, wheelbase ``L``, step ``dt``::

    px+ = px + dt v cos(yaw)        py+ = py + dt v sin(yaw)
    yaw+ = yaw + dt g v tan(steer) / L                 v+ = v + dt a

``g`` is the yaw-rate gain, 1 for the nominal model. The uncertainty of the scenario is a bounded
perturbation of the yaw dynamics: the gain ``g`` in ``[1 - w, 1 + w]`` and an additive yaw-rate
disturbance in ``[-b, b]`` (slip on loose soil, a slope pushing the heading), both unknown but held over
the horizon that a reachable tube certifies. :class:`PerturbedBicycle` samples the nonlinear step under
them (the tubes of the scenario, and its ground truth).

**Linearization.** About ``(xb, ub)`` the step is ``x+ = A x + B u + c`` with the Jacobians ``A``, ``B`` and
``c = f(xb, ub) - A xb - B ub``. For reachability the affine term rides as a third input fixed at 1, so the
step is the uncertain linear system ``x+ = Lambda_A x + Lambda_B [a, steer, 1]`` of
:mod:`reach.intervals`, the entries of the yaw row scaled by ``[1 - w, 1 + w]``: the paper's local
approximation (``--dynamics linearized`` of the scenario). Frozen over a 3 s turn it drifts from the
nonlinear trajectory by meters, which only the independent scaling of every entry hides.

**MPC.** Linear time-varying MPC on the deviation from the reference, linearized along the reference: for
a horizon of ``N`` steps, minimize ``sum dx_k' Q dx_k + du_k' R du_k`` (plus ``Qf`` at the end) subject to
``dx_{k+1} = A_k dx_k + B_k du_k`` and the input bounds, a sparse QP solved by OSQP each step. The
reference speed and steering (``atan(L * curvature)``) make the reference a trajectory of the nominal model,
so the deviation dynamics have no affine term.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from reach.intervals import IntervalMatrix, UncertainLinearSystem

__all__ = ["MPC", "Bicycle", "Path", "PerturbedBicycle", "reference_path", "track"]


def wrap(a: ArrayLike) -> Any:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Bicycle:
    wheelbase: float = 1.2
    dt: float = 0.2
    max_accel: float = 1.0
    max_steer: float = 0.6
    yaw_uncertainty: float = 0.2  # w: the yaw-rate gain lies in [1 - w, 1 + w]
    yaw_drift: float = 0.05  # b: an unknown yaw-rate disturbance in [-b, b] rad/s (slip, terrain)

    def step(self, x: ArrayLike, u: ArrayLike, *, gain: float = 1.0) -> NDArray[np.float64]:
        px, py, yaw, v = np.asarray(x, dtype=float)
        a, d = np.asarray(u, dtype=float)
        dt, L = self.dt, self.wheelbase
        return np.array([px + dt * v * math.cos(yaw), py + dt * v * math.sin(yaw),
                         yaw + dt * gain * v * math.tan(d) / L, v + dt * a])

    def rollouts(self, x0: ArrayLike, controls: ArrayLike, rng: np.random.Generator, k: int) -> NDArray[np.float64]:
        """``k`` trajectories of the *nonlinear* bicycle from ``x0`` under ``controls`` ``(T, 2)``, shape
        ``(k, T+1, 4)``, each under its own perturbation (:class:`PerturbedBicycle`)."""
        if k < 1:
            raise ValueError("k must be >= 1")
        model = PerturbedBicycle(self)
        return model.propagate(model.sample(rng, k), x0, controls)

    def jacobians(self, xb: ArrayLike, ub: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                                                NDArray[np.float64]]:
        """``A``, ``B``, ``c`` of the step linearized about ``(xb, ub)`` (nominal gain)."""
        _, _, yaw, v = np.asarray(xb, dtype=float)
        _, d = np.asarray(ub, dtype=float)
        dt, L = self.dt, self.wheelbase
        A = np.eye(4)
        A[0, 2], A[0, 3] = -dt * v * math.sin(yaw), dt * math.cos(yaw)
        A[1, 2], A[1, 3] = dt * v * math.cos(yaw), dt * math.sin(yaw)
        A[2, 3] = dt * math.tan(d) / L
        B = np.zeros((4, 2))
        B[2, 1] = dt * v / (L * math.cos(d) ** 2)
        B[3, 0] = dt
        c = self.step(xb, ub) - A @ np.asarray(xb, dtype=float) - B @ np.asarray(ub, dtype=float)
        return A, B, c

    def uncertain_system(self, xb: ArrayLike, ub: ArrayLike) -> UncertainLinearSystem:
        """The step about ``(xb, ub)`` as ``x+ = Lambda_A x + Lambda_B [a, steer, 1]``, the yaw row's entries
        (its increment over ``yaw``) scaled by ``[1 - w, 1 + w]`` and the disturbance ``dt * [-b, b]`` added
        to its affine entry."""
        A, B, c = self.jacobians(xb, ub)
        Bc = np.column_stack([B, c])
        w = self.yaw_uncertainty
        a_lo, a_hi, b_lo, b_hi = A.copy(), A.copy(), Bc.copy(), Bc.copy()
        # yaw+ = yaw + increment; the increment (every other yaw-row entry) carries the gain
        for M_lo, M_hi, M in ((a_lo, a_hi, A), (b_lo, b_hi, Bc)):
            row = M[2].copy()
            if M is A:
                row[2] -= 1.0  # the identity part is not scaled
            lo, hi = np.minimum(row * (1 - w), row * (1 + w)), np.maximum(row * (1 - w), row * (1 + w))
            if M is A:
                lo[2] += 1.0
                hi[2] += 1.0
            M_lo[2], M_hi[2] = lo, hi
        b_lo[2, 2] -= self.dt * self.yaw_drift
        b_hi[2, 2] += self.dt * self.yaw_drift
        return UncertainLinearSystem(IntervalMatrix(a_lo, a_hi), IntervalMatrix(b_lo, b_hi))


@dataclass(frozen=True)
class PerturbedBicycle:
    """The rover's uncertain dynamics as sampled dynamics: the nonlinear bicycle under the perturbation.

    A sample is one perturbation ``(g, b)``: the yaw-rate gain ``g`` uniform in ``[1 - w, 1 + w]`` and the
    yaw-rate disturbance ``b`` uniform in ``[-b_max, b_max]``, both held over the horizon (unknown but fixed
    over the 3 s certified, as the uncertain parameter of the paper's Example 1: a soil's slip, a slope
    pushing the heading). :meth:`propagate` runs the nonlinear step under each. It has the ``sample`` and
    ``propagate`` of :class:`reach.intervals.UncertainLinearSystem`, so the statistical tubes of
    :mod:`reach.statistical` take either: this one has no linearization error, so a tube of it misses the
    true spread only by its sampling (the fast tube's ``p = 0.95`` leaves room for that), where the
    linearized interval system, frozen over a 3 s turn, turns less than the bicycle and misses most of the
    true spread (its independent entries make it wider, which hides that on gentle routes).
    """

    model: Bicycle

    def sample(self, rng: np.random.Generator, k: int) -> NDArray[np.float64]:
        """``k`` perturbations ``(g, b)``, shape ``(k, 2)``."""
        if k < 1:
            raise ValueError("k must be >= 1")
        w, b = self.model.yaw_uncertainty, self.model.yaw_drift
        return np.column_stack([rng.uniform(1 - w, 1 + w, k), rng.uniform(-b, b, k)])

    def propagate(self, params: NDArray[np.float64], x0: ArrayLike, controls: ArrayLike | None = None,
                  steps: int | None = None) -> NDArray[np.float64]:
        """States ``(k, T+1, 4)`` under each perturbation of ``params`` ``(k, 2)`` and ``controls`` ``(T, 2)``."""
        if controls is None:
            raise ValueError("the bicycle has inputs: give the control sequence")
        u = np.asarray(controls, dtype=float).reshape(-1, 2)
        params = np.asarray(params, dtype=float).reshape(-1, 2)
        k, dt, L = params.shape[0], self.model.dt, self.model.wheelbase
        gain, drift = params[:, 0], params[:, 1]
        out = np.empty((k, u.shape[0] + 1, 4))
        x = np.broadcast_to(np.asarray(x0, dtype=float), (k, 4)).copy()
        out[:, 0] = x
        for t, (a, d) in enumerate(u):
            px, py, yaw, v = x.T
            x = np.column_stack([px + dt * v * np.cos(yaw), py + dt * v * np.sin(yaw),
                                 yaw + dt * (gain * v * math.tan(d) / L + drift), v + dt * a])
            out[:, t + 1] = x
        return out


@dataclass(frozen=True)
class Path:
    """A reference sampled every ``ds`` meters: positions, heading, curvature, arc length."""

    x: NDArray[np.float64]
    y: NDArray[np.float64]
    yaw: NDArray[np.float64]
    curvature: NDArray[np.float64]
    s: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.x.size)

    def cross_track(self, px: float, py: float, i: int) -> float:
        """Signed distance from the point to the path's tangent line at sample ``i`` (left positive)."""
        return float(-(px - self.x[i]) * math.sin(self.yaw[i]) + (py - self.y[i]) * math.cos(self.yaw[i]))

    def nearest(self, px: float, py: float, start: int = 0, window: int = 60) -> int:
        end = min(len(self), start + window)
        d = (self.x[start:end] - px) ** 2 + (self.y[start:end] - py) ** 2
        return start + int(np.argmin(d))


def reference_path(waypoints: ArrayLike, *, ds: float = 0.25) -> Path:
    """A cubic spline through ``waypoints`` ``(k, 2)``, parameterized by chord length, resampled every ``ds``."""
    from scipy.interpolate import CubicSpline

    w = np.asarray(waypoints, dtype=float)
    if w.ndim != 2 or w.shape[1] != 2 or len(w) < 2:
        raise ValueError("waypoints must be (k >= 2, 2)")
    chord = np.r_[0.0, np.cumsum(np.hypot(*np.diff(w, axis=0).T))]
    if (np.diff(chord) <= 0).any():
        raise ValueError("consecutive waypoints must differ")
    sx, sy = CubicSpline(chord, w[:, 0]), CubicSpline(chord, w[:, 1])
    t = np.arange(0.0, chord[-1], ds / 2)  # fine, then resample by arc length
    px, py = sx(t), sy(t)
    arc = np.r_[0.0, np.cumsum(np.hypot(np.diff(px), np.diff(py)))]
    s = np.arange(0.0, arc[-1], ds)
    tt = np.interp(s, arc, t)
    dx, dy, ddx, ddy = sx(tt, 1), sy(tt, 1), sx(tt, 2), sy(tt, 2)
    k = (dx * ddy - dy * ddx) / np.maximum((dx * dx + dy * dy) ** 1.5, 1e-12)
    return Path(sx(tt), sy(tt), np.unwrap(np.arctan2(dy, dx)), k, s)


@dataclass
class MPC:
    """Linear time-varying MPC about the reference (see the module docstring), solved with OSQP."""

    model: Bicycle
    horizon: int = 10
    speed: float = 1.5
    q: tuple[float, float, float, float] = (2.0, 2.0, 1.0, 0.5)
    r: tuple[float, float] = (0.1, 0.5)
    qf_scale: float = 5.0
    last_plan: dict[str, NDArray[np.float64]] = field(default_factory=dict)

    def reference(self, path: Path, i0: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """States and inputs of the reference over the horizon, starting at path index ``i0``."""
        n = self.horizon
        ds = float(path.s[1] - path.s[0]) if len(path) > 1 else 1.0
        step = self.speed * self.model.dt / ds
        idx = np.minimum(np.round(i0 + step * np.arange(n + 1)).astype(int), len(path) - 1)
        xr = np.column_stack([path.x[idx], path.y[idx], path.yaw[idx], np.full(n + 1, self.speed)])
        ur = np.column_stack([np.zeros(n), np.arctan(self.model.wheelbase * path.curvature[idx[:-1]])])
        return xr, ur

    def solve(self, x: ArrayLike, path: Path, i0: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(controls (N, 2), predicted states (N+1, 4))`` of the optimal plan from state ``x``."""
        import osqp
        from scipy import sparse

        m, n_x, n_u, N = self.model, 4, 2, self.horizon
        xr, ur = self.reference(path, i0)
        dx0 = np.asarray(x, dtype=float) - xr[0]
        dx0[2] = wrap(dx0[2])
        Q, R = np.diag(self.q), np.diag(self.r)
        P = sparse.block_diag([*[sparse.csc_matrix(Q)] * N, sparse.csc_matrix(Q * self.qf_scale),
                               *[sparse.csc_matrix(R)] * N], format="csc")
        nz = (N + 1) * n_x + N * n_u
        # equalities: dx_0 = dx0; dx_{k+1} - A_k dx_k - B_k du_k = 0
        Aeq = sparse.lil_matrix(((N + 1) * n_x, nz))
        Aeq[:n_x, :n_x] = np.eye(n_x)
        for k in range(N):
            A, B, _ = m.jacobians(xr[k], ur[k])
            r0 = (k + 1) * n_x
            Aeq[r0:r0 + n_x, r0:r0 + n_x] = np.eye(n_x)
            Aeq[r0:r0 + n_x, k * n_x:(k + 1) * n_x] = -A
            Aeq[r0:r0 + n_x, (N + 1) * n_x + k * n_u:(N + 1) * n_x + (k + 1) * n_u] = -B
        beq = np.zeros((N + 1) * n_x)
        beq[:n_x] = dx0
        # input bounds on u = ur + du
        Ain = sparse.hstack([sparse.csc_matrix((N * n_u, (N + 1) * n_x)), sparse.eye(N * n_u)])
        umin = np.tile([-m.max_accel, -m.max_steer], N) - ur.ravel()
        umax = np.tile([m.max_accel, m.max_steer], N) - ur.ravel()
        A_all = sparse.vstack([Aeq.tocsc(), Ain], format="csc")
        lo, hi = np.r_[beq, umin], np.r_[beq, umax]
        prob = osqp.OSQP()
        prob.setup(P, np.zeros(nz), A_all, lo, hi, verbose=False, eps_abs=1e-5, eps_rel=1e-5, polishing=True)
        res = prob.solve(raise_error=False)  # a failed solve is reported below, with its status
        if res.x is None or res.info.status_val not in (1, 2):  # solved, or solved inaccurately
            raise RuntimeError(f"MPC QP not solved: {res.info.status}")
        z = res.x
        du = z[(N + 1) * n_x:].reshape(N, n_u)
        dxs = z[:(N + 1) * n_x].reshape(N + 1, n_x)
        u = np.clip(ur + du, [-m.max_accel, -m.max_steer], [m.max_accel, m.max_steer])
        self.last_plan = {"u": u, "x": xr + dxs}
        return u, xr + dxs


@dataclass(frozen=True)
class Track:
    states: NDArray[np.float64]  # (T+1, 4)
    controls: NDArray[np.float64]  # (T, 2)
    plans: list[NDArray[np.float64]]  # the MPC's planned controls at each step, (N, 2) each
    cross_track: NDArray[np.float64]  # distance to the path at each state
    gain: float


def track(path: Path, mpc: MPC, *, steps: int | None = None, gain: float = 1.0,
          x0: ArrayLike | None = None) -> Track:
    """Follow ``path`` with ``mpc`` on the nonlinear bicycle with yaw-rate gain ``gain``, until its end."""
    m = mpc.model
    x = np.array([path.x[0], path.y[0], path.yaw[0], 0.0] if x0 is None else x0, dtype=float)
    limit = steps if steps is not None else int(1.5 * path.s[-1] / (mpc.speed * m.dt)) + 20
    states, controls, plans, cte = [x], [], [], []
    i = 0
    for _ in range(limit):
        i = path.nearest(x[0], x[1], start=i)
        cte.append(abs(path.cross_track(x[0], x[1], i)))
        if i >= len(path) - 2:
            break
        u_plan, _ = mpc.solve(x, path, i)
        x = m.step(x, u_plan[0], gain=gain)
        states.append(x)
        controls.append(u_plan[0])
        plans.append(u_plan)
    i = path.nearest(x[0], x[1], start=i)
    cte.append(abs(path.cross_track(x[0], x[1], i)))
    return Track(np.array(states), np.array(controls).reshape(-1, 2), plans, np.array(cte[:len(states)]), gain)
