"""A run killed with SIGKILL and continued with ``--resume`` writes the frames and the
front history of the same run left uninterrupted."""

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

import jaxsph

ARGS = ["dam-break", "--nx", "6", "--dt", "2e-4", "--t-end", "0.2", "--save-every", "0.02",
        "--precision", "float64", "--no-progress"]  # fmt: skip
N_FRAMES = 11  # t = 0, 0.02, ..., 0.2


def _env(cache):
    # The three runs compile the same functions: a persistent compilation cache lets
    # the second and third load what the first compiled (the same executable).
    env = dict(os.environ, HDF5_USE_FILE_LOCKING="FALSE", JAX_COMPILATION_CACHE_DIR=str(cache),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")  # fmt: skip
    env.pop("XLA_FLAGS", None)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    return env


def _start(*args, cache):
    cmd = [sys.executable, "-m", "jaxsph.cli", "run", *args]
    return subprocess.Popen(cmd, env=_env(cache), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def _frames(path) -> int:
    """Complete frames in a file that another process is writing (0 if unreadable now)."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            return len(f["frames/t"])
    except (OSError, KeyError):
        return 0


def test_killed_run_resumes_to_the_uninterrupted_frames(tmp_path):
    full, cut, cache = tmp_path / "full.h5", tmp_path / "cut.h5", tmp_path / "jax-cache"
    ref = _start(*ARGS, "--out", str(full), cache=cache)
    deadline = time.monotonic() + 300
    while _frames(full) < 2 and ref.poll() is None:  # compiled: its chunks are running
        assert time.monotonic() < deadline, "the uninterrupted run wrote no frames"
        time.sleep(0.05)
    victim = _start(*ARGS, "--out", str(cut), cache=cache)
    while _frames(cut) < N_FRAMES // 2 and victim.poll() is None:
        assert time.monotonic() < deadline, "the run to be killed wrote no frames"
        time.sleep(0.02)
    os.kill(victim.pid, signal.SIGKILL)
    victim.communicate()
    killed_at = _frames(cut)
    assert 1 < killed_at < N_FRAMES, f"killed with {killed_at} frames: not mid-run"

    resumed = subprocess.run([sys.executable, "-m", "jaxsph.cli", "run", "--resume", str(cut),
                              "--no-progress"], env=_env(cache), capture_output=True, text=True,
                             timeout=300)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    # From the last complete frame in the file: frame k is at step 100 k.
    assert f"at step {100 * (killed_at - 1)} " in resumed.stderr, resumed.stderr[-2000:]
    out, err = ref.communicate(timeout=300)
    assert ref.returncode == 0, err[-2000:]

    a, b = jaxsph.read(str(full)), jaxsph.read(str(cut))
    assert a.n_frames == b.n_frames == N_FRAMES
    assert b.position.dtype == np.float64
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.step, b.step)
    for name in ("position", "velocity", "density"):
        assert np.abs(getattr(a, name) - getattr(b, name)).max() <= 1e-12, name
    np.testing.assert_array_equal(a.front_t, b.front_t)
    assert np.abs(a.front_x - b.front_x).max() <= 1e-12
    # The water moved: equal frames are not the initial state repeated.
    assert np.abs(a.position[-1] - a.position[0]).max() > 0.01


def test_resume_with_a_contradicting_option_is_refused(tmp_path, capsys):
    import json

    from jaxsph.cli import main

    out = tmp_path / "run.h5"
    with h5py.File(out, "w") as f:  # what the refusal reads: the stored options
        f.attrs["run_args"] = json.dumps({"scene": "dam-break", "nx": 4, "dx": None, "t_end": 0.02})
    before = out.read_bytes()
    assert main(["run", "--resume", str(out), "--nx", "8"]) == 2
    err = capsys.readouterr().err.strip()
    assert "was run with --nx 4, not --nx 8" in err and "\n" not in err
    assert main(["run", "--resume", str(out), "--dx", "0.01"]) == 2
    assert "was run without --dx, not --dx 0.01" in capsys.readouterr().err
    assert main(["run", "--resume", str(out), "--out", str(tmp_path / "other.h5")]) == 2
    assert "names another file" in capsys.readouterr().err
    assert out.read_bytes() == before and not (tmp_path / "other.h5").exists()


@pytest.mark.parametrize("precision", ["float32", "mixed"])
def test_resume_cuts_an_incomplete_frame_and_writes_it_again(tmp_path, capsys, precision):
    """A frame whose time is not in /frames/t is incomplete: resume drops its arrays and
    the front points after the last complete frame, and computes them again. A mixed
    run resumes with its float64 positions and densities and float32 velocities."""
    from jaxsph.cli import main

    out = tmp_path / "run.h5"
    args = ["run", "dam-break", "--nx", "4", "--t-end", "0.02", "--save-every", "0.01",
            "--out", str(out), "--no-progress", "--precision", precision]  # fmt: skip
    assert main(args) == 0
    full = jaxsph.read(str(out))
    with h5py.File(out, "r") as f:
        assert f.attrs["precision"] == precision
        assert f["frames/position"].dtype == (np.float64 if precision == "mixed" else np.float32)
    with h5py.File(out, "r+") as f:  # as if killed before the last frame's time was written
        f["frames/t"].resize(2, axis=0)
        f["frames/density"][2] = -1.0
        # An unsettled run's file may name densities; resume does not read them as --settle's.
        stored = json.loads(f.attrs["run_args"])
        assert stored["settle"] is False and stored["settle_densities"] is None
        f.attrs["run_args"] = json.dumps(dict(stored, settle_densities="continuity"))
        for k in ("front/t", "front/x"):
            f[k].resize(f[k].shape[0] + 1, axis=0)
            f[k][-1] = 99.0
    assert main(["run", "--resume", str(out), "--no-progress"]) == 0
    assert "resuming" in capsys.readouterr().err
    again = jaxsph.read(str(out))
    np.testing.assert_array_equal(again.t, full.t)
    for name in ("position", "velocity", "density", "pressure"):
        np.testing.assert_array_equal(getattr(again, name), getattr(full, name))
    np.testing.assert_array_equal(again.front_t, full.front_t)
    np.testing.assert_array_equal(again.front_x, full.front_x)


def _no_relaxation(*args, **kwargs):
    raise AssertionError("relaxed again: the settled start was not read from the file")


@pytest.mark.parametrize("precision", ["float32", "mixed"])
def test_a_settled_run_resumes_from_its_recorded_start_without_relaxing(
    tmp_path, capsys, monkeypatch, precision
):
    """--resume of a --settle run reads the settled start from the file's first frame
    (a 3D settle takes an hour) and writes the frames of the uninterrupted run; a file
    cut before its first frame is complete settles again. --settle alone relaxes with
    hydrostatic densities, and the file says so."""
    from jaxsph import packing
    from jaxsph.cli import main

    out = tmp_path / "run.h5"
    args = ["run", "hydrostatic", "--nx", "4", "--settle", "--settle-seed", "3",
            "--t-end", "0.03", "--save-every", "0.01", "--out", str(out),
            "--precision", precision]  # fmt: skip
    assert main(args) == 0
    full = jaxsph.read(str(out))
    with h5py.File(out, "r+") as f:  # killed after its second frame
        f["frames/t"].resize(2, axis=0)
    monkeypatch.setattr(packing, "_CACHE", {})
    monkeypatch.setattr(packing, "_relax", _no_relaxation)
    assert main(["run", "--resume", str(out)]) == 0
    assert "read from its first frame" in capsys.readouterr().out
    again = jaxsph.read(str(out))
    np.testing.assert_array_equal(again.t, full.t)
    for name in ("position", "velocity", "density", "pressure"):
        np.testing.assert_array_equal(getattr(again, name), getattr(full, name))
    with h5py.File(out) as f:
        assert f.attrs["settled_seed"] == 3 and f.attrs["settled_iterations"] > 0
        assert f.attrs["settled_densities"] == "hydrostatic"
        assert json.loads(f.attrs["run_args"])["settle_densities"] == "hydrostatic"
    with h5py.File(out, "r+") as f:  # killed before its first frame was complete
        f["frames/t"].resize(0, axis=0)
    with pytest.raises(AssertionError, match="relaxed again"):
        main(["run", "--resume", str(out), "--no-progress"])
