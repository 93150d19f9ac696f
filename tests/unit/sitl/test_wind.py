"""Wind: the Dryden generator's spectrum (scipy's Welch estimate) against the MIL-F-8785C PSD, its
variance, the 1-cosine gust, drag, and the wind files."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.signal import welch

from sitl.wind import (DragModel, DrydenAxis, WindConfigError, WindField, WindSpec, dryden_psd, dryden_scales,
                       load_wind_spec)

DT = 0.002


@pytest.mark.parametrize("longitudinal", [True, False])
def test_dryden_spectrum_matches_the_mil_psd(longitudinal):
    sigma, L, V = 1.5, 3.0, 5.0                 # T = L / V = 0.6 s: corner near 0.27 Hz
    axis = DrydenAxis(sigma, L, V, DT, longitudinal, np.random.default_rng(1))
    n, nperseg = 400_000, 1 << 14                                # 800 s at the loop rate
    x = np.array([axis.step() for _ in range(n)])
    f, pxx = welch(x, fs=1 / DT, nperseg=nperseg)               # one-sided, (m/s)^2 / Hz
    expected = dryden_psd(2 * np.pi * f, sigma, L, V, longitudinal) * 2 * np.pi
    ratio = pxx / expected
    # Tolerance from Welch's own scatter, fixed before looking: K Hann segments at 50 % overlap
    # give each bin a relative std of ~1.1 / sqrt(K), and ~1.5 adjacent bins are correlated.
    segments = (n - nperseg) // (nperseg // 2) + 1
    edges = np.geomspace(0.2, 20.0, 7)          # 2 decades around the corner, far below Nyquist
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (f >= lo) & (f < hi)
        spread = 1.1 / np.sqrt(segments) / np.sqrt(max(1.0, sel.sum() / 1.5))
        assert abs(np.mean(ratio[sel]) - 1) < 4 * spread + 0.02, (lo, hi, np.mean(ratio[sel]), spread)
    # The analytic PSD integrates to sigma^2 (the generator's variance must too):
    assert quad(lambda w: dryden_psd(w, sigma, L, V, longitudinal), 0, np.inf)[0] == pytest.approx(sigma ** 2, rel=1e-6)
    # 800 s hold ~650 correlation times (2 T): the sample variance scatters ~6 %; 4 sigma:
    assert np.var(x) == pytest.approx(sigma ** 2, rel=0.25)


def test_mil_low_altitude_scales():
    sigma, L = dryden_scales(1000 * 0.3048, 15 * 0.5144)        # 1000 ft, W20 = 15 kt
    # At 1000 ft the forms give L_u = L_v = L_w = 1000 ft and sigma_u = sigma_v = sigma_w = 0.1 W20.
    np.testing.assert_allclose(L, 1000 * 0.3048, rtol=2e-3)
    np.testing.assert_allclose(sigma, 0.1 * 15 * 0.5144, rtol=2e-3)


def test_gust_is_one_minus_cosine_and_drag_opposes_the_airspeed():
    spec = load_wind_spec("gust")
    drag = DragModel(np.array([0.3, 0.3, 0.3]), 0.1)
    wind = WindField(spec, drag, DT)
    v = np.array([wind.step()[0] for _ in range(int(6 / DT))])
    t = np.arange(v.size) * DT
    g = spec.gusts[0]
    inside = (t >= g.start_s) & (t < g.start_s + g.duration_s)
    expected = np.where(inside, 0.5 * g.amplitude[0] * (1 - np.cos(2 * np.pi * (t - g.start_s) / g.duration_s)), 0)
    np.testing.assert_allclose(v, expected, atol=1e-12)
    assert v.max() == pytest.approx(4.0, abs=1e-3)
    # Still air, vehicle moving at 2 m/s along x, level: 0.3 * 2 + 0.5 rho 0.1 * 4 newtons back.
    calm = WindField(WindSpec("calm"), drag, DT)
    f = calm.force_world(np.eye(3), np.array([2.0, 0.0, 0.0]))
    np.testing.assert_allclose(f, [-(0.6 + 0.5 * 1.225 * 0.1 * 4.0), 0, 0])


@pytest.mark.parametrize("text,match", [
    ("[steady]\nvelocity = [1, 2, 3]\n", "value, unit, source"),
    ("[turbulence]\nw20 = { value = -1.0, unit = 'm/s', source = 'x' }\n"
     "altitude = { value = 3.0, unit = 'm', source = 'x' }\n", "w20 >= 0"),
    ("[[gust]]\nstart_s = { value = 1.0, unit = 's', source = 'x' }\n"
     "duration_s = { value = 0.0, unit = 's', source = 'x' }\n"
     "amplitude = { value = [1, 0, 0], unit = 'm/s', source = 'x' }\n", "duration_s > 0"),
])
def test_bad_wind_files_are_refused_with_one_line(tmp_path, text, match):
    path = tmp_path / "wind.toml"
    path.write_text(text)
    with pytest.raises(WindConfigError, match=match) as err:
        load_wind_spec(str(path))
    assert "\n" not in str(err.value)
