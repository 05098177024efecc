"""Smoothing kernels: the M4 cubic spline (paper eq. 19) and the Wendland wall kernel.

All functions are pure and elementwise in ``q = r / h``; they broadcast over any
array shape, so the same code serves a single pair, an (N, K) neighbour table or a
vmapped ensemble.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

#: Normalisation of the M4 spline with support 2h, so that W integrates to 1 (eq. 2).
SIGMA = {1: 2.0 / 3.0, 2: 10.0 / (7.0 * math.pi), 3: 1.0 / math.pi}


def cubic_spline(q, h, dim: int):
    """M4 cubic spline W(q) of eq. (19), in 1/m^dim.

    W = sigma_d / h^d * (1 - 1.5 q^2 + 0.75 q^3) for q < 1, 0.25 (2 - q)^3 for
    1 <= q < 2, and 0 beyond. ``q`` is r / h (dimensionless), ``h`` in metres.
    """
    s = SIGMA[dim] / h**dim
    inner = 1.0 - 1.5 * q**2 + 0.75 * q**3
    outer = 0.25 * jnp.clip(2.0 - q, 0.0) ** 3
    return s * jnp.where(q < 1.0, inner, outer)


def cubic_spline_dr(q, h, dim: int):
    """dW/dr of the cubic spline, in 1/m^(dim+1); zero at q = 0 and for q >= 2.

    The gradient with respect to the first particle is ``dW/dr * r_ab / |r_ab|``.
    """
    s = SIGMA[dim] / h ** (dim + 1)
    inner = -3.0 * q + 2.25 * q**2
    outer = -0.75 * jnp.clip(2.0 - q, 0.0) ** 2
    return s * jnp.where(q < 1.0, inner, outer)


def wendland_wall(q):
    """Dimensionless wall-force profile W_MK(q) of Monaghan & Kajtar (2009).

    (1.77 / 32) (1 + 2.5 q + 2 q^2) (2 - q)^5 for q < 2, zero beyond; 1.77 at q = 0.
    """
    t = jnp.clip(2.0 - q, 0.0)
    return (1.77 / 32.0) * (1.0 + 2.5 * q + 2.0 * q**2) * t**5
