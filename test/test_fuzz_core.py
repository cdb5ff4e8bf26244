"""The GP and the controller core on degenerate data (hypothesis): finite answers or a clear ValueError.

Duplicate training points, a GP with one point, hyperparameters at and beyond their bounds, states
at the visibility box's edge, non-finite and huge states. `GPMPC_FUZZ_EXAMPLES` scales the number
of examples as in test_fuzz_nodes.py (a tenth of it here, each example being a GP or a solve, and a
fiftieth for hyperparameter fits).
"""
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.core.gp import ResidualGP

EXAMPLES = max(20, int(os.environ.get('GPMPC_FUZZ_EXAMPLES', 1500)) // 10)
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
D, P = 7, 5

moderate = st.floats(-3.0, 3.0)


@st.composite
def training_sets(draw):
    """1-12 points drawn from a pool of at most 3 distinct inputs: duplicates are the rule."""
    pool = draw(st.lists(st.lists(moderate, min_size=D, max_size=D), min_size=1, max_size=3))
    picks = draw(st.lists(st.integers(0, len(pool) - 1), min_size=1, max_size=12))
    Z = np.array([pool[i] for i in picks])
    Y = np.array(draw(st.lists(st.lists(moderate, min_size=P, max_size=P), min_size=len(picks),
                               max_size=len(picks))))
    return Z, Y


def _gp(Z, Y, **kwargs):
    gp = ResidualGP(budget=8, **kwargs)
    for z, y in zip(Z, Y):
        gp.add(z, y)
    return gp


def _assert_posterior_sane(gp, z):
    mean, var = gp.predict(z)
    assert mean.shape == var.shape == (P,)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var))
    assert np.all(var >= -1e-12)
    assert np.all(var <= gp.signal_var + 1e-9)  # the posterior never exceeds the prior variance


@FUZZ
@given(training_sets(), st.lists(moderate, min_size=D, max_size=D))
def test_duplicate_points_give_finite_posterior(data, z):
    Z, Y = data
    gp = _gp(Z, Y)
    assert gp.n_points == min(len(Z), 8)
    _assert_posterior_sane(gp, np.array(z))


@settings(FUZZ, max_examples=max(10, EXAMPLES // 5))  # each example is a hyperparameter fit
@given(training_sets(), st.lists(moderate, min_size=D, max_size=D))
def test_duplicate_points_fit_within_bounds(data, z):
    Z, Y = data
    gp = _gp(Z, Y)
    assert np.isfinite(gp.fit_hyperparameters(max_iter=5))
    _assert_posterior_sane(gp, np.array(z))


@pytest.mark.parametrize('noise_var', [1e-8, 1e-3, 1.0])
def test_one_point_gp_interpolates_within_noise(noise_var):
    z, y = np.full(D, 0.3), np.arange(P, dtype=float) * 0.01
    gp = _gp([z], [y], noise_var=noise_var, signal_var=1e-2)
    mean, var = gp.predict(z)
    np.testing.assert_allclose(mean, y * 1e-2 / (1e-2 + noise_var), rtol=1e-9)
    np.testing.assert_allclose(var, 1e-2 - 1e-4 / (1e-2 + noise_var), rtol=1e-6, atol=1e-15)


log_extremes = st.one_of(st.floats(-50.0, 50.0), st.sampled_from([-745.0, -700.0, 700.0, 710.0, 1e300]))


@FUZZ
@given(training_sets(), st.lists(log_extremes, min_size=D + 2, max_size=D + 2), st.lists(moderate, min_size=D,
                                                                                        max_size=D))
def test_extreme_hyperparameters_are_used_or_rejected_clearly(data, row, z):
    Z, Y = data
    gp = _gp(Z, Y)
    log_params = np.tile(row, (P, 1))
    try:
        gp.set_log_params(log_params)
    except ValueError as exc:
        assert 'log_params' in str(exc)
        _assert_posterior_sane(gp, np.array(z))  # a rejected setting leaves the model as it was
        return
    _assert_posterior_sane(gp, np.array(z))


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize('where', ['z', 'y'])
def test_gp_rejects_non_finite_points(bad, where):
    gp = ResidualGP()
    z, y = np.zeros(D), np.zeros(P)
    (z if where == 'z' else y)[3] = bad
    with pytest.raises(ValueError, match=f'{where} must be finite'):
        gp.add(z, y)
    assert gp.n_points == 0


# --- controller ---------------------------------------------------------------------------------------

@pytest.fixture(scope='module')
def tmpc():
    return Controller(ControllerConfig.experiment('tmpc'))


def _box_edges():
    cfg = ControllerConfig.experiment('tmpc')
    (x0, y0), (x1, y1) = cfg.box_min, cfg.box_max
    return [(x, y) for x in (x0, x1) for y in (y0, y1)] + [(x0, 0.1), (x1, 0.1), (0.0, y0), (0.0, y1)]


@pytest.mark.parametrize('kind', ['tmpc', 'gpmpc'])
@pytest.mark.parametrize('xy', _box_edges())
def test_state_at_the_box_edge_gives_a_command_within_limits(kind, xy):
    cfg = ControllerConfig.experiment(kind)
    controller = Controller(cfg)
    u = controller.step(np.array([xy[0], xy[1], 0.0, 0.0, 0.0]))
    assert u.shape == (2,) and np.all(np.isfinite(u))
    assert abs(u[0]) <= 0.2 + 1e-12 and abs(u[1]) <= 0.2 + 1e-12


@pytest.mark.parametrize('index', range(5))
@pytest.mark.parametrize('bad', [math.nan, math.inf])
def test_non_finite_state_is_a_clear_value_error(tmpc, index, bad):
    o = np.array([0.5, 0.07, -0.5, 0.0, 0.0])
    o[index] = bad
    with pytest.raises(ValueError, match=r'o: expected 5 finite values'):
        tmpc.step(o)


state_values = st.one_of(st.floats(-1.0, 1.0), st.floats(allow_nan=True, allow_infinity=True),
                         st.sampled_from([1e308, -1e308, 1e150, 5e-324]))


@FUZZ
@given(st.lists(state_values, min_size=5, max_size=5))
def test_any_state_gives_a_bounded_command_or_a_value_error(tmpc, o):
    """What `Servo` relies on: a command within the limits, or a ValueError it turns into a stop."""
    tmpc.reset()
    try:
        u = tmpc.step(np.array(o))
    except ValueError:
        return
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 0.2 + 1e-12)
