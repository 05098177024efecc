"""`jaxsph bench`: one measured row, the outputs it writes, its deadline and bad input.

Speed itself is never asserted (a benchmark is not a test); what is checked is that a
row measures the run it claims to, that rows not run are listed rather than dropped,
and that a bad filter is refused in one line."""

import json
import math

import pytest

from jaxsph import bench
from jaxsph.cli import main
from jaxsph.scenes import dam_break


@pytest.mark.slow
def test_a_row_counts_the_neighbours_the_lattice_has():
    """A 2D row to t = 0.05 s (the column has barely started to move): 500 steps, and the mean
    number of partners within 2h (ghosts included, walls in their own table) at most
    the 20 lattice points within 2h = 2.6 dx of an interior particle, and well above
    what a table missing its ghosts or a cell ring would give."""
    spec = dict(dim=2, nx=10, model="sph", precision="float32", t_end=0.05, matrix="full")
    row = bench.run_row(spec)
    assert row["steps"] == 500 and row["n_fluid"] == 200
    assert 15.0 < row["neighbours_within_2h"] <= 20.5
    assert row["front_rms_dz"] is None  # too short to compare with the experiment
    for k in ("particle_steps_per_s", "fraction_of_gather_limit", "grad_over_forward",
              "forward_mode_over_forward"):  # fmt: skip
        assert math.isfinite(row[k]) and row[k] > 0, k
    assert row["peak_device_mb"] is None  # the CPU backend keeps no allocator count
    # dt / acoustic limit: at least its value at rest (the flow adds the pair term),
    # and below 1 at the paper's dt.
    c = dam_break(nx=10, model="sph").config
    assert c.dt * c.c0 / (0.3 * c.h) <= row["dt_over_limit"] < 1.0
    table = bench.markdown([row, {**spec, "error": "boom"}], bench.machine(), "jaxsph bench")
    assert "| 2 | 10 | sph | float32 | 200 |" in table
    assert "peak_device_mb" not in table
    assert "Failed row: 2D nx 10 sph float32: boom" in table


def test_rows_not_started_by_the_deadline_are_listed(tmp_path, capsys):
    out, md = tmp_path / "b.json", tmp_path / "b.md"
    assert main(["bench", "--quick", "--deadline", "0", "--json", str(out),
                 "--markdown", str(md)]) == 0  # fmt: skip
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == len(bench.matrix(quick=True)) and all("skipped" in r for r in rows)
    assert "Not run (the 0 s deadline had passed): 2D nx 10 sph float32;" in md.read_text()


def test_the_paper_step_and_continuity_reach_every_row(tmp_path):
    """--integrator pc --continuity particle: every row builds the paper's scheme, where the
    `les` preset alone builds verlet and xsph, and the command that is written names them."""
    out = tmp_path / "b.json"
    assert main(["bench", "--quick", "--deadline", "0", "--integrator", "pc", "--continuity",
                 "particle", "--json", str(out)]) == 0  # fmt: skip
    written = json.loads(out.read_text())
    assert "--integrator pc --continuity particle" in written["command"]
    for r in written["rows"]:
        ph = dam_break(nx=4, model=r["model"], physics_overrides=r["physics"]).config.physics
        assert (ph.integrator, ph.continuity) == ("pc", "particle")
    ph = dam_break(nx=4, model="les").config.physics
    assert (ph.integrator, ph.continuity) == ("verlet", "xsph")


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--nx", "15"], "--nx takes a comma list from 10,20,40,80, not '15'"),
        (["--quick", "--nx", "40"], "--nx takes a comma list from 10,20, not '40'"),
        (["--precisions", "float16"], "not 'float16'"),
        (["--models", "les,k-eps"], "--models takes a comma list from sph,xsph,les, not 'k-eps'"),
        (["--deadline", "-1"], "deadline must be >= 0"),
        (["--mixed", "--members", "4"], "--members and --mixed are different benchmarks"),
        (["--mixed", "--integrators"], "--mixed and --integrators are different benchmarks"),
    ],
)
def test_bad_bench_input_is_one_line_and_exit_2(args, needle, capsys):
    assert main(["bench"] + args) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "\n" not in err


def test_a_failed_last_row_is_written(tmp_path, monkeypatch, capsys):
    """Outputs are rewritten after every row, a failed one too (the last row's failure
    used to reach neither the JSON nor the Markdown)."""
    import subprocess
    import types

    failed = types.SimpleNamespace(returncode=1, stdout="", stderr="Traceback\nError: boom")
    monkeypatch.setattr(subprocess, "run", lambda *a, **k: failed)
    out, md = tmp_path / "b.json", tmp_path / "b.md"
    assert main(["bench", "--quick", "--nx", "10", "--json", str(out),
                 "--markdown", str(md)]) == 0  # fmt: skip
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 3 and all(r["error"] == "Error: boom" for r in rows)
    assert md.read_text().rstrip().endswith("Failed row: 2D nx 10 les float32: Error: boom")


@pytest.mark.slow
def test_an_ensemble_row_counts_every_members_steps():
    """2D nx = 6 to 0.02 s, 2 members: the step count is the dam break's at its dt, and
    each side's rate is members x particles x steps over its own time (speed itself is
    not asserted)."""
    row = bench.ensemble_row(nx=6, members=2, precision="float32", t_end=0.02, repeats=1)
    c = dam_break(nx=6, model="les").config
    assert row["n_fluid"] == c.n_fluid == 72 and row["steps"] % c.rebuild_every == 0
    assert row["steps"] * c.dt == pytest.approx(0.02, abs=c.rebuild_every * c.dt)
    n = row["n_fluid"] * row["steps"]
    assert row["single_member_particle_steps_per_s"] == pytest.approx(n / row["single_s"])
    assert row["ensemble_member_particle_steps_per_s"] == pytest.approx(2 * n / row["ensemble_s"])
    assert row["ratio"] == pytest.approx(2 * row["single_s"] / row["ensemble_s"])


def test_a_mixed_row_times_float32_and_mixed_over_the_same_steps():
    """2D nx = 6 to 0.02 s: both precisions run the dam break's steps, and each side's
    rate is particles x steps over its own time (speed itself is not asserted)."""
    row = bench.mixed_row(nx=6, t_end=0.02, repeats=1)
    c = dam_break(nx=6, model="les").config
    assert row["n_fluid"] == c.n_fluid == 72 and row["steps"] % c.rebuild_every == 0
    assert row["steps"] * c.dt == pytest.approx(0.02, abs=c.rebuild_every * c.dt)
    n = row["n_fluid"] * row["steps"]
    assert row["float32_particle_steps_per_s"] == pytest.approx(n / row["float32_s"])
    assert row["mixed_particle_steps_per_s"] == pytest.approx(n / row["mixed_s"])
    assert row["ratio"] == pytest.approx(row["float32_s"] / row["mixed_s"])


def test_an_integrator_row_times_both_steps_over_the_same_steps():
    """The same for the predictor-corrector against integrator 'verlet'."""
    row = bench.integrator_row(nx=6, t_end=0.02, repeats=1)
    assert row["kind"] == "integrator" and row["n_fluid"] == 72
    n = row["n_fluid"] * row["steps"]
    assert row["pc_particle_steps_per_s"] == pytest.approx(n / row["pc_s"])
    assert row["ratio"] == pytest.approx(row["pc_s"] / row["verlet_s"])
