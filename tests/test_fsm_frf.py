"""Real data: the 3 × 3 FRF of a measured, strongly coupled piezo system (fine steering mirror).

Data: M. Floren et al., "Data-driven state-space identification and nonlinearity assessment of the
CubeSpec Fine Steering Mirror", ISMA-USD 2024; merijnfloren/fsm-benchmark-data (commit 539a12f),
licence CC BY 4.0 (Copyright (c) 2025 Merijn Floren, KU Leuven). Read from ../shared/data/fsm_mimo_piezo/
relative to the repository root, never copied.
"""

from pathlib import Path

import numpy as np
import pytest

from pzctl.control.frf import frf_periodic
from pzctl.control.fsm import FS_HZ, N_PERIOD, fsm_frf, load_fsm
from pzctl.control.lti_fit import fit_allpass, fit_error, fit_rational

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "fsm_mimo_piezo"
pytestmark = pytest.mark.skipif(not (DATA / "u_200mV_train.npy").exists(),
                                reason=f"FSM benchmark data (Floren et al., CC BY 4.0) not found in {DATA}")


@pytest.fixture(scope="module")
def frf200():
    return fsm_frf(DATA, "200")


def test_fsm_low_frequency_gains_strongly_coupled_and_repeatable(frf200):
    G = frf200.low_frequency_gain(10.0)  # µm/V, rows = sensors, columns = actuators
    assert G.shape == (3, 3)
    mag = np.abs(G)
    # README: every input moves every output, low-frequency gains about 0.3-5 µm/V
    assert mag.min() > 0.2 and mag.max() < 6.0
    # strongly coupled: in every row some off-diagonal gain exceeds half the diagonal one
    for i in range(3):
        assert max(mag[i, j] for j in range(3) if j != i) > 0.5 * mag[i, i]
    # nearly linear: the large gains agree within 10 % between 100 and 200 mV rms; at 300 mV they have moved
    # by up to ~17 % (the README's "weakly hysteretic": the small-signal gain grows with amplitude)
    G100 = fsm_frf(DATA, "100").low_frequency_gain(10.0)
    G300 = fsm_frf(DATA, "300").low_frequency_gain(10.0)
    big = mag > 1.0
    d100 = np.abs(G100 - G)[big] / mag[big]
    d300 = np.abs(G300 - G)[big] / mag[big]
    assert np.all(d100 < 0.1), d100
    assert np.all(d300 < 0.2), d300
    assert np.all(np.sign(G100) == np.sign(G)) and np.all(np.sign(G300) == np.sign(G))


def test_fsm_frf_is_consistent_between_periods_and_realisations(frf200):
    # the std from the two per-period estimates is small against |H| below the first resonance (~800 Hz)
    b = fsm_frf(DATA, "200", skip_periods=0).band(0.7, 300.0)
    rel = np.linalg.norm(b.std) / np.linalg.norm(b.H)
    assert rel < 0.05
    # three realisations alone (the minimum for 3 inputs) estimate the same H as all six
    U, Y = load_fsm(DATA, "200")
    half = frf_periodic(U[:3], Y[:3], FS_HZ, N_PERIOD, skip_periods=1, detrend=False)
    m = (half.freqs > 5) & (half.freqs < 300)
    full = frf200.H[(frf200.freqs > 5) & (frf200.freqs < 300)]
    assert np.linalg.norm(half.H[m] - full) / np.linalg.norm(full) < 0.15


def test_fsm_low_order_fits(frf200):
    b = frf200.log_bands(40, 0.78, 300.0)
    ea = np.zeros((3, 3))
    er = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            h = b.H[:, i, j]
            ea[i, j] = fit_error(h, fit_allpass(b.freqs, h)(b.freqs))
            er[i, j] = fit_error(h, fit_rational(b.freqs, h)(b.freqs))
    # the rational family contains the all-pass: never worse (up to the optimiser)
    assert np.all(er <= ea + 0.01)
    # the diagonal is fitted within 12 %, the large elements (|G| > 1 µm/V) within 30 %, most within 10 %
    big = np.abs(frf200.low_frequency_gain(10.0)) > 1.0
    assert np.all(np.diag(er) < 0.12), er
    assert np.all(er[big] < 0.3) and np.median(er[big]) < 0.1, er
