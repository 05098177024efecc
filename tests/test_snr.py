"""Gradient estimators of the ensemble NLL and their signal-to-noise ratio."""

import math

import numpy as np
import pytest

from calibrate.fit import smoothed_from_values, smoothing_nodes
from calibrate.snr import main, snr


def test_three_node_smoothed_derivative_is_a_central_difference_over_sqrt3_s():
    xi, w = smoothing_nodes(3)
    c, s = 0.13, 0.02
    f = np.exp  # any function: the middle node's weight in the derivative is 0
    _, g = smoothed_from_values(f(c + s * xi), xi, w, s)
    h = math.sqrt(3) * s
    assert g == pytest.approx((f(c + h) - f(c - h)) / (2 * h), rel=1e-12)


def test_snr_is_the_mean_over_its_standard_error():
    assert snr([1.0, 3.0]) == pytest.approx(2.0 / (math.sqrt(2) / math.sqrt(2)))
    assert main(["--estimators", "ad,magic"]) == 2
    assert main(["--estimators", "ad-window"]) == 2  # needs --t-max
    assert main(["--cs", "nan"]) == 2
    assert main(["--estimators", "central", "--observables", "height"]) == 2  # K&O has none


@pytest.mark.slow
def test_snr_study_runs_at_small_size(capsys):
    rc = main(["--nx", "6", "--dt", "2e-4", "--members", "2", "--seeds", "2",
               "--estimators", "ad-window,central", "--t-max", "0.08"])  # fmt: skip
    assert rc == 0
    rows = [r.split() for r in capsys.readouterr().out.splitlines()[2:]]
    assert [r[0] for r in rows] == ["ad-window", "central"]
    assert all(np.isfinite(float(r[3])) for r in rows)
