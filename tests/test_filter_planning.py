"""The plan's envelope cache (safety_filter.planning): a re-plan with the same bounds and
estimates reuses the envelopes, anything that changed is recomputed, and what is reused is what
a recomputation gives."""

from __future__ import annotations

import gc
import warnings

import numpy as np

from safety_filter import DHICBFFilter, SafetyFilterWarning
from safety_filter.envelope import upper_envelope
from safety_filter.planning import EnvelopeCache

DT = 1e-3


def _bounds(steps: int, n: int, shift: float = 0.0) -> np.ndarray:
    t = np.arange(steps + 1)[:, None] * DT
    # a bound that curves down faster than the envelope allows: its envelope is not itself
    return 0.2 + shift - 0.3 * np.clip(t - 0.5, 0.0, None) ** 2 * np.arange(1, n + 1)


def test_cache_reuses_identical_columns_and_recomputes_changed_ones():
    cache = EnvelopeCache()
    up = _bounds(3000, 2)
    lo = -up.copy()
    a = [[0.5, 0.7], [0.6, 0.8]]
    e_up, e_lo, changed = cache.envelopes(up, lo, a, DT)
    assert changed and cache.recomputed == 4
    for j in range(2):
        np.testing.assert_array_equal(e_up[:, j], upper_envelope(up[:, j], a[0][j], DT))
        np.testing.assert_array_equal(e_lo[:, j], -upper_envelope(-lo[:, j], a[1][j], DT))
    assert not np.array_equal(e_up, up)  # the envelope really differs from the bound
    again = cache.envelopes(up.copy(), lo.copy(), [row[:] for row in a], DT)
    assert again[0] is e_up and again[1] is e_lo and again[2] is False
    assert cache.recomputed == 4
    # one deceleration moved: that column only
    a2 = [[0.5, 0.71], [0.6, 0.8]]
    e_up2, e_lo2, changed = cache.envelopes(up, lo, a2, DT)
    assert changed and cache.recomputed == 5
    np.testing.assert_array_equal(e_up2[:, 1], upper_envelope(up[:, 1], 0.71, DT))
    np.testing.assert_array_equal(e_up2[:, 0], e_up[:, 0])
    np.testing.assert_array_equal(e_lo2, e_lo)
    # one bound moved: that column only
    lo3 = lo.copy()
    lo3[:, 0] -= 0.01
    cache.envelopes(up, lo3, a2, DT)
    assert cache.recomputed == 6


def test_start_iteration_with_unchanged_bounds_builds_nothing_again():
    n, steps = 3, 4000
    f = DHICBFFilter(n, DT, -0.7, 0.7, backend="python")
    up = _bounds(steps, n)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SafetyFilterWarning)
        f.start_iteration(up, None, position=np.zeros(n))
    first = f.envelope_upper
    tables = f.arrays.envelope
    f.end_iteration()
    computed = f._envelopes.recomputed
    gc.collect()
    before = len(gc.get_objects())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SafetyFilterWarning)
        f.start_iteration(up.copy(), None, position=np.zeros(n))
    assert len(gc.get_objects()) - before < 50  # no per-step tables are rebuilt
    assert f._envelopes.recomputed == computed
    assert f.envelope_upper is first and f.arrays.envelope is tables
    f.end_iteration()
    # new bounds: new envelopes, equal to those of a fresh filter
    up2 = _bounds(steps, n, shift=0.05)
    fresh = DHICBFFilter(n, DT, -0.7, 0.7, backend="python")
    for g in (f, fresh):
        g.start_iteration(up2, None)
    np.testing.assert_array_equal(f.envelope_upper, fresh.envelope_upper)
    np.testing.assert_array_equal(f.arrays.envelope, fresh.arrays.envelope)
    np.testing.assert_array_equal(f.arrays.slope, fresh.arrays.slope)
    k_rec = [g.filter(0, np.full(n, 0.5), np.zeros(n))[1].gammas for g in (f, fresh)]
    np.testing.assert_array_equal(k_rec[0], k_rec[1])
