"""Item 5, soak: the lock-step loop for many simulated minutes of repeated servo tasks, memory sampled."""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from gpmpc_ros.io.output import json_text, output_directory, write_json
from gpmpc_ros.stress import metrics
from gpmpc_ros.stress.probes import diagnostics, latest_stamp, progress, rss_mb

SAMPLE_PERIOD_S = 5.0  # [s sim] between memory samples (the loop ends a run whose sim time stalls)
PROGRESS_PERIOD_S = 5.0  # [s wall] between progress lines
MAX_GROWTH_MB = 5.0    # the target: RSS growth after warm-up
WARMUP_S = 120.0       # [s sim] memory before this is start-up, not growth


def min_sim_minutes(warmup_s: float = WARMUP_S) -> float:
    """The shortest soak [min sim] whose memory growth can be measured: the warm-up, then
    `metrics.MIN_GROWTH_SAMPLES` samples, and one sample period more (the run may end just before a sample)."""
    return (warmup_s + metrics.MIN_GROWTH_SAMPLES * SAMPLE_PERIOD_S) / 60.0


class SoakSampler:
    """`LoopHook` recording, every SAMPLE_PERIOD_S of sim time, sim time, every node's RSS and gp_size
    (also appended to a JSON-lines file as they come).

    On sim time, so that how many samples a soak takes does not depend on how fast the machine runs it.
    """

    def __init__(self, *, duration_s: float, samples_path: Path) -> None:
        """duration_s: simulated seconds of the run, for the progress line; samples_path: JSON lines."""
        self.duration_s = duration_s
        self.samples: list[dict] = []
        self._path = samples_path
        self._path.write_text('')
        self._first: float | None = None
        self._next = 0.0  # [s sim] of the next sample
        self._printed = -PROGRESS_PERIOD_S
        self._start = time.monotonic()

    def __call__(self, nodes, recorder) -> bool:
        from geometry_msgs.msg import PointStamped

        now = time.monotonic()
        stamp = latest_stamp(recorder, '/gpmpc/feature', PointStamped)
        if stamp is None:
            return False
        self._first = stamp if self._first is None else self._first
        if stamp - self._first < self._next:
            return False
        self._next = (np.floor((stamp - self._first) / SAMPLE_PERIOD_S) + 1.0) * SAMPLE_PERIOD_S
        rss = {name: rss_mb(p.pid) for name, p in nodes.running.items()}
        rss['recorder'] = rss_mb(os.getpid())
        gp_size = diagnostics(recorder).get('gp_size')
        sample = {'wall_s': now - self._start, 'sim_s': stamp - self._first, 'rss_mb': rss,
                  'gp_size': None if gp_size is None else int(gp_size)}
        self.samples.append(sample)
        with self._path.open('a') as f:
            f.write(json_text(sample, indent=None) + '\n')
        if now - self._start - self._printed < PROGRESS_PERIOD_S:
            return False
        self._printed = now - self._start
        progress(f'soak: sim {sample["sim_s"] / 60:5.1f} / {self.duration_s / 60:.1f} min, wall '
                 f'{sample["wall_s"] / 60:5.1f} min, gp_size {sample["gp_size"]}, RSS [MB] '
                 + ' '.join(f'{k.split("_")[0]}={v:.0f}' for k, v in rss.items() if v is not None))
        return False


def task_outcomes(*, feature_t: np.ndarray, state: np.ndarray, task_period_s: float, reached) -> list[bool]:
    """Per complete task window (task_period_s from the first feature): whether `reached(o)` held at some sample."""
    if feature_t.size == 0:
        return []
    k = ((feature_t - feature_t[0]) // task_period_s).astype(int)
    return [any(reached(o) for o in state[k == i]) for i in range(int(k.max()))]


def summarise_soak(samples: list[dict], *, warmup_s: float) -> dict:
    """Per process: RSS growth after warm-up (metrics.memory_growth on sim time); gp_size boundedness."""
    t = np.array([s['sim_s'] for s in samples])
    names = sorted({n for s in samples for n in s['rss_mb']})
    memory = {}
    for name in names:
        rss = np.array([np.nan if s['rss_mb'].get(name) is None else s['rss_mb'][name] for s in samples])
        ok = np.isfinite(rss)
        memory[name] = metrics.memory_growth(t=t[ok], rss_mb=rss[ok], warmup_t=warmup_s)
    gp = [s['gp_size'] for s in samples if s['gp_size'] is not None and s['sim_s'] >= warmup_s]
    growths = [m['growth_mb'] for m in memory.values() if m['growth_mb'] is not None]
    return {'memory': memory, 'max_growth_mb': max(growths) if growths else None,
            'growth_ok': bool(growths) and max(growths) < MAX_GROWTH_MB,
            'gp_size': metrics.bounded(np.array(gp)), 'gp_size_max': max(gp) if gp else None}


def plot_soak(samples: list[dict], path: Path, *, warmup_s: float) -> None:
    """RSS of every process and gp_size against simulated minutes."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    t = np.array([s['sim_s'] for s in samples]) / 60.0
    fig, (ax, ax_gp) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, height_ratios=(3, 1))
    for name in sorted({n for s in samples for n in s['rss_mb']}):
        ax.plot(t, [s['rss_mb'].get(name) or np.nan for s in samples], label=name)
    for a in (ax, ax_gp):
        a.axvline(warmup_s / 60.0, color='grey', ls=':', lw=1)
    ax.set_ylabel('RSS [MB]')
    ax.set_title('soak: lock-step loop, repeated servo tasks')
    ax.legend(fontsize=8)
    ax_gp.plot(t, [np.nan if s['gp_size'] is None else s['gp_size'] for s in samples], color='k')
    ax_gp.set_ylabel('gp_size')
    ax_gp.set_xlabel('simulated time [min] (dotted: end of warm-up)')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_soak(*, out: Path, sim_minutes: float, task_period_s: float = 20.0, warmup_s: float = WARMUP_S,
             kind: str = 'gpmpc', domain_id: int | None = None) -> dict:
    """Run the soak; writes out/soak.json and out/soak.png; returns the JSON's content (domain_id: see
    `run_loop`)."""
    from gpmpc_ros.commands.loop import run_loop
    from gpmpc_ros.core.controller import ControllerConfig

    if not warmup_s >= 0:
        raise ValueError(f'warmup_s: must be >= 0, got {warmup_s}')
    if not sim_minutes >= min_sim_minutes(warmup_s):  # too few samples after the warm-up: no growth to measure
        raise ValueError(f'sim_minutes: must be >= {min_sim_minutes(warmup_s):g} (warm-up {warmup_s:g} s, then '
                         f'{metrics.MIN_GROWTH_SAMPLES} samples {SAMPLE_PERIOD_S:g} s apart), got {sim_minutes}')
    if not task_period_s > 0:
        raise ValueError(f'task_period_s: must be > 0, got {task_period_s}')
    output_directory(out)
    for stale in ('soak.json', 'soak.png'):  # an earlier run's: an interrupted one writes neither
        (out / stale).unlink(missing_ok=True)
    duration_s = 60.0 * sim_minutes
    sampler = SoakSampler(duration_s=duration_s, samples_path=out / 'soak_samples.jsonl')
    start = time.monotonic()
    result = run_loop(kind=kind, duration_s=duration_s, out=out / 'loop', progress=False, hook=sampler,
                      overrides={'sim_robot_node': {'task_period': task_period_s}}, domain_id=domain_id)
    wall_s = time.monotonic() - start
    from gpmpc_ros.io.runs import load_run
    run = load_run(result.bag)
    tasks = task_outcomes(feature_t=run.feature_t, state=run.state(), task_period_s=task_period_s,
                          reached=lambda o: ControllerConfig.experiment(kind).goal_reached(np.r_[o, 0.0, 0.0]))
    report = {'kind': kind, 'sim_minutes': float(run.feature_t[-1] - run.feature_t[0]) / 60.0 if run.feature_t.size
              else 0.0, 'wall_minutes': wall_s / 60.0, 'task_period_s': task_period_s, 'warmup_s': warmup_s,
              'tasks': len(tasks), 'tasks_reached': int(sum(tasks)), 'nodes_died': result.died,
              'stalled_at_sim_s': result.stalled['servo_s'] if result.stalled else None, 'stalled': result.stalled,
              **summarise_soak(sampler.samples, warmup_s=warmup_s), 'samples': sampler.samples}
    write_json(out / 'soak.json', report)
    plot_soak(sampler.samples, out / 'soak.png', warmup_s=warmup_s)
    return report
