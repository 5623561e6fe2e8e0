"""Contact metrics (``contact.metrics``) against values worked out by hand."""

import numpy as np
import pytest

from momobs_jax.contact.metrics import Estimate, contact_metrics, lock_on_times, metrics_by_link


def test_lock_on_is_the_first_sample_from_which_it_stays_right():
    ok = np.array([[0, 1, 0, 1, 1], [1, 1, 1, 1, 1], [1, 1, 1, 1, 0]], bool)
    np.testing.assert_array_equal(lock_on_times(ok, 0.01), [0.03, 0.0, np.nan])


def test_metrics_by_hand():
    # two runs of 4 samples; run 0 on body 5, run 1 on body 7
    body = np.array([[3, 5, 5, 5], [7, 7, 7, 7]])
    tp = np.zeros((2, 4, 3))
    point = tp.copy()
    point[0, :, 0] = [0.3, 0.06, 0.01, 0.0]  # errors 0.3, 0.06, 0.01, 0
    point[1, :, 1] = [0.02, 0.02, 0.04, 0.08]
    tf = np.tile([0.0, 0.0, 10.0], (2, 4, 1))
    force = tf.copy()
    force[:, :, 2] = [[11, 9, 10, 12], [10, 10, 10, 10]]  # relative errors .1 .1 0 .2 / 0
    m = contact_metrics(Estimate(body, point, force), [5, 7], tp, tf, dt=0.01, tolerance=0.05)
    assert m.isolation == 7 / 8 and m.samples == 8
    err = [0.3, 0.06, 0.01, 0, 0.02, 0.02, 0.04, 0.08]
    assert m.point_median == pytest.approx(np.median(err)) == pytest.approx(0.03)
    assert m.point_p90 == pytest.approx(np.percentile(err, 90))
    assert m.force_median == pytest.approx(0.0)  # five of eight errors are 0
    np.testing.assert_allclose(m.lock_on, [0.02, np.nan])  # run 1 ends 8 cm off
    per = metrics_by_link(Estimate(body, point, force), np.array([5, 7]), tp, tf)
    assert per[5].isolation == 0.75 and per[7].isolation == 1.0
    assert per[5].force_median == pytest.approx(0.1) and per[7].point_median == pytest.approx(0.03)
    flat = contact_metrics(Estimate(body.ravel(), point.reshape(-1, 3), force.reshape(-1, 3)),
                           np.repeat([5, 7], 4), tp.reshape(-1, 3), tf.reshape(-1, 3))  # fmt: skip
    assert flat.isolation == m.isolation and flat.lock_on is None
    with pytest.raises(ValueError, match="shapes differ"):
        contact_metrics(Estimate(body, point, force), [5, 7, 8], tp, tf)
    with pytest.raises(ValueError, match="true_force is 0"):
        contact_metrics(Estimate(body, point, force), [5, 7], tp, 0 * tf)
