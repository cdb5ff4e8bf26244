"""Speed of the controller (on the Table 1 closed loop with the GP at its full budget) and of perception.

Timings are wall-clock medians and 95th percentiles of many steps; they are figures for the
README and `gpmpc bench`, never assertions in tests.
"""
from __future__ import annotations

import time
from collections.abc import Iterable

import numpy as np

from gpmpc_ros.core.controller import Controller, ControllerConfig
from gpmpc_ros.core.plant import Plant, PlantConfig
from gpmpc_ros.perception.camera_model import CameraModel
from gpmpc_ros.perception.image import array_to_image
from gpmpc_ros.perception.pipeline import perceive
from gpmpc_ros.perception.render import PAPER_INTRINSICS, TagRenderer, tag_corners
from gpmpc_ros.perception.tags import TagDetector, TagTracker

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


def benchmark_perception(*, n: int = 200, quad_decimate: float = 2.0, noise_std: float = 2.0, track: bool = False,
                         seed: int = 0) -> dict[str, float]:
    """Time `perceive` on rendered 640x480 rgb8 images of a 0.16 m tag at 0.6-2 m.

    Args:
        track: a `TagTracker` on frames of a tag drifting slowly across the view (as a servoing
            camera sees it), instead of a `TagDetector` on unrelated frames.

    Returns:
        dict of median_ms and p95_ms per image, and found (fraction of images with a feature).
    """
    if n < 1:
        raise ValueError(f'n: must be >= 1, got {n}')
    renderer = TagRenderer(**PAPER_INTRINSICS, noise_std=noise_std, seed=seed)
    camera = CameraModel.pinhole(**PAPER_INTRINSICS)
    detector = TagDetector(quad_decimate=quad_decimate)
    rng = np.random.default_rng(seed)
    frames = min(n, 20)  # a few distinct frames, cycled: 200 rgb frames would be 180 MB
    if track:
        # forth and back along a path within the box, so the cycled sequence stays continuous
        s = np.concatenate([np.linspace(0.0, 1.0, frames // 2), np.linspace(1.0, 0.0, frames - frames // 2)])
        depth = 1.2 - 0.4 * s                                                      # [m]
        centres = np.stack([0.2 - 0.3 * s, 0.05 + 0.1 * s, np.ones_like(s)], axis=1) * depth[:, None]
        facings = [np.array([0.2 * (1.0 - v), 0.0, -1.0]) for v in s]
    else:
        depth = rng.uniform(0.6, 2.0, frames)  # [m]
        # within the paper's experiment box (x in [-0.38, 0.58], y in [0, 0.26]), tag fully in view
        centres = np.stack([rng.uniform(-0.3, 0.3, frames), rng.uniform(0.0, 0.2, frames),
                            np.ones(frames)], axis=1) * depth[:, None]
        facings = [np.array([rng.uniform(-0.3, 0.3), 0.0, -1.0]) for _ in range(frames)]
    images = [array_to_image(renderer.render(tag_corners(centre, size=0.16, facing=facing,
                                                         up=np.array([0.0, 1.0, 0.0]))))
              for centre, facing in zip(centres, facings)]
    search = TagTracker(detector) if track else detector
    elapsed_s = np.empty(n)  # [s]
    found = 0
    for k in range(n):
        start = time.perf_counter()
        feature = perceive(images[k % len(images)], detector=search, camera=camera)
        elapsed_s[k] = time.perf_counter() - start
        found += feature is not None
    timing = summary_ms(elapsed_s)
    return {'median_ms': timing['median'], 'p95_ms': timing['p95'], 'found': found / n}
