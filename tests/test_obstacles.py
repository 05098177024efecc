"""Obstacles: boxes of particles whose density follows from the fluid around them
(Physics.obstacle: by summation, the default, or Adami, Hu & Adams 2012's extrapolated
pressure). Still water around one stays at rest and keeps its hydrostatic pressure on
the obstacle's top; a surge does not enter it.

Measured (the shipped still tank, 10 particles across the depth H0 = 0.146 m, a box
4 x 5 dx on the bed, `sph`, float64, started on the lattice, to 0.5 s): max |v| /
sqrt(g H0) = 1.2e-4 by summation (5.8e-5 extrapolated), and the gauge on the box's top
reads 708.6-716.2 Pa against rho0 g (H0 - 0.073 m) = 716.1 Pa. The 2D nx = 10 dam
break against a box 3 x 5 dx at x = 2.5 L put 1-2 particles inside it from t = 0.35 s
without the reflection out of the box (boundary.reflect_into_fluid_side), none with it.
"""

import jax
import numpy as np
import pytest

import jaxsph
from jaxsph import casefile
from jaxsph.driver import simulate
from jaxsph.scenes.tank import Block, obstacle_particles

BOX_TOML = "\n[[obstacle]]\nposition = [0.1168, 0.0]\nsize = [0.0584, 0.073]\n"


def _case(name: str, *, particles: int, extra: str, model: str = "les"):
    text = open(casefile.shipped()[name]).read()
    text = text.replace("particles = 20", f"particles = {particles}")
    text = text.replace('precision = "float32"', 'precision = "float64"')
    text = text.replace('name = "les"', f'name = "{model}"')
    return casefile.loads(text + extra, source=name)


def test_obstacle_on_the_bed_continues_through_it():
    dx = 0.0146
    pts = obstacle_particles(Block(lo=(0.1168, 0.0), size=(0.0584, 0.073)), dx=dx,
                             planes=((1, 0.0, 1),), h=1.3 * dx)  # fmt: skip
    assert len(pts) == 4 * (5 + 3)  # 3 layers (2h) below the bed: the obstacle's image
    np.testing.assert_allclose([pts[:, 1].min(), pts[:, 1].max()], [-2.5 * dx, 4.5 * dx])


@pytest.mark.slow
def test_still_water_around_an_obstacle_stays_at_rest(tmp_path):
    scene = _case("hydrostatic_2d.toml", particles=10, extra=BOX_TOML, model="sph").scene()
    c = scene.config
    assert c.n_solid == 32 and c.n_fluid == 200 - 20  # the box is cut out of the water
    writer = jaxsph.Writer(str(tmp_path / "run.h5"), scene=scene)
    res = simulate(scene, t_end=0.2, save_every=0.1, writer=writer, keep_frames=True)
    writer.close()
    v_ref = np.sqrt(9.81 * 0.146)
    for f in res.frames:
        assert np.max(np.linalg.norm(f["velocity"], axis=1)) < 0.002 * v_ref, f["t"]
    # "middle" stands on the box's top, 0.073 m under the surface.
    p_top = res.gauges["middle"]
    assert np.all(np.abs(p_top / (1000.0 * 9.81 * 0.073) - 1.0) < 0.02), p_top
    run = jaxsph.read(str(tmp_path / "run.h5"))
    assert np.sum(run.kind == 3) == 32 and np.sum(run.kind == 0) == 180


@pytest.mark.slow
@pytest.mark.parametrize("backstop", [False, True])
def test_a_surge_does_not_enter_an_obstacle(backstop):
    box = "\n[[obstacle]]\nposition = [0.365, 0.0]\nsize = [0.0438, 0.073]\n"
    physics = f"\n[model.physics]\nobstacle_backstop = {str(backstop).lower()}\n"
    scene = _case("dam_break_2d.toml", particles=10, extra=box + physics).scene()
    assert scene.config.physics.obstacle_backstop is backstop
    res = simulate(scene, t_end=0.4, save_every=0.05, keep_frames=True)
    lo, hi = np.array([0.365, 0.0]), np.array([0.365 + 0.0438, 0.073])
    for f in res.frames:
        inside = np.all((f["position"] > lo) & (f["position"] < hi), axis=1)
        assert not inside.any(), f["t"]
    assert res.front_x[-1] > hi[0]  # the surge went over the box


def test_an_obstacle_neighbour_overflow_grows_its_capacity_by_name():
    from jaxsph.driver import adapt
    from jaxsph.neighbors import Overflow

    box = "\n[[obstacle]]\nposition = [0.0973, 0.0]\nsize = [0.073, 0.073]\n"  # 3 x 3 dx
    config = _case("hydrostatic_2d.toml", particles=6, extra=box).scene().config
    grown, what = adapt(config, int(Overflow.SOLID_NEIGHBOR))
    assert grown.ks_cap > config.ks_cap
    assert what.startswith("SOLID_NEIGHBOR_OVERFLOW: obstacle-neighbour capacity")


def test_the_scene_builders_box_is_the_case_files():
    """hydrostatic(obstacles=...) in units of L builds the case file's box (BOX_TOML):
    the same obstacle particles and the same water cut out of it."""
    from jaxsph.scenes import hydrostatic
    from jaxsph.stability import BOX

    built = hydrostatic(nx=10, model="sph", precision="float64", obstacles=BOX)
    filed = _case("hydrostatic_2d.toml", particles=10, extra=BOX_TOML, model="sph").scene()
    assert built.config.n_solid == filed.config.n_solid == 32
    assert built.config.n_fluid == filed.config.n_fluid == 180
    np.testing.assert_allclose(
        np.sort(np.asarray(built.state.position), axis=0),
        np.sort(np.asarray(filed.state.position), axis=0),
        atol=1e-12,
    )


@pytest.mark.parametrize("box, what", [
    ((((0.8, 0.0), (0.45, 0.5)),), "whole number of dx"),
    ((((1.8, 0.0), (0.4, 0.5)),), "outside the tank"),
    ((((0.8, 0.0, 0.0), (0.4, 0.5)),), "2 numbers"),
])  # fmt: skip
def test_the_scene_builder_refuses_a_bad_box(box, what):
    from jaxsph.scenes import hydrostatic

    with pytest.raises(ValueError, match=what):
        hydrostatic(nx=10, obstacles=box)


def test_a_particle_inside_the_box_counts_as_outside():
    from jaxsph.scenes import hydrostatic
    from jaxsph.stability import BOX, outside

    sc = hydrostatic(nx=10, obstacles=BOX)
    x = np.asarray(sc.state.position, float).copy()
    frame = {"position": x}
    assert outside(sc.meta, frame, 0.0, sc.config.obstacles) == 0
    x[0] = (0.14, 0.03)  # inside the box [0.1168, 0.1752] x [0, 0.073]
    assert outside(sc.meta, frame, 0.0, sc.config.obstacles) == 1
    assert outside(sc.meta, frame, 0.0) == 0  # the tank alone does not see it
    x32 = x.astype(np.float32)
    lo, hi = sc.config.obstacles[0]
    x32[0] = (np.float32(lo[0]), 0.03)  # on the box's upstream face, as float32 stores it
    assert outside(sc.meta, {"position": x32}, 0.0, sc.config.obstacles) == 0
    x32[0, 0] = np.nextafter(np.float32(lo[0]), np.float32(1.0))  # one ulp inside
    assert outside(sc.meta, {"position": x32}, 0.0, sc.config.obstacles) == 1


def test_a_float32_particle_on_a_side_wall_is_inside_and_one_step_beyond_is_not():
    from jaxsph.scenes import dam_break
    from jaxsph.stability import outside

    sc = dam_break(dim=3, nx=20, precision="float32")  # the slab: 0.0292 m wide
    x = np.asarray(sc.state.position, np.float32).copy()
    frame = {"position": x}
    assert outside(sc.meta, frame, 0.0) == 0
    wall = np.float32(sc.meta["tank_width"])  # a float32 run's particle can sit exactly here
    assert float(wall) > sc.meta["tank_width"]
    x[0, 2] = wall
    assert outside(sc.meta, frame, 0.0) == 0
    x[0, 2] = np.nextafter(wall, np.float32(1.0))
    assert outside(sc.meta, frame, 0.0) == 1
    x[0, 2] = -np.float32(1e-9)
    assert outside(sc.meta, frame, 0.0) == 1


@pytest.mark.slow
def test_settled_water_around_a_box_stays_at_rest_for_10_s_in_xsph():
    """The settled tank with the box, float64, for 10 s of the paper's `xsph` equations,
    with the obstacle's density by summation (the default) and without the backstop
    (seed 0 settles without it; with it, the matrix's rows): max |v| stays below the
    matrix's bar (docs/stability.md, `--box`) and the bed pressure does not move. With
    the extrapolated pressure the same tank reached 9.3 sqrt(g H0)
    (docs/stability_box.json); by summation it stays below 4e-7, and its bed pressure
    holds to 2e-8 of rho0 g H0. The bed pressure's offset from rho0 g H0 is the
    packing's, a statistic of its disorder (0.5-4.7 % across the matrix's seeds; 1.6 %
    for the packing this test gets on the project's CPU), so the test bounds its drift,
    not its offset."""
    from jaxsph.stability import BOX, V_BAR, run_case

    row = run_case(dict(kind="still", dim=2, nx=10, model="xsph", precision="float64",
                        t_end=10.0, scene={"obstacles": BOX, "settle": True,
                                           "settle_densities": "continuity",
                                           "physics_overrides": {"obstacle_backstop": False}}),
                   frame_every=0.5)  # fmt: skip
    assert row["error"] is None
    assert row["max_v"] < 0.01 * V_BAR, row["vmax_over_sqrt_gH0"]
    p_bed = np.asarray(row["bed_pressure_over_rho_g_H0"])
    assert np.ptp(p_bed) < 1e-4 and np.all(np.abs(p_bed - 1.0) < 0.05)
    assert row["outside_max"] == 0


@pytest.mark.slow
def test_with_the_backstop_a_box_packing_that_stalled_settles_and_stays_at_rest():
    """Seed 1 of the box tank (nx = 10) does not settle without Physics.obstacle_backstop:
    a particle ends on the box's downstream face, where the reflection out of the box
    stalls the relaxation (docs/stability.md). With the backstop it settles (56,100
    iterations on the project's CPU), and the float64 `xsph` tank then stays at rest for
    10 s, its bed pressure fixed (4.97e-7 sqrt(g H0) at most in the matrix)."""
    from jaxsph.stability import BOX, V_BAR, run_case

    scene = {"obstacles": BOX, "settle": True, "settle_seed": 1, "settle_densities": "continuity",
             "physics_overrides": {"obstacle_backstop": True}}  # fmt: skip
    row = run_case(dict(kind="still", dim=2, nx=10, model="xsph", precision="float64",
                        t_end=10.0, scene=scene), frame_every=0.5)  # fmt: skip
    assert row["error"] is None
    assert row["max_v"] < 0.01 * V_BAR, row["vmax_over_sqrt_gH0"]
    p_bed = np.asarray(row["bed_pressure_over_rho_g_H0"])
    assert np.ptp(p_bed) < 1e-4 and np.all(np.abs(p_bed - 1.0) < 0.05)
    assert row["outside_max"] == 0


@pytest.mark.slow
def test_the_box_by_summation_adds_no_growing_mode_where_the_extrapolation_does():
    """`sph` at rest has no dissipation in its linearisation (the artificial viscosity
    acts on approaching pairs only), so its settled tank is an inviscid system about a
    stable equilibrium. With the box's force the gradient of an energy ('summation')
    nothing grows faster than 0.002/s (an e-folding in 10 minutes): on the matrix's
    packing the fastest mode grew at 7e-13/s, rounding; on the packing that seed 0
    settles to on the project's CPU now (docs/stability.md) two modes of 23 rad/s grow
    at 0.0017/s. The extrapolated pressure makes one grow at 3.5-5.7/s, an e-folding
    every 0.2-0.3 s. Both without Physics.obstacle_backstop, whose stiffness would add
    to the box's."""
    from jaxsph.stability import BOX, linear_rows

    scene = {"obstacles": BOX, "settle": True, "settle_seed": 0, "settle_densities": "continuity",
             "physics_overrides": {"obstacle_backstop": False}}  # fmt: skip
    (energy,) = linear_rows(nx=(10,), models=("sph",), scene=scene)
    adami_scene = {**scene, "physics_overrides": {"obstacle": "extrapolated",
                                                  "obstacle_backstop": False}}  # fmt: skip
    (adami,) = linear_rows(nx=(10,), models=("sph",), scene=adami_scene)
    assert energy["residual"] < 1e-5 and adami["residual"] < 1e-5  # both start at rest
    assert energy["growth"] < 0.01, energy
    assert adami["growth"] > 1.0, adami


def _summation_box(state_for_offsets=None):
    """The still tank's lattice start with stability.BOX under Physics.obstacle
    'summation' (float64), its offsets taken at ``state_for_offsets(scene)`` if given;
    returns (scene, density(state) of its obstacle particles)."""
    import dataclasses

    from jaxsph import boundary
    from jaxsph.integrate import neighbor_table
    from jaxsph.scenes import hydrostatic
    from jaxsph.stability import BOX

    sc = hydrostatic(nx=10, precision="float64", obstacles=BOX,
                     physics_overrides={"obstacle": "summation"})  # fmt: skip
    c = sc.config
    if state_for_offsets is not None:
        offset = boundary.summation_offsets(c, state_for_offsets(sc), sc.walls)
        c = c.replace(solid_offset=offset)
        sc = dataclasses.replace(sc, config=c)

    def density(state, physics=c.physics):
        cfg = c.replace(physics=physics)

        def rho_s(state):
            table = neighbor_table(cfg, state, sc.walls)
            index, mask = table.solid_index, table.solid_mask
            return boundary.solid_density(cfg, state, sc.walls[c.n_wall :], index=index, mask=mask)

        return np.asarray(jax.jit(rho_s)(state))

    return sc, density


def _dry(sc):
    """The scene's water lifted 10 dx, clear of the box (top 5 dx) by more than 2h."""
    s = sc.state
    return s._replace(position=s.position.at[:, 1].add(10.0 * sc.config.dx))


def test_summation_starts_at_the_extrapolated_density_and_never_pulls():
    """Physics.obstacle 'summation' keeps the start's equilibrium: each obstacle
    particle reads the extrapolated density there (to rounding); with the water gone
    it reads no less than rho0 (no suction), and water pressed against the box raises
    it."""
    import dataclasses

    from jaxsph.stability import BOX

    with jax.enable_x64(True):
        sc, density = _summation_box()
        s, c = sc.state, sc.config
        extrapolated = dataclasses.replace(c.physics, obstacle="extrapolated")
        np.testing.assert_allclose(density(s), density(s, extrapolated), rtol=1e-12)
        assert np.all(density(_dry(sc)) >= c.rho0)
        lo, size = (np.asarray(v) for v in BOX[0])
        centre = (lo + 0.5 * size) * 10 * c.dx  # BOX is in units of L = 10 dx
        pressed = s._replace(position=s.position + 0.02 * (centre - s.position))
        assert np.max(density(pressed) - density(s)) > 1.0


def test_a_box_dry_at_the_start_reads_rho0_when_the_lattice_around_it_fills():
    """A dry obstacle particle's offset is rho0 - m S_s, S_s the kernel sum over the
    lattice sites within 2h that fluid could fill (boundary.lattice_support). The
    lattice start fills exactly those sites around the submerged box, so every
    particle reads rho0 (to rounding); a missed or doubled site (m W >= 4 kg/m^3 at
    any site within 2h here) would show."""
    with jax.enable_x64(True):
        sc, density = _summation_box(state_for_offsets=_dry)
        np.testing.assert_allclose(density(sc.state), sc.config.rho0, rtol=1e-12)


def test_the_obstacle_backstop_is_monaghan_kajtars_force_within_its_reach():
    """Physics.obstacle_backstop (a case file's model.physics.obstacle_backstop) adds to
    each fluid particle K sum_k r_ak / r_ak^2 W_MK(2 r_ak / reach) over the box's
    particles (spaced dx, so beta = 1) nearer than Config.wall_reach, the tank walls'
    backstop: silent on the lattice, whose fluid stands a reach (dx) from the box's
    particles; a particle moved to 0.3 dx from the box's face (0.8 dx from its outer
    layer) is pushed out of the box by the analytic force, and no other particle moves."""
    from jaxsph.integrate import neighbor_table
    from jaxsph.physics import rates

    def w_mk(q):  # Monaghan & Kajtar (2009), written out here
        return 1.77 / 32.0 * (1.0 + 2.5 * q + 2.0 * q**2) * max(2.0 - q, 0.0) ** 5

    with jax.enable_x64(True):
        physics = "\n[model.physics]\nobstacle_backstop = false\n"
        on = _case("hydrostatic_2d.toml", particles=10, extra=BOX_TOML).scene()  # the default
        off = _case("hydrostatic_2d.toml", particles=10, extra=BOX_TOML + physics).scene()
        c = on.config
        assert c.physics.obstacle_backstop and not off.config.physics.obstacle_backstop
        assert np.isclose(c.wall_reach, c.dx)

        def acc_of(sc):
            def f(state):
                table = neighbor_table(sc.config, state, sc.walls)
                return rates(sc.config, sc.params, state, sc.walls, table).velocity

            return jax.jit(f)

        acc_on, acc_off = acc_of(on), acc_of(off)
        np.testing.assert_allclose(acc_on(on.state), acc_off(off.state), rtol=0, atol=1e-12)
        x = np.array(on.state.position)
        i = int(np.argmin(np.linalg.norm(x - np.array([7.5, 2.5]) * c.dx, axis=1)))
        assert np.allclose(x[i] / c.dx, [7.5, 2.5])  # the box's face is at x = 8 dx
        x[i, 0] = 7.7 * c.dx
        moved = on.state._replace(position=jax.numpy.asarray(x))
        extra = np.asarray(acc_on(moved)) - np.asarray(acc_off(moved))
        k = float(on.params.wall_k)
        expected = -k / (0.8 * c.dx) * w_mk(2.0 * 0.8)  # from the particle at 8.5 dx
        np.testing.assert_allclose(extra[i], [expected, 0.0], rtol=1e-9, atol=1e-9)
        assert expected < 0.0  # out of the box
        others = np.delete(extra, i, axis=0)
        np.testing.assert_allclose(others, 0.0, atol=1e-12)
