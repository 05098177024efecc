import jax

# Physics checks compare against analytic answers and finite differences: float64.
jax.config.update("jax_enable_x64", True)


def run_on_two_host_devices(script: str) -> None:
    """Run ``script`` in a fresh interpreter that sets up two host CPU devices itself
    (XLA_FLAGS before importing jax); it must exit 0 and print "ok" last."""
    import os
    import subprocess
    import sys

    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         env=env, timeout=600)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("ok")


def run_shipped_case(tmp_path, name: str, *, particles: int, t_end: float):
    """Run a shipped case file at ``particles`` across its length and to ``t_end`` with
    ``jaxsph run``, from a copy in tmp_path: returns (copy's path, output path, text)."""
    from jaxsph import casefile
    from jaxsph.cli import main

    text = open(casefile.shipped()[name]).read()
    text = text.replace("particles = 20", f"particles = {particles}")
    text = text.replace("t_end = 1.0", f"t_end = {t_end}")
    case, out = tmp_path / name, tmp_path / "run.h5"
    case.write_text(text)
    assert main(["run", str(case), "--out", str(out), "--no-progress"]) == 0
    return case, out, text
