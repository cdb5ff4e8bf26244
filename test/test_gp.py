"""Tests of gpmpc_ros.core.gp: incremental factors against dense algebra, derivatives against
finite differences, the budget rules, the hyperparameter fit, persistence and input checks."""
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from gpmpc_ros.core.gp import (ResidualGP, _scaled_exp, claim_outputs, crew, differences, moment_buffers, posterior,
                               posterior_into, scratch_buffers)

D, P = 7, 5
# typical ranges of z = [x, y, theta, v_prev, w_prev, v_d, w_d]
Z_SCALE = np.array([0.6, 0.4, 1.0, 1.0, 0.5, 1.0, 0.5])


def random_inputs(rng, n):
    return rng.uniform(-1.0, 1.0, (n, D)) * Z_SCALE


def residual(z):
    """A smooth residual of the size the controller sees (1e-2..1e-1)."""
    z = np.atleast_2d(z)
    return np.column_stack([0.02 * np.sin(2 * z[:, 0]) * z[:, 5], 0.01 * z[:, 1] * z[:, 6],
                            0.03 * np.cos(z[:, 2]), 0.1 * (z[:, 3] - z[:, 5]),
                            0.05 * (z[:, 4] - z[:, 6])])


def varied_gp(**options):
    """A GP whose outputs have distinct hyperparameters, so a mix-up of outputs shows."""
    rng = np.random.default_rng(1)
    return ResidualGP(lengthscales=rng.uniform(0.4, 2.0, (P, D)),
                      signal_var=np.array([1e-2, 2e-3, 5e-2, 1e-1, 3e-2]),
                      noise_var=np.array([1e-3, 2e-4, 1e-3, 5e-3, 1e-4]), **options)


def dense_kernel(gp, A, B):
    """(p, len(A), len(B)) kernel matrices of eq. (17), computed directly."""
    out = np.empty((P, len(A), len(B)))
    for i in range(P):
        lam = gp.lengthscales[i] ** -2.0
        for a, za in enumerate(A):
            for b, zb in enumerate(B):
                out[i, a, b] = gp.signal_var[i] * np.exp(-0.5 * np.sum(lam * (za - zb) ** 2))
    return out


def dense_posterior(gp, z):
    Z, Y = gp.training_data
    k = dense_kernel(gp, Z, z[None])[:, :, 0]
    K = dense_kernel(gp, Z, Z) + gp.noise_var[:, None, None] * np.eye(len(Z))
    mean = np.array([k[i] @ np.linalg.solve(K[i], Y[:, i]) for i in range(P)])
    var = np.array([gp.signal_var[i] - k[i] @ np.linalg.solve(K[i], k[i]) for i in range(P)])
    return mean, var


def filled_gp(n, seed=0, **options):
    rng = np.random.default_rng(seed)
    gp = varied_gp(**options)
    Z = random_inputs(rng, n)
    for z, y in zip(Z, residual(Z)):
        gp.add(z, y)
    return gp


def assert_matches_dense(gp, seed=5):
    rng = np.random.default_rng(seed)
    for z in random_inputs(rng, 4):
        mean, var = gp.predict(z)
        ref_mean, ref_var = dense_posterior(gp, z)
        np.testing.assert_allclose(mean, ref_mean, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(var, ref_var, rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize('keep', ['informative', 'recent'])
@pytest.mark.parametrize('n_added', [1, 12, 40])
def test_incremental_posterior_matches_dense(keep, n_added):
    gp = filled_gp(n_added, budget=12, keep=keep)
    assert gp.n_points == min(n_added, 12)
    assert_matches_dense(gp)


def test_posterior_matches_dense_after_refit_and_further_evictions():
    gp = filled_gp(30, budget=20)
    gp.fit_hyperparameters(max_iter=5)
    assert_matches_dense(gp)
    rng = np.random.default_rng(9)
    for z in random_inputs(rng, 15):
        gp.add(z, residual(z)[0])
    assert_matches_dense(gp)


def test_recent_keeps_the_newest_points_in_order():
    rng = np.random.default_rng(2)
    Z = random_inputs(rng, 25)
    gp = varied_gp(budget=10, keep='recent')
    for z, y in zip(Z, residual(Z)):
        gp.add(z, y)
    np.testing.assert_array_equal(gp.training_data[0], Z[-10:])


def test_informative_evicts_the_point_with_the_smallest_leave_one_out_variance():
    rng = np.random.default_rng(3)
    Z = random_inputs(rng, 20)
    gp = varied_gp(budget=8, keep='informative')
    for z, y in zip(Z, residual(Z)):
        before = gp.training_data[0]
        gp.add(z, y)
        if len(before) < gp.budget:
            continue
        candidates = np.vstack([before, z])
        K = dense_kernel(gp, candidates, candidates) + gp.noise_var[:, None, None] * np.eye(9)
        score = sum(gp.noise_var[i] * np.diag(np.linalg.inv(K[i])) for i in range(P))
        expected = np.delete(candidates, np.argmax(score), axis=0)
        np.testing.assert_array_equal(gp.training_data[0], expected)


def test_informative_drops_a_repeated_point_before_an_isolated_one():
    gp = varied_gp(budget=3)
    gp.add(np.zeros(D), np.full(P, 0.01))
    gp.add(np.full(D, 3.0), np.full(P, 0.02))   # far from everything
    gp.add(np.zeros(D), np.full(P, 0.01))
    gp.add(np.full(D, -3.0), np.full(P, 0.03))
    Z = gp.training_data[0]
    assert sum(np.all(row == 0.0) for row in Z) == 1
    assert any(np.all(row == 3.0) for row in Z) and any(np.all(row == -3.0) for row in Z)


@pytest.mark.parametrize('n_points', [0, 1, 30])
def test_log_marginal_likelihood_matches_multivariate_normal(n_points):
    gp = filled_gp(n_points)
    log_params = gp.log_params + np.random.default_rng(4).normal(0.0, 0.3, gp.log_params.shape)
    lml, _ = gp.log_marginal_likelihood(log_params)
    Z, Y = gp.training_data
    expected = 0.0
    for i in range(P):
        ell, sf2, sn2 = np.exp(log_params[i, :D]), *np.exp(log_params[i, D:])
        if n_points:
            sq = ((Z[:, None, :] - Z[None, :, :]) / ell) ** 2
            K = sf2 * np.exp(-0.5 * sq.sum(axis=2)) + sn2 * np.eye(n_points)
            expected += multivariate_normal(np.zeros(n_points), K).logpdf(Y[:, i])
    assert lml == pytest.approx(expected, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize('seed', [0, 1])
def test_log_marginal_likelihood_gradient_matches_finite_differences(seed):
    gp = filled_gp(25, seed=seed)
    log_params = gp.log_params + np.random.default_rng(seed).normal(0.0, 0.3, gp.log_params.shape)
    _, grad = gp.log_marginal_likelihood(log_params)
    h = 1e-6
    fd = np.zeros_like(grad)
    for idx in np.ndindex(*grad.shape):
        step = np.zeros_like(log_params)
        step[idx] = h
        fd[idx] = (gp.log_marginal_likelihood(log_params + step)[0]
                   - gp.log_marginal_likelihood(log_params - step)[0]) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize('n_points', [1, 30])
def test_posterior_derivatives_match_finite_differences(n_points):
    gp = filled_gp(n_points)
    arrays = gp.kernel_arrays()
    z = random_inputs(np.random.default_rng(6), 1)[0]
    _, dmean, d2mean, _, dvar = posterior(z, *arrays, 2)
    h = 1e-5
    fd_dmean, fd_d2mean, fd_dvar = np.zeros((P, D)), np.zeros((P, D, D)), np.zeros((P, D))
    for a in range(D):
        e = np.zeros(D)
        e[a] = h
        plus, minus = posterior(z + e, *arrays, 1), posterior(z - e, *arrays, 1)
        fd_dmean[:, a] = (plus[0] - minus[0]) / (2 * h)
        fd_dvar[:, a] = (plus[3] - minus[3]) / (2 * h)
        fd_d2mean[:, :, a] = (plus[1] - minus[1]) / (2 * h)
    np.testing.assert_allclose(dmean, fd_dmean, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(dvar, fd_dvar, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(d2mean, fd_d2mean, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(d2mean, np.swapaxes(d2mean, 1, 2), rtol=1e-12, atol=0)


@pytest.mark.parametrize('order', [0, 1, 2])
def test_posterior_zero_fills_derivatives_beyond_order(order):
    gp = filled_gp(10)
    z = random_inputs(np.random.default_rng(7), 1)[0]
    mean, dmean, d2mean, var, dvar = posterior(z, *gp.kernel_arrays(), order)
    full = posterior(z, *gp.kernel_arrays(), 2)
    np.testing.assert_allclose(mean, full[0], rtol=1e-12)
    np.testing.assert_allclose(var, full[3], rtol=1e-12)
    assert np.any(dmean != 0) == (order >= 1) and np.any(dvar != 0) == (order >= 1)
    assert np.any(d2mean != 0) == (order >= 2)


@pytest.mark.parametrize('order', [0, 1, 2])
def test_outputs_shared_between_threads_are_the_posterior(order):
    """A thread that claims outputs from the last end beside `posterior_into`, from the first, leaves
    the numbers `posterior` gives, each output computed once."""
    gp = filled_gp(40)
    arrays = gp.kernel_arrays()
    (n, d), p = arrays[0].shape, arrays[4].shape[0]
    stages = 6
    zs = random_inputs(np.random.default_rng(3), stages)
    team = crew(stages, d, p)
    buffers = moment_buffers(stages, d, p)

    def helper():
        scratch = scratch_buffers(n, d, p)
        for t in range(stages):
            while team[0][0] < t + 1:
                pass
            differences(team[1][t], arrays[0], scratch[2])
            claim_outputs(*arrays, scratch, tuple(b[t] for b in buffers), order, team[2][t], team[3][t:], True, p)

    with ThreadPoolExecutor(1) as pool:
        helping = pool.submit(helper)
        scratch = scratch_buffers(n, d, p)
        for t in range(stages):
            posterior_into(zs[t], *arrays, scratch, tuple(b[t] for b in buffers), order, team, t)
        helping.result(timeout=30)
    assert (team[3] == p).all()   # p outputs written at each stage: none twice
    for t in range(stages):
        expected = posterior(zs[t], *arrays, order)
        for got, want in zip((b[t] for b in buffers), expected):
            np.testing.assert_array_equal(got, want)


def _at_offset(array: np.ndarray, offset: int) -> np.ndarray:
    """A copy of `array` starting `offset` doubles into a fresh buffer."""
    buffer = np.empty(array.size + 8)
    view = buffer[offset:offset + array.size].reshape(array.shape)
    view[...] = array
    return view


def test_posterior_bits_do_not_depend_on_where_the_arrays_lie():
    """The same numbers at other addresses give the same bits: a live run and its replay in another
    process allocate the GP's arrays elsewhere."""
    rng = np.random.default_rng(0)
    n, d, p = 203, 7, 5   # n not a multiple of any vector width
    args = (rng.normal(size=d), rng.normal(size=(n, d)), np.tril(rng.normal(size=(p, n, n))) * 0.1,
            rng.normal(size=(p, n)), rng.uniform(0.5, 2.0, size=(p, d)), rng.uniform(0.5, 1.0, size=p))

    def bits(*arrays) -> bytes:
        return np.concatenate([np.ravel(o) for o in posterior(*arrays, 2)]).tobytes()

    reference = bits(*args)
    variants = [[_at_offset(a, (3 * i + offset) % 8) for i, a in enumerate(args)] for offset in range(8)]
    assert all(bits(*v) == reference for v in variants)


def scaled_exp(x, scale=1.0):
    out, scratch = np.empty_like(x), np.empty_like(x)
    _scaled_exp(x, len(x), scale, scratch, out)
    return out


def test_scaled_exp_is_within_two_ulp_of_exp():
    x = np.concatenate([-np.logspace(-18, np.log10(707.0), 20001), np.linspace(-707.0, 0.0, 20001), [0.0]])
    eps = np.finfo(float).eps
    assert np.max(np.abs(scaled_exp(x) - np.exp(x)) / np.exp(x)) <= 2.0 * eps
    # the scale adds one rounding, and so does the reference's product
    assert np.max(np.abs(scaled_exp(x, 0.3) - 0.3 * np.exp(x)) / (0.3 * np.exp(x))) <= 3.0 * eps


def test_scaled_exp_floors_underflow_and_keeps_nan():
    out = scaled_exp(np.array([-708.0, -750.0, -np.inf, np.nan]))
    assert np.all((out[:3] > 0.0) & (out[:3] <= np.exp(-708.0) * (1 + 1e-15)))
    assert np.isnan(out[3])


@pytest.mark.parametrize('length', [1, 3, 4, 7, 200, 203])
def test_scaled_exp_bits_do_not_depend_on_the_length(length):
    """A value's bits are the same in the loops' vector body and in their remainder."""
    x = -np.random.default_rng(length).uniform(0.0, 30.0, 203)
    assert scaled_exp(x[:length]).tobytes() == scaled_exp(x)[:length].tobytes()


@pytest.mark.parametrize('stage', ['empty', 'filling', 'full', 'refitted', 'loaded'])
def test_kernel_arrays_are_contiguous_in_every_state(stage, tmp_path):
    """`posterior`'s sums run in an order fixed by the array layout; the GP hands it one layout only
    (C-contiguous), below its budget as at it, after a refit and after a load."""
    gp = filled_gp({'empty': 0, 'filling': 5}.get(stage, 20), budget=12)
    if stage == 'refitted':
        gp.fit_hyperparameters(max_iter=3)
    if stage == 'loaded':
        gp.save(tmp_path / 'gp.npz')
        gp = ResidualGP.load(tmp_path / 'gp.npz')
    assert all(a.flags['C_CONTIGUOUS'] and a.dtype == np.float64 for a in gp.kernel_arrays())


def test_empty_gp_returns_the_prior():
    gp = varied_gp()
    z = random_inputs(np.random.default_rng(8), 1)[0]
    mean, dmean, d2mean, var, dvar = posterior(z, *gp.kernel_arrays(), 2)
    np.testing.assert_array_equal(mean, 0.0)
    np.testing.assert_allclose(var, gp.signal_var)
    for derivative in (dmean, d2mean, dvar):
        np.testing.assert_array_equal(derivative, 0.0)


def test_one_point_gp_matches_the_closed_form():
    gp = varied_gp()
    z0, y0 = np.full(D, 0.1), np.arange(1.0, 6.0) * 0.01
    gp.add(z0, y0)
    z = np.full(D, 0.3)
    k = gp.signal_var * np.exp(-0.5 * np.sum((0.2 / gp.lengthscales) ** 2, axis=1))
    mean, var = gp.predict(z)
    np.testing.assert_allclose(mean, k * y0 / (gp.signal_var + gp.noise_var), rtol=1e-12)
    np.testing.assert_allclose(var, gp.signal_var - k ** 2 / (gp.signal_var + gp.noise_var),
                               rtol=1e-12)


@pytest.mark.parametrize('noise_var', [1e-3, 1e-8])
def test_duplicate_points_keep_the_factor_valid(noise_var):
    gp = ResidualGP(noise_var=noise_var, signal_var=1.0, noise_var_bounds=(1e-8, 1.0), budget=30)
    z = np.full(D, 0.2)
    rng = np.random.default_rng(10)
    for y in 0.05 + 1e-3 * rng.standard_normal((40, P)):
        gp.add(z, y)
    mean, var = gp.predict(z)
    # N copies, sf2 = 1: mean = sum(y) / (N + sn2), var = sn2 / (N + sn2)
    Y = gp.training_data[1]
    np.testing.assert_allclose(mean, Y.sum(axis=0) / (len(Y) + noise_var), rtol=1e-6)
    assert np.all(var >= 0.0)
    np.testing.assert_allclose(var, noise_var / (len(Y) + noise_var), rtol=0, atol=1e-9)


def test_batch_predict_matches_single_predictions():
    gp = filled_gp(15)
    Z = random_inputs(np.random.default_rng(11), 3)
    mean, var = gp.predict(Z)
    assert mean.shape == var.shape == (3, P)
    for r, z in enumerate(Z):
        single = gp.predict(z)
        np.testing.assert_array_equal(mean[r], single[0])
        np.testing.assert_array_equal(var[r], single[1])


def test_save_load_round_trip_is_exact(tmp_path):
    gp = filled_gp(30, budget=20, keep='recent', refit_every=7, learn_noise=True)
    gp.fit_hyperparameters(max_iter=3)
    gp.add(np.zeros(D), np.full(P, 0.01))
    gp.save(tmp_path / 'gp.npz')
    loaded = ResidualGP.load(tmp_path / 'gp.npz')
    z = random_inputs(np.random.default_rng(12), 5)
    for a, b in zip(gp.predict(z), loaded.predict(z)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(gp.log_params, loaded.log_params)
    for a, b in zip(gp.kernel_arrays(), loaded.kernel_arrays()):
        np.testing.assert_array_equal(a, b)
    # the refit cadence and the initial hyperparameters travel too
    refits = []
    for z in random_inputs(np.random.default_rng(13), 6):
        for model in (gp, loaded):
            model.add(z, residual(z)[0])
        refits.append((gp.maybe_refit(), loaded.maybe_refit()))
    assert refits == [(False, False)] * 5 + [(True, True)]   # 1 + 6 adds = refit_every
    gp.reset()
    loaded.reset()
    np.testing.assert_array_equal(gp.log_params, loaded.log_params)


def test_fit_improves_lml_and_finds_the_relevant_input():
    rng = np.random.default_rng(13)
    Z = random_inputs(rng, 80)
    # only output 0 carries signal, varying along z_0 alone on a lengthscale of ~0.3
    Y = np.zeros((80, P))
    Y[:, 0] = 0.1 * np.sin(Z[:, 0] / 0.3) + 0.01 * rng.standard_normal(80)
    gp = ResidualGP(noise_var=1e-4)
    for z, y in zip(Z, Y):
        gp.add(z, y)
    before = gp.log_marginal_likelihood()[0]
    after = gp.fit_hyperparameters()
    assert after > before
    assert after == pytest.approx(gp.log_marginal_likelihood()[0])
    ell = gp.lengthscales[0]
    assert 0.1 < ell[0] < 0.8
    assert np.all(ell[1:] > 3.0 * ell[0])
    np.testing.assert_allclose(gp.noise_var, 1e-4)   # fixed by default
    assert_matches_dense(gp)


def test_fit_respects_the_bounds():
    gp = ResidualGP(signal_var_bounds=(1e-6, 1e-3), signal_var=1e-4, lengthscale_bounds=(0.5, 2.0))
    rng = np.random.default_rng(14)
    for z in random_inputs(rng, 25):
        gp.add(z, np.full(P, 5.0) * np.sin(20 * z[0]))   # wants huge sf2 and tiny lengthscales
    gp.fit_hyperparameters()
    assert np.all(gp.signal_var <= 1e-3 * (1 + 1e-9))
    assert np.all((gp.lengthscales >= 0.5 * (1 - 1e-9)) & (gp.lengthscales <= 2.0 * (1 + 1e-9)))


def test_learn_noise_moves_the_noise_variance_towards_the_data():
    rng = np.random.default_rng(15)
    gp = ResidualGP(learn_noise=True, noise_var=1e-3)
    for z in random_inputs(rng, 40):
        gp.add(z, 0.1 * rng.standard_normal(P))   # pure noise of variance 1e-2
    gp.fit_hyperparameters()
    assert np.all(gp.noise_var + gp.signal_var > 3e-3)


def test_maybe_refit_cadence():
    gp = ResidualGP(refit_every=3)
    rng = np.random.default_rng(16)
    calls = []
    for z in random_inputs(rng, 7):
        gp.add(z, residual(z)[0])
        calls.append(gp.maybe_refit())
    assert calls == [False, False, True, False, False, True, False]
    gp.fit_hyperparameters(max_iter=1)
    gp.add(np.zeros(D), np.zeros(P))
    assert gp.maybe_refit() is False   # an explicit fit restarts the count


@pytest.mark.parametrize('options, name', [
    ({'budget': 0}, 'budget'),
    ({'n_inputs': 0}, 'n_inputs'),
    ({'refit_every': 2.5}, 'refit_every'),
    ({'keep': 'oldest'}, 'keep'),
    ({'noise_var': -1e-3}, 'noise_var'),
    ({'noise_var': np.ones(3) * 1e-3}, 'noise_var'),
    ({'signal_var': np.nan}, 'signal_var'),
    ({'lengthscales': np.ones(6)}, 'lengthscales'),
    ({'lengthscales': 1e4}, 'lengthscales'),
    ({'lengthscale_bounds': (2.0, 1.0)}, 'lengthscale_bounds'),
    ({'noise_var_bounds': (0.0, 1.0)}, 'noise_var_bounds'),
    ({'signal_var_bounds': 3.0}, 'signal_var_bounds'),
    ({'learn_noise': 'false'}, 'learn_noise'),      # bool('false') is True: the noise was learnt
    ({'learn_noise': 0}, 'learn_noise'),
    ({'noise_var': '1e-3'}, 'noise_var'),           # numpy reads the string as a number
    ({'signal_var': ['1e-2'] * P}, 'signal_var'),
    ({'lengthscales': True}, 'lengthscales'),
])
def test_bad_options_name_the_parameter(options, name):
    with pytest.raises(ValueError, match=name):
        ResidualGP(**options)


@pytest.mark.parametrize('call, name', [
    (lambda gp: gp.add(np.full(D, np.nan), np.zeros(P)), 'z'),
    (lambda gp: gp.add(np.zeros(D), np.array([0, 0, np.inf, 0, 0])), 'y'),
    (lambda gp: gp.add(np.zeros(D + 1), np.zeros(P)), 'z'),
    (lambda gp: gp.add(np.zeros(D), np.zeros(P - 1)), 'y'),
    (lambda gp: gp.predict(np.zeros((2, D - 1))), 'z'),
    (lambda gp: gp.predict(np.full(D, np.inf)), 'z'),
    (lambda gp: gp.log_marginal_likelihood(np.zeros((P, D))), 'log_params'),
    (lambda gp: gp.fit_hyperparameters(max_iter=0), 'max_iter'),
])
def test_bad_arguments_name_the_argument(call, name):
    gp = filled_gp(3)
    with pytest.raises(ValueError, match=rf'\b{name}\b'):
        call(gp)
    assert gp.n_points == 3   # a rejected add leaves the model untouched


@pytest.mark.parametrize('content', [b'', b'PK\x03\x04 truncated', b'not a model'])
def test_load_of_a_damaged_file_names_it(tmp_path, content):
    path = tmp_path / 'gp.npz'
    path.write_bytes(content)
    with pytest.raises(ValueError, match='gp.npz: not a GP model'):
        ResidualGP.load(path)


def test_save_replaces_the_file_whole(tmp_path):
    path = tmp_path / 'gp.npz'
    filled_gp(5).save(path)
    filled_gp(12).save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['gp.npz']  # no partial file left beside it
    assert ResidualGP.load(path).n_points == 12


@pytest.mark.parametrize('existing', ['directory', 'none'])
def test_a_save_onto_a_directory_is_refused_naming_it_and_leaves_no_staged_copy(tmp_path, existing):
    """Onto a directory, the rename raised IsADirectoryError and left `.gp.PID.partial` beside it."""
    path = tmp_path / 'gp'
    if existing == 'directory':
        path.mkdir()
        with pytest.raises(ValueError, match=r'gp: GP not saved: a directory'):
            filled_gp(3).save(path)
    else:
        filled_gp(3).save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['gp']


def test_a_failed_save_is_a_value_error_naming_the_path_and_leaves_no_staged_copy(tmp_path, monkeypatch):
    """Before, the OSError escaped as it was (the documented error is a ValueError naming the path)."""
    def refuse(src, dst):
        raise PermissionError(13, 'Permission denied', str(src))   # named the staged copy, a file never given

    monkeypatch.setattr('gpmpc_ros.core.gp.os.replace', refuse)
    with pytest.raises(ValueError, match=rf'^{tmp_path}/gp.npz: GP not saved: Permission denied$'):
        filled_gp(3).save(tmp_path / 'gp.npz')
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize('name', ['no_such_dir/gp.npz', 'a/b/gp.npz'])
def test_a_save_into_a_missing_directory_names_the_path_and_the_directory(tmp_path, name):
    """Before, a FileNotFoundError named `.gp.npz.PID.partial`, the staged copy, not the path given."""
    path = tmp_path / name
    with pytest.raises(ValueError, match=rf'^{path}: GP not saved: no directory {path.parent}$'):
        filled_gp(3).save(path)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize('content', [b'hello', b'', b'\x80\x04K\x01.', b'PK'])
def test_load_of_a_file_that_is_no_archive_says_so_and_never_advises_pickle(tmp_path, content):
    """Before, a text file was 'This file contains pickled (object) data. If you trust the file you can load it
    unsafely using the `allow_pickle=` keyword argument or `pickle.load()`': wrong, and unsafe advice."""
    path = tmp_path / 'notes.npz'
    path.write_bytes(content)
    with pytest.raises(ValueError, match=r'notes.npz: not a GP model.*not an .npz archive \(not a zip file\)') as info:
        ResidualGP.load(path)
    assert 'pickle' not in str(info.value)


@pytest.mark.parametrize('field', ['Y', 'Z', 'W', 'log_params'])
def test_a_model_with_non_finite_values_is_neither_saved_nor_loaded(tmp_path, field):
    path = tmp_path / 'gp.npz'
    good = filled_gp(4)
    good.save(path)
    bad = filled_gp(4)
    getattr(bad, f'_{field}').flat[0] = np.nan    # what no add or fit lets in, but a file can hold
    with pytest.raises(ValueError, match=f'gp.npz: GP not saved: non-finite values in {field}'):
        bad.save(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ['gp.npz']   # the last good model, no partial file
    assert ResidualGP.load(path).n_points == 4
    with np.load(path) as f:
        fields = dict(f)
    fields[field] = fields[field].copy()
    fields[field].flat[0] = np.inf
    np.savez(path, **fields)
    with pytest.raises(ValueError, match=f'gp.npz: not a GP model.*non-finite values in {field}'):
        ResidualGP.load(path)


def test_load_refuses_factors_that_do_not_fit_the_budget(tmp_path):
    path = tmp_path / 'gp.npz'
    filled_gp(6, budget=5).save(path)
    with np.load(path) as f:
        fields = dict(f)
    n = fields['Z'].shape[0]
    # what a save in the middle of an add used to write: one point over the budget, its row unset
    fields['Z'] = np.vstack([fields['Z'], fields['Z'][-1:]])
    fields['Y'] = np.vstack([fields['Y'], fields['Y'][-1:]])
    fields['W'] = np.pad(fields['W'], ((0, 0), (0, 1), (0, 1)))
    np.savez(path, **fields)
    with pytest.raises(ValueError, match=f'gp.npz: not a GP model.*{n + 1} points for a budget of 5'):
        ResidualGP.load(path)


def _edited(path, **changes):
    """The model saved at `path` rewritten with some of its fields changed."""
    with np.load(path) as f:
        fields = dict(f)
    for name, change in changes.items():
        fields[name] = change(fields[name])
    np.savez(path, **fields)


@pytest.mark.parametrize('changes, reason', [
    ({'log_params': lambda a: a + 800.0}, 'log_params must lie within'),                # exp overflows
    ({'log_params': lambda a: a[:3]}, r'log_params must be finite with shape \(5, 9\)'),
    ({'budget': lambda a: np.array(10 ** 6)}, 'budget must be <= 2000'),              # 36 TiB of factors
    ({'Y': lambda a: a[:, :2]}, r'data of shapes \(4, 7\) and \(4, 2\)'),
])
def test_load_refuses_a_model_whose_fields_do_not_fit_together(tmp_path, changes, reason):
    path = tmp_path / 'gp.npz'
    filled_gp(4).save(path)
    _edited(path, **changes)
    with pytest.raises(ValueError, match=f'gp.npz: not a GP model.*{reason}'):
        ResidualGP.load(path)


def test_load_of_a_single_array_file_names_it(tmp_path):
    path = tmp_path / 'gp.npy'
    np.save(path, np.zeros(3))
    with pytest.raises(ValueError, match=r'gp.npy: not a GP model.*not an .npz archive'):
        ResidualGP.load(path)


def test_budget_is_bounded():
    with pytest.raises(ValueError, match='budget must be <= 2000'):
        ResidualGP(budget=2001)
