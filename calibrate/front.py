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


def soft_front(config: Config, state: State, tau_dx: float = 0.5):
    """Soft surge front (m from the inner face of the left wall), temperature tau_dx * dx."""
    return soft_max(state.position[:, 0], tau_dx * config.dx) + 0.5 * config.dx


def make_observer(tau_dx: float):
    """An observe(config, state) function for rollout; hashable, so it can be static."""
    return _Observer(tau_dx)


class _Observer:
    def __init__(self, tau_dx: float):
        self.tau_dx = float(tau_dx)

    def __call__(self, config: Config, state: State):
        if self.tau_dx <= 0:
            return jnp.max(state.position[:, 0]) + 0.5 * config.dx
        return soft_front(config, state, self.tau_dx)

    def __hash__(self):
        return hash(("soft_front", self.tau_dx))

    def __eq__(self, other):
        return isinstance(other, _Observer) and other.tau_dx == self.tau_dx
