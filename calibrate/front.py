"""Differentiable surge-front measures.

The raw front (largest fluid x) sends its whole gradient to one particle and changes
owner discontinuously. ``soft_front`` replaces the maximum with a log-sum-exp at a
temperature ``tau`` (m):

    x_f = tau log sum_a exp(x_a / tau),

which is smooth, lies between the maximum and the maximum + tau log N, and tends to
it as tau -> 0. Gradients spread over the few leading particles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxsph.state import Config, State


def soft_max(x, tau):
    """tau log sum exp(x / tau), computed stably; tends to max(x) as tau -> 0."""
    m = jax.lax.stop_gradient(jnp.max(x))
    return m + tau * jnp.log(jnp.sum(jnp.exp((x - m) / tau)))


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
