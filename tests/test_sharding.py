"""The sharded rollout and forward run (shard_map over particle rows) equal the
single-device ones, and the rollout's gradient does not depend on its checkpointing."""

import pytest
from conftest import run_on_two_host_devices

SCRIPT = r"""
import os
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from jaxsph.integrate import advance, rollout
from jaxsph.scenes import dam_break
from jaxsph.scenes.base import shard
from calibrate.front import make_observer
sc = dam_break(nx=6, precision="float64", dt=2e-4,
               physics_overrides={"integrator": "pc", "continuity": "particle"})
f = jax.jit(rollout, static_argnames=("config", "n_blocks", "observe", "remat", "budget"))
obs = make_observer(0.5)
a, fa, _ = f(sc.config, sc.params, sc.state, sc.walls, n_blocks=20, observe=obs)
s2 = shard(sc, 2)
b, fb, flags = f(s2.config, s2.params, s2.state, s2.walls, n_blocks=20, observe=obs)
assert int(flags) == 0
assert np.abs(np.asarray(a.position) - np.asarray(b.position)).max() < 1e-12
assert np.abs(np.asarray(fa) - np.asarray(fb)).max() < 1e-12
g = jax.grad(lambda cs, s: f(s.config, s.params._replace(cs=cs), s.state, s.walls,
             n_blocks=10, observe=obs)[1][-1], argnums=0)
assert abs(float(g(sc.params.cs, sc)) - float(g(s2.params.cs, s2))) < 1e-10
# With no memory budget the blocks go into checkpointed chunks: the same gradient.
gc = jax.grad(lambda cs, s: f(s.config, s.params._replace(cs=cs), s.state, s.walls,
              n_blocks=10, observe=obs, budget=0)[1][-1], argnums=0)
assert abs(float(gc(sc.params.cs, sc)) - float(g(sc.params.cs, sc))) < 1e-12
# The forward run that rebuilds on demand: the same builds (the condition is global).
h = jax.jit(advance, static_argnames=("config", "n_obs", "obs_every", "observe", "margin"))
c, hc, fc, nc, rc = h(sc.config, sc.params, sc.state, sc.walls, n_obs=60, obs_every=5, observe=obs)
d, hd, fd, nd, rd = h(s2.config, s2.params, s2.state, s2.walls, n_obs=60, obs_every=5, observe=obs)
assert int(fc) == int(fd) == 0 and int(nc) == int(nd) > 1
assert np.abs(np.asarray(c.position) - np.asarray(d.position)).max() < 1e-12
assert np.abs(np.asarray(hc) - np.asarray(hd)).max() < 1e-12
# The step-limit ratios are maxima over all shards: the single-device ones.
assert np.asarray(rc).shape == (60, 3) and np.abs(np.asarray(rc) - np.asarray(rd)).max() < 1e-12
# Rebuilding before every step (the driver's fallback): one build a step, sharded too.
kw = dict(n_obs=60, obs_every=5, observe=obs, margin=float("inf"))
e, he, fe, ne, _ = h(sc.config, sc.params, sc.state, sc.walls, **kw)
g2, hg, fg, ng, _ = h(s2.config, s2.params, s2.state, s2.walls, **kw)
assert int(fe) == int(fg) == 0 and int(ne) == int(ng) == 301  # and the first table
assert np.abs(np.asarray(e.position) - np.asarray(g2.position)).max() < 1e-12
assert np.abs(np.asarray(e.position) - np.asarray(c.position)).max() < 1e-10
# The XSPH continuity all-gathers v_hat over the shards, and the Verlet step's third
# pass the velocity change: the same runs again, each alone and both (the `les`
# preset's), each another run than the paper's.
for override in ({"integrator": "pc", "continuity": "xsph"},
                 {"integrator": "verlet", "continuity": "particle"}, {}):
    sx = dam_break(nx=6, precision="float64", dt=2e-4, physics_overrides=override)
    ax, fax, _ = f(sx.config, sx.params, sx.state, sx.walls, n_blocks=20, observe=obs)
    sx2 = shard(sx, 2)
    bx, fbx, flx = f(sx2.config, sx2.params, sx2.state, sx2.walls, n_blocks=20, observe=obs)
    assert int(flx) == 0
    assert np.abs(np.asarray(ax.density) - np.asarray(bx.density)).max() < 1e-9
    assert np.abs(np.asarray(ax.position) - np.asarray(bx.position)).max() < 1e-12
    assert np.abs(np.asarray(ax.position) - np.asarray(a.position)).max() > 1e-9
print("ok")
"""


@pytest.mark.slow
def test_sharded_runs_and_gradient_equal_single_device():
    run_on_two_host_devices(SCRIPT)
