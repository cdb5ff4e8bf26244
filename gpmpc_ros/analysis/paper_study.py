"""The paper's Table 1 simulation study: GPMPC, T-MPC and Q-GPMPC on the eq. (64) plant.

Each run closes the loop between a `Controller` and the core `Plant` from o_0 to o* (DESIGN.md §4)
and keeps what the paper's Figs. 4-7 show: the image-plane and world trajectories, errors, inputs,
and at a few steps the predicted horizon (mean and 95 % band) beside the real one, obtained by
applying the same input sequence to a copy of the plant.
"""
from __future__ import annotations

import copy
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from gpmpc_ros.core.controller import KINDS, Controller, ControllerConfig
from gpmpc_ros.core.plant import Plant, PlantConfig

O0_TABLE1 = np.array([0.5, 0.1, 0.0, 0.0, 0.0])     # Table 1 initial state
START_SPREAD = 1e-6                                 # [-] x_i between the starts of successive seeds
STATIC_WINDOW_S = 2.0                               # [s] static error: mean |error| over the final 2 s
EXPERIMENT_TOLERANCE = (0.01, 0.01, 0.035)          # |e_x|, |e_y|, |e_theta| [rad] (Section 5)
SNAPSHOT_STEPS = (20, 60, 102)                      # Fig. 5's predicted horizons
#: The control period statistics leave out the first step (the GP's first solve and numba's warm-up).
MIN_STEPS = 2
PAPER_RESULTS = {                                   # Section 4 / DESIGN.md §4
    'gpmpc': {'static_error': {'theta': 0.002, 'x': 0.002, 'y': 0.004}, 'control_period_s': 0.080,
              'visibility': 'stays inside'},
    'tmpc': {'static_error': None, 'control_period_s': 0.046, 'visibility': 'leaves the box'},
    'qgpmpc': {'static_error': {'theta': 0.038, 'x': 0.022, 'y': 0.01}, 'control_period_s': None,
               'visibility': None},
}


@dataclass
class HorizonSnapshot:
    """The predicted horizon at one step and the plant's real response to the same inputs."""

    step: int
    mean: np.ndarray       # (M+1, 5) predicted mean of o
    std: np.ndarray        # (M+1, 5) predicted std of o
    real: np.ndarray       # (M+1, 5) the plant's true o under the predicted inputs


@dataclass
class Run:
    """One closed-loop run."""

    kind: str
    config: ControllerConfig
    observations: np.ndarray                 # (K+1, 5) measured o_k
    inputs: np.ndarray                       # (K, 2) applied u_k
    poses: np.ndarray                        # (K+1, 3) world X, Y, yaw
    step_s: np.ndarray                       # (K,) wall time of each controller step [s]
    T: float                                 # [s] the plant's sample period: the runs' time per step
    seed: int                                # the plant's seed, which also names the start (`start`)
    horizons: list[HorizonSnapshot] = field(default_factory=list)


class RunFailed(RuntimeError):
    """A closed-loop run stopped at a step the controller could not take (a failed run, not a bad argument).

    `run_study` sets `finished`: the study's record so far, its scenario and the metrics of every run that
    ended before this one, so that a long study's failure loses nothing already computed.
    """

    finished: dict | None = None


def check_sample_time(config: ControllerConfig, plant_config: PlantConfig) -> None:
    """Refuse a controller whose sample time is not the plant's: its model would predict another period.

    Raises:
        ValueError: naming both T and how to set the plant's.
    """
    if config.T != plant_config.T:
        raise ValueError(f"controller T = {config.T:g} s differs from the plant's T = {plant_config.T:g} s: give "
                         f"both one T (gpmpc paper: --set T=VALUE and, for the plant, a --plant YAML with T: VALUE)")


def simulate(config: ControllerConfig, plant_config: PlantConfig, *, steps: int, o0: np.ndarray = O0_TABLE1,
             seed: int | None = None, snapshot_steps: tuple[int, ...] = (), progress: bool = False) -> Run:
    """Close the loop for `steps` samples; `seed` is the plant's (None: `plant_config.seed`).

    Raises:
        ValueError: a controller T other than the plant's (`check_sample_time`).
        RunFailed: a controller step failed (a non-finite observation, a diverged horizon), naming the
            controller, seed, step and cause.
    """
    if steps < 1:
        raise ValueError(f'steps: must be >= 1, got {steps}')
    check_sample_time(config, plant_config)
    seed = plant_config.seed if seed is None else seed
    controller = Controller(config)
    plant = Plant(plant_config, o0, seed=seed)
    obs, inputs, poses, times, horizons = [plant.observe()], [], [plant.pose], [], []
    for k in range(steps):
        t0 = time.perf_counter()
        try:
            u = controller.step(obs[-1])
        # Controller.step's failures (numpy's LinAlgError is a ValueError) and any floating-point trap: the
        # study is lost either way, so say where, as a failed run rather than a bad argument.
        except (ValueError, FloatingPointError) as exc:
            cause = ("the feature is not seen (the plant's x_i, y_i are NaN: it is at or behind the camera)"
                     if not np.all(np.isfinite(obs[-1][:2])) else f'{type(exc).__name__}: {exc}')
            raise RunFailed(f'{config.kind}, seed {seed}: step {k} failed at o = {np.round(obs[-1], 4).tolist()}: '
                            f'{cause}') from exc
        times.append(time.perf_counter() - t0)
        if k in snapshot_steps:
            horizons.append(_snapshot(k, controller, plant))
        obs.append(plant.step(u))
        inputs.append(u)
        poses.append(plant.pose)
        if progress and (k + 1) % 100 == 0:
            print(f'  {config.kind}: step {k + 1}/{steps}', file=sys.stderr, flush=True)
    return Run(kind=config.kind, config=config, observations=np.array(obs), inputs=np.array(inputs),
               poses=np.array(poses), step_s=np.array(times), T=plant_config.T, seed=seed, horizons=horizons)


def _snapshot(step: int, controller: Controller, plant: Plant) -> HorizonSnapshot:
    twin = copy.deepcopy(plant)
    real = [twin.true_observation()]
    for u in controller.prediction.inputs:      # already saturated, as applied
        twin.step(u)
        real.append(twin.true_observation())
    return HorizonSnapshot(step=step, mean=controller.prediction.mean, std=controller.prediction.std,
                           real=np.array(real))


def box_violation(xy: np.ndarray, box_min, box_max) -> np.ndarray:
    """Distance outside the visibility box per sample (0 inside), (K,)."""
    below = np.asarray(box_min) - xy
    above = xy - np.asarray(box_max)
    return np.linalg.norm(np.maximum(np.maximum(below, above), 0.0), axis=-1)


def settle_step(errors: np.ndarray, tolerance=EXPERIMENT_TOLERANCE) -> int | None:
    """First step after which |error| stays inside `tolerance` (errors (K, 3) in x, y, theta)."""
    inside = np.all(np.abs(errors) < np.asarray(tolerance), axis=1)
    if not inside[-1]:
        return None
    outside = np.nonzero(~inside)[0]
    return 0 if outside.size == 0 else int(outside[-1] + 1)


def static_window(T: float, samples: int | None = None) -> int:
    """Samples the static error is the mean over: those of the final STATIC_WINDOW_S of plant time, one
    per period T, or all `samples` of a run that has fewer (`scenario.static_window_s` records which)."""
    window = max(1, int(round(STATIC_WINDOW_S / T)))
    return window if samples is None else min(window, samples)


def metrics(run: Run) -> dict:
    """The results.json entry of one run, its seed first."""
    cfg = run.config
    o = run.observations
    err = o[:, :3] - np.asarray(cfg.o_star[:3])
    static = np.mean(np.abs(err[-static_window(run.T, len(err)):]), axis=0)
    violation = box_violation(o[:, :2], cfg.box_min, cfg.box_max)
    return {
        'seed': run.seed,
        'static_error': {'theta': float(static[2]), 'x': float(static[0]), 'y': float(static[1])},
        'visibility_violations': int(np.count_nonzero(violation > 0.0)),
        'max_violation': float(violation.max()),
        'settle_step': settle_step(err),
        'control_period_s': {'mean': float(np.mean(run.step_s[1:])),
                             'p95': float(np.percentile(run.step_s[1:], 95))},
    }


def start(seed: int) -> np.ndarray:
    """o_0 of run `seed`: Table 1's, moved START_SPREAD * seed in x_i.

    The Table 1 plant is noise-free, so its seed alone changes nothing; the closed loop is sensitive
    to its last bits, and starts this close apart show the spread of what it does.
    """
    o0 = O0_TABLE1.copy()
    o0[0] += START_SPREAD * seed
    return o0


def run_study(*, steps: int = 400, seeds: int = 1, plant_config: PlantConfig | None = None,
              overrides: dict | None = None, snapshot_steps: tuple[int, ...] = SNAPSHOT_STEPS,
              progress: bool = True) -> tuple[dict, dict[str, list[Run]]]:
    """Run every controller `seeds` times; returns (results.json content, the runs).

    The runs are seeds s, s + 1, ..., s + seeds - 1 from s = `plant_config.seed`: seed j is the plant's
    noise seed and starts `start(j)`. Horizons are snapshot at those of `snapshot_steps` that lie inside
    the run (none when `steps` <= 20).

    Raises:
        ValueError: bad steps or seeds, or a controller T other than the plant's.
        RunFailed: a run's controller step failed (see `simulate`); its `finished` holds the scenario, the
            failure and the metrics of the runs that had ended (`finished_runs`, per kind, each with its seed).
    """
    if steps < MIN_STEPS:
        raise ValueError(f'steps: must be >= {MIN_STEPS}, got {steps}')
    if seeds < 1:
        raise ValueError(f'seeds: must be >= 1, got {seeds}')
    snapshot_steps = tuple(k for k in snapshot_steps if 0 <= k < steps)
    plant_config = PlantConfig.table1() if plant_config is None else plant_config
    run_seeds = [plant_config.seed + k for k in range(seeds)]
    # K steps give K + 1 samples, one per period T: the window's plant time (2 s, or less in a short run)
    scenario = {'o0': O0_TABLE1.tolist(), 'start_spread': START_SPREAD, 'steps': steps, 'seeds': seeds,
                'run_seeds': run_seeds, 'T': plant_config.T, 'plant': plant_config.to_dict(),
                'static_window_s': static_window(plant_config.T, steps + 1) * plant_config.T}
    runs: dict[str, list[Run]] = {}
    for kind in KINDS:
        config = ControllerConfig.table1(kind, **(overrides or {}))
        if progress:
            print(f'{kind}: {seeds} run(s) of {steps} steps', file=sys.stderr, flush=True)
        runs[kind] = []
        for seed in run_seeds:
            try:
                runs[kind].append(simulate(config, plant_config, steps=steps, o0=start(seed), seed=seed,
                                           snapshot_steps=snapshot_steps, progress=progress))
            except RunFailed as exc:
                exc.finished = {'scenario': scenario, 'failed': {'kind': kind, 'seed': seed, 'error': str(exc)},
                                'finished_runs': {k: [metrics(r) for r in rs] for k, rs in runs.items() if rs}}
                raise
    results = {'scenario': scenario, 'paper': PAPER_RESULTS,
               'controllers': {kind: _aggregate([metrics(r) for r in rs]) for kind, rs in runs.items()}}
    return results, runs


def _aggregate(per_seed: list[dict]) -> dict:
    """A controller's results.json entry: its runs' statistics, and the runs themselves in `per_seed`.

    The same for any number of runs (one run's statistics are its own numbers): static errors and
    control periods are means over the runs, `visibility_violations` and `max_violation` the largest,
    `settle_step` the latest, None when a run never settles (the table's `outside` is the range, from
    `per_seed`).
    """
    mean = lambda key, sub: float(np.mean([m[key][sub] for m in per_seed]))
    return {
        'static_error': {k: mean('static_error', k) for k in ('theta', 'x', 'y')},
        'visibility_violations': int(max(m['visibility_violations'] for m in per_seed)),
        'max_violation': float(max(m['max_violation'] for m in per_seed)),
        'settle_step': None if any(m['settle_step'] is None for m in per_seed)
        else int(max(m['settle_step'] for m in per_seed)),
        'control_period_s': {k: mean('control_period_s', k) for k in ('mean', 'p95')},
        'per_seed': per_seed,
    }


def format_table(results: dict) -> str:
    """The study's table beside the paper's numbers, as plain text.

    Over several seeds a first header line says what each column is of the runs (README's Table 1):
    the mean of the errors and periods, the range of the samples outside the box, the largest
    distance outside and the latest settle step. A run shorter than the static error's window gets
    a last line saying the errors are over the whole run.
    """
    widths = {'e_theta': 9, 'e_x': 8, 'e_y': 8, 'outside': 7, 'max_out': 9, 'settle': 7, 'period ms': 10,
              'p95 ms': 7}
    over_seeds = ('mean', 'mean', 'mean', 'range', 'max', 'latest', 'mean', 'mean')
    header = f'{"controller":<10} ' + ' '.join(f'{name:>{w}}' for name, w in widths.items())
    lines = [header + ' | paper: e_theta e_x e_y, period']
    if results['scenario']['seeds'] > 1:
        lines.insert(0, f'{"":<10} ' + ' '.join(f'{stat:>{w}}' for stat, w in zip(over_seeds, widths.values())))
    for kind, m in results['controllers'].items():
        se, cp = m['static_error'], m['control_period_s']
        paper = PAPER_RESULTS[kind]
        ps = paper['static_error']
        paper_txt = (f'{ps["theta"]:.3f} {ps["x"]:.3f} {ps["y"]:.3f}' if ps else '   -')
        paper_txt += f', {1e3 * paper["control_period_s"]:.0f} ms' if paper['control_period_s'] else ''
        paper_txt += f' ({paper["visibility"]})' if paper['visibility'] else ''
        settle = '-' if m['settle_step'] is None else str(m['settle_step'])
        outside = sorted({r['visibility_violations'] for r in m['per_seed']})
        outside_txt = str(outside[0]) if len(outside) == 1 else f'{outside[0]}-{outside[-1]}'
        lines.append(f'{kind:<10} {se["theta"]:9.4f} {se["x"]:8.4f} {se["y"]:8.4f} {outside_txt:>7} '
                     f'{m["max_violation"]:9.4f} {settle:>7} {1e3 * cp["mean"]:10.2f} {1e3 * cp["p95"]:7.2f} | '
                     f'{paper_txt}')
    scenario = results['scenario']
    samples, window = scenario['steps'] + 1, static_window(scenario['T'])
    if samples < window:
        lines.append(f'note: e_theta, e_x, e_y are the mean |error| over all {samples} samples of the run, o_0 '
                     f'included (static_window_s = {scenario["static_window_s"]:g}, a sample per T = '
                     f'{scenario["T"]:g} s), not over the final {STATIC_WINDOW_S:g} s ({window} samples)')
    return '\n'.join(lines)
