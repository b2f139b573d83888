"""Force statistics: maxima, amplitudes and Strouhal number of known signals."""
import numpy as np
import pytest

from pfem2mpi.forces import frequency, statistics


def test_statistics_of_a_sine():
    t = np.arange(0, 10, 0.001)
    cl = 0.8 * np.sin(2 * np.pi * 3.0 * t)
    cd = 3.2 + 0.02 * np.sin(2 * np.pi * 6.0 * t)
    s = statistics(t, cd, cl, 2.0, ref_velocity=1.0, ref_length=0.1)
    assert s["strouhal"] == pytest.approx(0.3, rel=1e-4)
    assert s["cl_max"] == pytest.approx(0.8, rel=2e-3)
    assert s["cl_amplitude"] == pytest.approx(0.8, rel=2e-3)
    assert s["cd_mean"] == pytest.approx(3.2, abs=1e-4)
    assert s["cd_amplitude"] == pytest.approx(0.02, rel=1e-2)


def test_noise_spikes_neither_add_crossings_nor_set_the_maximum():
    rng = np.random.default_rng(3)
    t = np.arange(0, 10, 0.0005)
    cl = np.sin(2 * np.pi * 3.0 * t) + 0.05 * rng.standard_normal(len(t))
    cl[::997] += 1.0                                      # isolated spikes
    s = statistics(t, 0 * t, cl, 2.0, ref_velocity=1.0, ref_length=0.1)
    assert s["strouhal"] == pytest.approx(0.3, rel=2e-3)
    assert s["cl_max"] == pytest.approx(1.0, abs=0.05)
    assert s["cl_max_raw"] > 1.5
    assert frequency(t, np.zeros_like(t)) is None
