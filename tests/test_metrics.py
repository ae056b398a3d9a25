"""The three NRMSE variants compute different things; each is checked against a value worked out by hand."""

import numpy as np
import pytest

from pzctl.metrics import nrmse_centred, nrmse_paper, nrmse_pooled


def test_paper_definition_is_uncentred():
    r = np.array([10.0, 12.0, 10.0, 12.0])  # offset 11, swing ±1
    y = r + np.array([0.1, -0.1, 0.1, -0.1])
    assert nrmse_paper(r, y) == pytest.approx(0.2 / np.linalg.norm(r))
    # centred: the same error against the ±1 swing only, so 11x larger than the paper's figure is not far off
    assert nrmse_centred(r, y) == pytest.approx(0.2 / 2.0)
    assert nrmse_centred(r, y) > 10 * nrmse_paper(r, y)


def test_paper_is_undefined_for_a_zero_reference():
    assert nrmse_paper(np.zeros(5), np.ones(5)) is None


def test_pooled_equals_centred_for_one_column_and_pools_columns():
    rng = np.random.default_rng(7)
    y = rng.normal(size=200)
    yh = y + rng.normal(scale=0.1, size=200)
    assert nrmse_pooled(y, yh) == pytest.approx(nrmse_centred(y, yh), rel=1e-12)
    Y = np.column_stack([y, 100 + 10 * y])  # column 2: large offset and swing, its own mean removed
    E = np.column_stack([yh - y, np.zeros(200)])
    want = np.sqrt(np.sum((yh - y) ** 2) / (np.sum((y - y.mean()) ** 2) * (1 + 100)))
    assert nrmse_pooled(Y, Y + E) == pytest.approx(want, rel=1e-12)


def test_centred_of_a_constant_signal_is_huge_not_a_crash():
    assert nrmse_centred(np.ones(4), np.zeros(4)) > 1e100
