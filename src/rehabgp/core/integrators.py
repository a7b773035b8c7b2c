"""Fixed-step integrators of the analytic plant (components of kind "integrator").

Each scheme is a small class with its compiled ``step`` and its declared ``order``; the tests
check every registered scheme against its declaration by halving the step. The step kernels take
the state derivative as a function argument; they are inlined at numba's IR level
(``inline="always"``) so that the argument becomes a direct, inlinable call in the cached loop
(a function passed as a run-time value would pin a process-specific pointer in the machine code
and defeat the disk cache). A user's integrator must be declared the same way.
"""

from __future__ import annotations

from numba import njit

from rehabgp.core.components import Integrator

__all__ = ["INTEGRATORS", "RK4", "Euler", "make_integrator"]


@njit(inline="always", error_model="numpy")
def rk4_step(f, t, dt, q1, q2, qd1, qd2, tau1, tau2, a):  # pragma: no cover - compiled
    """One classical Runge-Kutta step with the torque held constant over the step."""
    k1a, k1b, k1c, k1d = f(t, q1, q2, qd1, qd2, tau1, tau2, a)
    hdt = 0.5 * dt
    k2a, k2b, k2c, k2d = f(t + hdt, q1 + hdt * k1a, q2 + hdt * k1b, qd1 + hdt * k1c,
                           qd2 + hdt * k1d, tau1, tau2, a)
    k3a, k3b, k3c, k3d = f(t + hdt, q1 + hdt * k2a, q2 + hdt * k2b, qd1 + hdt * k2c,
                           qd2 + hdt * k2d, tau1, tau2, a)
    k4a, k4b, k4c, k4d = f(t + dt, q1 + dt * k3a, q2 + dt * k3b, qd1 + dt * k3c,
                           qd2 + dt * k3d, tau1, tau2, a)
    w = dt / 6.0
    return (
        q1 + w * (k1a + 2.0 * k2a + 2.0 * k3a + k4a),
        q2 + w * (k1b + 2.0 * k2b + 2.0 * k3b + k4b),
        qd1 + w * (k1c + 2.0 * k2c + 2.0 * k3c + k4c),
        qd2 + w * (k1d + 2.0 * k2d + 2.0 * k3d + k4d),
    )


@njit(inline="always", error_model="numpy")
def euler_step(f, t, dt, q1, q2, qd1, qd2, tau1, tau2, a):  # pragma: no cover - compiled
    """One explicit Euler step with the torque held constant over the step."""
    d1, d2, d3, d4 = f(t, q1, q2, qd1, qd2, tau1, tau2, a)
    return q1 + dt * d1, q2 + dt * d2, qd1 + dt * d3, qd2 + dt * d4


class RK4(Integrator):
    """Classical fourth-order Runge-Kutta (four evaluations of h per step)."""

    order = 4
    name = "rk4"

    def kernels(self):
        return {"step": rk4_step}


class Euler(Integrator):
    """Explicit (forward) Euler, first order."""

    order = 1
    name = "euler"

    def kernels(self):
        return {"step": euler_step}


INTEGRATORS = {"rk4": RK4, "euler": Euler}


def make_integrator(method) -> Integrator:
    """An :class:`Integrator` instance, or a new one from its name ``"rk4"``/``"euler"``."""
    if isinstance(method, Integrator):
        return method
    if isinstance(method, str) and method in INTEGRATORS:
        return INTEGRATORS[method]()
    names = ", ".join(repr(k) for k in INTEGRATORS)
    raise ValueError(f"method must be one of {names} or an Integrator, got {method!r}")
