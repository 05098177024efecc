import jax

# Physics checks compare against analytic answers and finite differences: float64.
jax.config.update("jax_enable_x64", True)
