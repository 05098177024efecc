"""The cubic spline is normalised and its derivative is the derivative of W."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsph.kernel import cubic_spline, cubic_spline_dr


@pytest.mark.parametrize("dim", [2, 3])
def test_kernel_integrates_to_one(dim):
    h = 0.7
    n = 120 if dim == 2 else 60
    ax = (np.arange(n) + 0.5) * (4.2 * h / n) - 2.1 * h
    grids = np.meshgrid(*([ax] * dim), indexing="ij")
    r = np.sqrt(sum(g**2 for g in grids))
    total = float(jnp.sum(cubic_spline(r / h, h, dim))) * (4.2 * h / n) ** dim
    assert abs(total - 1.0) < 2e-3


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_kernel_derivative_matches_autodiff(dim):
    h = 0.013
    r = jnp.linspace(1e-4, 2.2 * h, 301)
    auto = jax.vmap(jax.grad(lambda x: cubic_spline(x / h, h, dim)))(r)
    np.testing.assert_allclose(cubic_spline_dr(r / h, h, dim), auto, rtol=1e-10, atol=1e-8)
    # Support ends at 2h.
    assert float(cubic_spline(jnp.asarray(2.0), h, dim)) == 0.0
