"""Speed of the controller, measured on the Table 1 closed loop with the GP at its full budget.

Timings are wall-clock medians and 95th percentiles of many steps; they are figures for the
README and `gpmpc bench`, never assertions in tests.
"""
from __future__ import annotations

import time
from collections.abc import Iterable

import numpy as np

from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.core.plant import Plant, PlantConfig

from .paper_study import O0_TABLE1
from .stats import percentiles


def summary_ms(seconds: Iterable[float]) -> dict[str, float]:
    """Median, p95 and max of durations given in seconds, in milliseconds, and their number."""
    s = percentiles(1e3 * np.fromiter(seconds, dtype=float), quantiles=(50, 95))
    return {'median': s['p50'], 'p95': s['p95'], 'max': s['max'], 'n': s['n']}


def controller_timing(*, kind: str = 'gpmpc', warmup_steps: int = 250, steps: int = 300,
                      overrides: dict | None = None) -> dict[str, dict[str, float]]:
    """Per-step solve and GP-update times once the GP is full (`warmup_steps` >= the budget).

    The loop restarts from o_0 whenever it has settled, so the solver keeps working on transients
    rather than timing a robot at rest; the GP carries over between restarts.
    """
    if steps < 1 or warmup_steps < 0:
        raise ValueError(f'steps: must be >= 1 and warmup_steps >= 0, got {steps}, {warmup_steps}')
    config = ControllerConfig.table1(kind, **(overrides or {}))
    controller = Controller(config)
    plant = Plant(PlantConfig.table1(), O0_TABLE1)
    o = plant.observe()
    solve, learn, refit = [], [], []
    for k in range(warmup_steps + steps):
        u = controller.step(o)
        if k >= warmup_steps:
            refitted = controller.stats.get('gp_refit') == 'inline'
            (refit if refitted else learn).append(controller.stats['gp_update_ms'] / 1e3)
            solve.append(controller.stats['solve_ms'] / 1e3)
        o = plant.step(u)
        if config.goal_reached(o) and np.abs(o[3:]).max() < 1e-3:
            plant = Plant(PlantConfig.table1(), O0_TABLE1)
            controller.reset(keep_gp=True)
            o = plant.observe()
    result = {'solve_ms': summary_ms(solve)}
    if controller.gp is not None:
        result['gp_add_ms'] = summary_ms(learn)
        result['gp_size'] = controller.gp.n_points
        if refit:
            result['gp_add_and_refit_ms'] = summary_ms(refit)
    return result


def gp_refit_timing(*, points: int = 200, repeats: int = 5, seed: int = 0) -> dict[str, float]:
    """Hyperparameter refits of a full GP on Table 1 transitions (what `gp_refit` moves off the loop)."""
    if points < 1 or repeats < 1:
        raise ValueError(f'points and repeats: must be >= 1, got {points}, {repeats}')
    config = ControllerConfig.table1('gpmpc', gp_refit_every=10 ** 6)
    controller = Controller(config)
    plant = Plant(PlantConfig.table1(), O0_TABLE1, seed=seed)
    o = plant.observe()
    while controller.gp.n_points < points:
        o = plant.step(controller.step(o))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        controller.gp.fit_hyperparameters()
        times.append(time.perf_counter() - t0)
    return summary_ms(times)
