"""`gpmpc paper`: the paper's Table 1 study, its table beside the paper's numbers, and figures."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gpmpc_ros.analysis.paper_study import MIN_STEPS, RunFailed, check_sample_time, format_table, run_study
from gpmpc_ros.cli import check_option, stop_on_sigterm
from gpmpc_ros.core.controller import ControllerConfig
from gpmpc_ros.core.plant import PlantConfig
from gpmpc_ros.io.config import load_yaml, naming, read_yaml
from gpmpc_ros.io.output import output_directory, write_json


def add_parser(parser: argparse.ArgumentParser) -> None:
    """Options of `gpmpc paper`."""
    parser.add_argument('--out', type=Path, default=Path('results/paper'), help='output directory')
    parser.add_argument('--seeds', type=int, default=1,
                        help="runs per controller: seeds s, s+1, ... from the plant's seed s (Table 1: 0); seed k "
                             'is the plant seed k, started 1e-6·k from o_0 in x_i (the spread of a chaotic loop)')
    parser.add_argument('--steps', type=int, default=400,
                        help=f"samples per run (of the plant's T, Table 1: 0.05 s), at least {MIN_STEPS}; Fig. 5 "
                             'shows the horizons at steps 20, 60 and 102 that lie inside the run')
    parser.add_argument('--plant', type=Path,
                        help="plant configuration YAML instead of Table 1 (eq. 64); its T must be the controller's "
                             '(--set T), its seed is the first run\'s')
    parser.add_argument('--set', action='append', default=[], metavar='NAME=VALUE',
                        help='override a controller parameter (YAML value), e.g. --set propagation=complete')


def run(args: argparse.Namespace) -> int:
    """Run the study, print the table, write the figures (of every run: `paper_figures`) and results.json.

    Once the arguments are good, an earlier study's results.json, failed.json and figures are removed:
    DIR shows this study's outcome alone (nothing yet, or after Ctrl-C). A run whose controller step
    fails is one line naming the controller, seed, step and cause, and exit 1; `DIR/failed.json` then
    keeps the failure and the metrics of the runs that had ended, and nothing else is written.
    """
    from gpmpc_ros.analysis.paper_figures import FIGURES, write_all

    stop_on_sigterm()
    check_option('--seeds', args.seeds, at_least=1)
    check_option('--steps', args.steps, at_least=MIN_STEPS)
    plant = PlantConfig.table1()
    if args.plant:
        values = load_yaml(args.plant)   # names the file itself
        with naming(args.plant):
            plant = PlantConfig.from_dict(values)
    overrides = dict(_parse_override(item) for item in args.set)
    _check_overrides(overrides)
    check_sample_time(ControllerConfig.table1(**overrides), plant)  # T is every kind's
    out = output_directory(args.out)
    # an earlier study's files would pass for this one's (a complete-looking results.json beside a failure)
    for name in ('results.json', 'failed.json', *FIGURES):
        (out / name).unlink(missing_ok=True)
    try:
        results, runs = run_study(steps=args.steps, seeds=args.seeds, plant_config=plant, overrides=overrides)
    except RunFailed as exc:
        write_json(out / 'failed.json', {**exc.finished, 'overrides': overrides})
        print(f'gpmpc paper: error: {exc} (the runs that had ended: {out / "failed.json"})', file=sys.stderr)
        return 1
    results['overrides'] = overrides
    try:
        figures = write_all(runs, out)
    except BaseException:   # Ctrl-C among the figures: none of this study's stays (no results.json yet)
        for name in FIGURES:
            (out / name).unlink(missing_ok=True)
        raise
    write_json(out / 'results.json', results)  # last: marks the output complete
    print(format_table(results))
    print(f'wrote {out / "results.json"} and {", ".join(str(p) for p in figures)}')
    return 0


def _parse_override(item: str) -> tuple[str, object]:
    name, sep, value = item.partition('=')
    if not sep or not name:
        raise ValueError(f'--set: expected NAME=VALUE, got {item!r}')
    return name, read_yaml(value)


def _check_overrides(overrides: dict[str, object]) -> None:
    """Refuse, before the study, a name that is no controller parameter or a value it does not take."""
    if 'kind' in overrides:
        raise ValueError('--set kind: not settable, the study runs every kind (gpmpc, tmpc, qgpmpc)')
    try:
        ControllerConfig.from_dict(overrides)
    except ValueError as exc:
        raise ValueError(f'--set: {exc}') from None
