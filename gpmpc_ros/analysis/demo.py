"""`gpmpc mismatch --demo`: concealed-effect MCAP bags from the plant, analysed, tabulated."""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Callable

import numpy as np

from gpmpc_ros.analysis.mismatch import AnalysisOptions, analyse
from gpmpc_ros.analysis.recording import load_recording, write_recording
from gpmpc_ros.analysis.report import staged_directory, write_report
from gpmpc_ros.analysis.synthetic import effect_to_noise, judge, scenario_recording, scenarios
from gpmpc_ros.io.output import write_json

#: [s] Shortest recording the demo accepts. The analysis needs 41 usable samples of 50 Hz odometry on
#: each side of the split (`mismatch.analyse`), and skips the first 0.5 s: 6.6 s at fit_fraction 0.2,
#: 8.2 s at 0.9.
MIN_DEMO_DURATION_S = 10.0


def run_demo(out: Path, *, seeds: int, duration_s: float, options: AnalysisOptions,
             progress: Callable[[str], None]) -> dict:
    """Run every scenario over `seeds` seeds; write bags, one report per scenario, and the detection table.

    Returns the detection table (also written as `detection.json` and `detection.md`).

    Raises:
        ValueError: `seeds` < 1 or `duration_s` below `MIN_DEMO_DURATION_S` (named by their options).
    """
    if seeds < 1:
        raise ValueError(f'--seeds: must be >= 1, got {seeds}')
    if not (math.isfinite(duration_s) and duration_s >= MIN_DEMO_DURATION_S):
        raise ValueError(f'--duration: must be a finite number of seconds >= {MIN_DEMO_DURATION_S:g} (the analysis '
                         f'skips the first 0.5 s and fits on the first --fit-fraction), got {duration_s:g}')
    rows, timings = [], []
    with staged_directory(out, marker='detection.json') as tmp:
        for scenario in scenarios():
            outcomes, ratios = [], []
            for seed in range(seeds):
                bag = tmp / 'bags' / f'{scenario.name}_seed{seed}'
                bag.parent.mkdir(parents=True, exist_ok=True)
                recording = scenario_recording(scenario, seed, duration_s=duration_s)
                ratios.append(max(effect_to_noise(scenario, recording).values()))
                write_recording(bag, recording)
                start = time.perf_counter()
                result = analyse(load_recording(bag), options=options)
                timings.append(time.perf_counter() - start)
                outcomes.append(judge(scenario, result.report))
                if seed == 0:
                    report_dir = tmp / 'reports' / scenario.name
                    report_dir.mkdir(parents=True)
                    write_report(result, report_dir, final_dir=out / 'reports' / scenario.name,
                                 source=str(out / 'bags' / bag.name))
                progress(f'{scenario.name} seed {seed}: {outcomes[-1]["found"]} ({timings[-1]:.1f} s)')
            rows.append({'scenario': scenario.name, 'concealment': scenario.concealment,
                         'expected': scenario.expected, 'seeds': seeds,
                         'effect_rms_over_noise': float(np.mean(ratios)),
                         'names_ok': sum(o['names_ok'] for o in outcomes),
                         'params_ok': sum(o['params_ok'] for o in outcomes),
                         'heldout_improved': sum(o['heldout_improved'] for o in outcomes),
                         'false_alarms': sum(o['false_alarms'] for o in outcomes),
                         'outcomes': outcomes})
        clean = [r for r in rows if not r['expected']]
        table = {'rows': rows,
                 'false_alarm_rate': sum(r['seeds'] - r['names_ok'] for r in clean) / max(sum(r['seeds'] for r in clean), 1),
                 'spurious_effects_per_recording': sum(r['false_alarms'] for r in rows) / sum(r['seeds'] for r in rows),
                 'analysis_time_s': {'median': float(np.median(timings)), 'max': float(np.max(timings)),
                                     'recording_s': duration_s}}
        (tmp / 'detection.md').write_text(detection_markdown(table))
        write_json(tmp / 'detection.json', table)
    return table


def _expected_text(expected: list[dict]) -> str:
    if not expected:
        return '—'
    return ', '.join(f'{e["name"]} ({e["channel"]}, ' + ', '.join(f'{k}={v:g}' for k, v in e['params'].items()) + ')'
                     for e in expected)


def detection_markdown(table: dict) -> str:
    """The detection table as markdown."""
    lines = ['| scenario | hidden effect | concealment | effect RMS / noise | right names | params within 25 % '
             '| held-out RMSE improved | spurious effects |', '|---|---|---|---|---|---|---|---|']
    for r in table['rows']:
        n = r['seeds']
        lines.append(f'| {r["scenario"]} | {_expected_text(r["expected"])} | {r["concealment"]} | '
                     f'{r["effect_rms_over_noise"]:.2f} | '
                     f'{r["names_ok"]}/{n} | {r["params_ok"]}/{n} | {r["heldout_improved"]}/{n} | {r["false_alarms"]} |')
    t = table['analysis_time_s']
    lines += ['', f'False-alarm rate on effect-free recordings: {100 * table["false_alarm_rate"]:.0f} %; '
              f'spurious effects per recording over all scenarios: {table["spurious_effects_per_recording"]:.2f}. '
              f'Analysis of a {t["recording_s"]:.0f} s bag (read + analyse): median {t["median"]:.1f} s, '
              f'max {t["max"]:.1f} s.', '']
    return '\n'.join(lines)
