"""`gpmpc paper`: the paper's Table 1 study, its table beside the paper's numbers, and figures."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from gpmpc_ros.analysis.paper_study import format_table, run_study
from gpmpc_ros.core.plant import PlantConfig
from gpmpc_ros.io.config import load_yaml


def add_parser(parser: argparse.ArgumentParser) -> None:
    """Options of `gpmpc paper`."""
    parser.add_argument('--out', type=Path, default=Path('results/paper'), help='output directory')
    parser.add_argument('--seeds', type=int, default=1, help='runs per controller: plant seed k, started 1e-6·k from o_0 in x_i (the spread of a chaotic loop)')
    parser.add_argument('--steps', type=int, default=400, help='samples per run (T = 0.05 s)')
    parser.add_argument('--plant', type=Path, help='plant configuration YAML instead of Table 1 (eq. 64)')
    parser.add_argument('--set', action='append', default=[], metavar='NAME=VALUE',
                        help='override a controller parameter (YAML value), e.g. --set propagation=complete')


def run(args: argparse.Namespace) -> int:
    """Run the study, print the table, write results.json and the figures."""
    from gpmpc_ros.analysis.paper_figures import write_all

    if args.seeds < 1:
        raise ValueError(f'--seeds: must be >= 1, got {args.seeds}')
    plant = PlantConfig.from_dict(load_yaml(args.plant)) if args.plant else PlantConfig.table1()
    overrides = dict(_parse_override(item) for item in args.set)
    results, runs = run_study(steps=args.steps, seeds=args.seeds, plant_config=plant, overrides=overrides)
    args.out.mkdir(parents=True, exist_ok=True)
    results['overrides'] = overrides
    (args.out / 'results.json').write_text(json.dumps(results, indent=2))
    figures = write_all({kind: rs[0] for kind, rs in runs.items()}, args.out)
    print(format_table(results))
    print(f'wrote {args.out / "results.json"} and {", ".join(str(p) for p in figures)}')
    return 0


def _parse_override(item: str) -> tuple[str, object]:
    import yaml

    name, sep, value = item.partition('=')
    if not sep or not name:
        raise ValueError(f'--set: expected NAME=VALUE, got {item!r}')
    return name, yaml.safe_load(value)
