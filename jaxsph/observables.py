"""Differentiable surge-front measures.

The raw front (largest fluid x) sends its whole gradient to one particle and changes
owner discontinuously. ``soft_front`` replaces the maximum with the Boltzmann
(softmax-weighted) mean at a temperature ``tau`` (m):

    x_f = sum_a x_a exp(x_a / tau) / sum_a exp(x_a / tau),

which is smooth, spreads its gradient over the few leading particles, never exceeds
the maximum and tends to it as tau -> 0.

[decision] Not the log-sum-exp tau log sum_a exp(x_a / tau): that one lies above the
maximum by up to tau log N, where N is the number of particles level with the
leader. At the start the column's face holds 2 nx particles at the same x, so at
tau = 0.5 dx it put the front 1.8 dx ahead (Z = 1.09 instead of 1.00 at nx = 20),
and less once the tip has thinned: a bias that changes with time, which a fit can
only absorb into a slower front (larger C_S or t0). The Boltzmann mean is exact for
a level face; behind a lattice-like tip (columns dx apart) it lies
dx e^(-dx/tau) / (1 - e^(-dx/tau)) below the maximum: 0.16 dx at tau = 0.5 dx.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxsph.state import Config, State


def soft_max(x, tau):
    """Boltzmann mean sum x e^(x/tau) / sum e^(x/tau), computed stably: <= max(x),
    equal to it when the leaders are level, and tending to it as tau -> 0."""
    m = jax.lax.stop_gradient(jnp.max(x))
    w = jnp.exp((x - m) / tau)
    return jnp.sum(w * x) / jnp.sum(w)


def soft_front(config: Config, state: State, *, tau_dx: float = 0.5):
    """Soft surge front (m from the inner face of the left wall), temperature tau_dx * dx."""
    return soft_max(state.position[:, 0], tau_dx * config.dx) + 0.5 * config.dx


def leading_front(config: Config, state: State):
    """The leading particle's x plus dx / 2 (m): the raw front."""
    return jnp.max(state.position[:, 0]) + 0.5 * config.dx


def quantile_front(config: Config, state: State, count: int):
    """The position (m) beyond which ``count`` particles lie: the count-th largest x
    plus dx / 2 (jax.lax.top_k). At count = 2 nx it is the column's face at the start
    (Z = 1 exactly) and, later, the front of a layer about two particles thick; it
    ignores the few particles that lead the tip."""
    return jax.lax.top_k(state.position[:, 0], count)[0][-1] + 0.5 * config.dx


def residual_height(config: Config, state: State, *, tau_dx: float = 0.5):
    """Soft height (m) of the water column at the left wall.

    The Boltzmann mean of particle height y, weighted towards the particles within
    two spacings of the wall, plus dx / 2:

        H = sum_a w_a y_a e^(y_a/tau) / sum_a w_a e^(y_a/tau) + dx/2,
        w_a = sigmoid((2 dx - x_a) / dx),   tau = tau_dx dx.

    Like soft_max it is exact for a level top row (a still column of depth D gives D
    minus the lattice offset, 0.157 dx at tau = 0.5 dx), where a log-sum-exp would lie
    tau log(sum w) above the top.
    """
    x, y = state.position[:, 0], state.position[:, 1]
    tau = tau_dx * config.dx
    z = y / tau + jax.nn.log_sigmoid((2.0 * config.dx - x) / config.dx)
    m = jax.lax.stop_gradient(jnp.max(z))
    w = jnp.exp(z - m)
    return jnp.sum(w * y) / jnp.sum(w) + 0.5 * config.dx


#: Front definitions (Observer's ``front``): soft maximum (the default), leading
#: particle, count-th largest x.
# [decision] The soft maximum at 0.5 dx stays the default. Over 8 members jittered by
# 0.05 dx (2D nx = 10 `les`, C_S = 0.13) its spread at the last three Koshizuka & Oka
# points is 0.05-0.10 in Z, the leading particle's, and below the data's stated error
# there (0.26-0.32); the 2 nx quantile spreads 2-5x less but lags the data by 0.6-0.8
# in Z (0.4-0.5 over the window): a bias no C_S or t0 of the tip's physics removes.
FRONTS = ("soft", "max", "quantile")


class Observer:
    """observe(config, state) for rollout: a tuple with the front (m), then, with
    ``height``, the residual height at the left wall (m), then the value of each of
    ``gauges`` (jaxsph.gauges, checked against the scene; Pa or m). Hashable, so it
    can be a static argument.

    front: "soft" (soft_front at tau_dx), "max" (leading_front) or "quantile"
    (quantile_front with ``count`` particles ahead).
    """

    def __init__(self, *, front: str = "soft", tau_dx: float = 0.5, count: int = 0,
                 height: bool = False, gauges: tuple = ()):  # fmt: skip
        if front not in FRONTS:
            raise ValueError(f"unknown front {front!r}; choose from {', '.join(FRONTS)}")
        if front == "quantile" and count < 1:
            raise ValueError("the quantile front needs count >= 1 particles ahead")
        self.key = (front, float(tau_dx), int(count), bool(height), tuple(gauges))

    @property
    def names(self) -> tuple[str, ...]:
        """What each entry of the observed tuple is: front, height, the gauges' names."""
        _, _, _, height, gauges = self.key
        return ("front",) + (("height",) if height else ()) + tuple(g.name for g in gauges)

    def __call__(self, config: Config, state: State):
        front, tau_dx, count, height, gauges = self.key
        if front == "max" or (front == "soft" and tau_dx <= 0):
            f = leading_front(config, state)
        elif front == "quantile":
            f = quantile_front(config, state, count)
        else:
            f = soft_front(config, state, tau_dx=tau_dx)
        out = (f, residual_height(config, state)) if height else (f,)
        return out + tuple(jnp.asarray(g(config, state), f.dtype) for g in gauges)

    def __hash__(self):
        return hash(("observer",) + self.key)

    def __eq__(self, other):
        return isinstance(other, Observer) and other.key == self.key


def make_observer(tau_dx: float):
    """An observe(config, state) function for rollout; hashable, so it can be static."""
    return _Observer(tau_dx)


class _Observer:
    def __init__(self, tau_dx: float):
        self.tau_dx = float(tau_dx)

    def __call__(self, config: Config, state: State):
        if self.tau_dx <= 0:
            return jnp.max(state.position[:, 0]) + 0.5 * config.dx
        return soft_front(config, state, tau_dx=self.tau_dx)

    def __hash__(self):
        return hash(("soft_front", self.tau_dx))

    def __eq__(self, other):
        return isinstance(other, _Observer) and other.tau_dx == self.tau_dx
