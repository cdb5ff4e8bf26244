"""The Table 1 study: one sample time for controller and plant, the plant's seed as the first run's,
a failed step named by controller, seed and step, and a table that says what it aggregates."""
import numpy as np
import pytest

from gpmpc_ros.analysis.paper_study import (
    O0_TABLE1, Run, RunFailed, _aggregate, format_table, metrics, run_study,
)
from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.core.plant import Plant, PlantConfig

NOISY = {'sensors': {'feature_noise_std': 0.002, 'gyro_noise_std': 0.002}}


@pytest.mark.parametrize('plant_T, overrides', [(0.05, {'T': 0.1}), (0.1, {})],
                         ids=['controller T set', 'plant T set'])
def test_a_controller_T_other_than_the_plants_is_refused(plant_T: float, overrides: dict) -> None:
    """Before, the controller's model assumed its own T while the plant stepped at another."""
    plant = PlantConfig.from_dict({'T': plant_T})
    controller_T = overrides.get('T', 0.05)
    with pytest.raises(ValueError, match=rf"^controller T = {controller_T:g} s differs from the plant's "
                                         rf"T = {plant_T:g} s: give both one T"):
        run_study(steps=2, plant_config=plant, overrides=overrides, progress=False)


@pytest.mark.parametrize('T, window', [(0.05, 40), (0.1, 20)])
def test_the_static_error_is_over_the_final_2_s_of_plant_time(T: float, window: int) -> None:
    """Before, the window was 2 s of the controller's T: 40 samples, 4 s of a 0.1 s plant."""
    config = ControllerConfig.table1()   # T = 0.05 s
    o = np.tile(np.asarray(config.o_star), (61, 1))
    o[:-window, 2] += 1.0                 # e_theta 1 rad until the final `window` samples
    run = Run(kind='gpmpc', config=config, observations=o, inputs=np.zeros((60, 2)),
              poses=np.zeros((61, 3)), step_s=np.full(60, 1e-3), T=T, seed=0)
    assert metrics(run)['static_error']['theta'] == 0.0


@pytest.mark.parametrize('steps, T, window_s, note', [
    (10, 0.05, 0.55, 'over all 11 samples of the run, o_0 included (static_window_s = 0.55, a sample per T = 0.05 s), '
                     'not over the final 2 s (40 samples)'),
    (8, 0.1, 0.9, 'over all 9 samples of the run, o_0 included (static_window_s = 0.9, a sample per T = 0.1 s), '
                  'not over the final 2 s (20 samples)'),
    (39, 0.05, 2.0, None),   # 40 samples: the window exactly
    (60, 0.05, 2.0, None),
])
def test_a_run_shorter_than_the_static_window_says_its_window(steps: int, T: float, window_s: float,
                                                              note: str | None) -> None:
    """Before, `--steps 10` gave the mean error over the whole 0.5 s run as the static error, unsaid."""
    results, runs = run_study(steps=steps, plant_config=PlantConfig.from_dict({'T': T}), overrides={'T': T},
                              snapshot_steps=(), progress=False)
    assert results['scenario']['static_window_s'] == pytest.approx(window_s, abs=1e-12)
    run = runs['gpmpc'][0]
    window = min(steps + 1, round(2.0 / T))
    expected = np.mean(np.abs(run.observations[-window:, 0] - run.config.o_star[0]))
    assert results['controllers']['gpmpc']['static_error']['x'] == pytest.approx(expected, rel=1e-12)
    notes = [line for line in format_table(results).splitlines() if line.startswith('note:')]
    assert notes == ([] if note is None else [f'note: e_theta, e_x, e_y are the mean |error| {note}'])


def test_the_plants_seed_is_the_first_runs_and_recorded() -> None:
    """Before, run k used plant seed k whatever the YAML's seed, which results.json recorded all the same."""
    steps = 4
    first, first_runs = run_study(steps=steps, seeds=3, plant_config=PlantConfig.from_dict(NOISY), progress=False)
    assert first['scenario']['run_seeds'] == [0, 1, 2]
    shifted, shifted_runs = run_study(steps=steps, seeds=1, plant_config=PlantConfig.from_dict({**NOISY, 'seed': 2}),
                                      progress=False)
    assert shifted['scenario']['run_seeds'] == [2] and shifted['scenario']['plant']['seed'] == 2
    for kind, runs in shifted_runs.items():
        np.testing.assert_array_equal(runs[0].observations, first_runs[kind][2].observations)
        assert not np.array_equal(runs[0].observations, first_runs[kind][0].observations)


@pytest.mark.parametrize('error', [np.linalg.LinAlgError('Array must not contain infs or NaNs'),
                                   ValueError('solve: no finite plan'), FloatingPointError('overflow')],
                         ids=lambda e: type(e).__name__)
def test_a_failed_step_names_the_controller_seed_step_and_cause(monkeypatch, error: Exception) -> None:
    """Before, the numpy error escaped bare, and the CLI took it for a bad argument."""
    real_step = Controller.step
    tmpc_steps = []

    def fails_at_3(self, o, *args, **kwargs):
        if self.config.kind == 'tmpc':
            if len(tmpc_steps) == 3:
                raise error
            tmpc_steps.append(o)
        return real_step(self, o, *args, **kwargs)

    monkeypatch.setattr(Controller, 'step', fails_at_3)
    with pytest.raises(RunFailed, match=rf'^tmpc, seed 1: step 3 failed at o = \[.*\]: '
                                        rf'{type(error).__name__}: {error}$'):
        run_study(steps=5, plant_config=PlantConfig.from_dict({'seed': 1}), progress=False)


def test_a_lost_feature_is_named_as_the_cause(monkeypatch) -> None:
    """The plant's x_i, y_i are NaN once the feature is at or behind the camera; Controller.step refuses them."""
    real_step = Plant.step

    def loses_the_feature(self, u, *args, **kwargs):
        o = real_step(self, u, *args, **kwargs)
        return np.concatenate([[np.nan, np.nan], o[2:]])

    monkeypatch.setattr(Plant, 'step', loses_the_feature)
    with pytest.raises(RunFailed, match=r"^gpmpc, seed 0: step 1 failed at o = \[nan, nan, .*\]: the feature is "
                                        r"not seen \(the plant's x_i, y_i are NaN"):
        run_study(steps=3, progress=False)


def _per_seed(outside: int, settle: int | None, seed: int = 0) -> dict:
    return {'seed': seed, 'static_error': {'theta': 0.001, 'x': 0.002, 'y': 0.003}, 'visibility_violations': outside,
            'max_violation': 0.001 * outside, 'settle_step': settle,
            'control_period_s': {'mean': 0.002, 'p95': 0.003}}


@pytest.mark.parametrize('per_seed, stats, outside, settle', [
    ([_per_seed(1, 100)], None, '1', '100'),
    ([_per_seed(1, 100), _per_seed(2, 300, 1)], ['mean', 'mean', 'mean', 'range', 'max', 'latest', 'mean', 'mean'],
     '1-2', '300'),
    ([_per_seed(0, 100), _per_seed(0, None, 1)], ['mean', 'mean', 'mean', 'range', 'max', 'latest', 'mean', 'mean'],
     '0', '-'),
], ids=['one seed', 'two seeds', 'one never settles'])
def test_the_table_says_what_each_column_is_over_the_seeds(per_seed: list[dict], stats: list[str] | None,
                                                            outside: str, settle: str) -> None:
    """Before, `viol` and `settle` were the maxima over the seeds, in a header that did not say so."""
    results = {'scenario': {'seeds': len(per_seed), 'o0': O0_TABLE1.tolist(), 'steps': 400, 'T': 0.05,
                            'static_window_s': 2.0},
               'controllers': {kind: _aggregate(per_seed) for kind in ('gpmpc', 'tmpc', 'qgpmpc')}}
    lines = format_table(results).splitlines()
    if stats:
        stat_line = lines.pop(0)
        assert stat_line.split() == stats
        for stat, name in zip(stats, ('e_theta', 'e_x', 'e_y', 'outside', 'max_out', 'settle', 'period ms', 'p95 ms')):
            end = lines[0].index(f' {name} ') + 1 + len(name)   # each statistic right-aligned over its column
            assert stat_line[end - len(stat):end] == stat
    assert lines[0].split()[:9] == ['controller', 'e_theta', 'e_x', 'e_y', 'outside', 'max_out', 'settle', 'period',
                                    'ms']
    for row in lines[1:]:
        assert row.split()[4] == outside and row.split()[6] == settle


@pytest.mark.parametrize('seeds', [1, 3])
def test_results_keep_every_run_with_its_seed_whatever_the_number_of_seeds(seeds: int) -> None:
    """Before, one seed's entry had no `per_seed`, and several seeds' entries had no `seed`: a reader had to
    branch on N."""
    results, runs = run_study(steps=3, seeds=seeds, plant_config=PlantConfig.from_dict({'seed': 4}), progress=False)
    run_seeds = [4 + k for k in range(seeds)]
    for kind, entry in results['controllers'].items():
        assert sorted(entry) == ['control_period_s', 'max_violation', 'per_seed', 'settle_step', 'static_error',
                                 'visibility_violations']
        assert [r['seed'] for r in entry['per_seed']] == run_seeds == [r.seed for r in runs[kind]]
        assert entry['per_seed'] == [metrics(r) for r in runs[kind]]
        if seeds == 1:   # one run's statistics are its own numbers
            assert {k: v for k, v in entry.items() if k != 'per_seed'} == \
                {k: v for k, v in entry['per_seed'][0].items() if k != 'seed'}


def _varied(seed: int, x: float, outside: int, settle: int | None) -> dict:
    entry = _per_seed(outside, settle, seed)
    entry['static_error']['x'] = x
    return entry


@pytest.mark.parametrize('runs, statistics', [
    ([_varied(0, 0.002, 1, 100)], (0.002, 1, 0.001, 100)),
    ([_varied(0, 0.002, 1, 100), _varied(1, 0.005, 4, 300), _varied(2, 0.002, 0, 200)], (0.003, 4, 0.004, 300)),
    ([_varied(0, 0.002, 1, 100), _varied(1, 0.005, 4, None)], (0.0035, 4, 0.004, None)),
], ids=['one seed', 'three seeds', 'one never settles'])
def test_the_aggregates_are_the_documented_statistics(runs: list[dict], statistics: tuple) -> None:
    """The mean static error x, the largest count and distance outside, the latest settle step (None when a
    run never settles; README_PROPOSAL documents each), and the runs in `per_seed`, for one seed too."""
    entry = _aggregate(runs)
    assert (entry['static_error']['x'], entry['visibility_violations'], entry['max_violation'],
            entry['settle_step']) == pytest.approx(statistics)
    assert entry['control_period_s'] == pytest.approx({'mean': 0.002, 'p95': 0.003})
    assert entry['per_seed'] == runs
