"""`gpmpc stress`: fault, soak and two-host measurements of the sim loop (docs/reliability.md).

Items: cuts (input loss -> stop latency), kills (SIGKILL and restart of each node, GP file),
soak (memory over many simulated minutes), two-hosts (controller across a veth link; root).
Each writes OUT/ITEM.json (and figures); a summary goes to stdout, progress to stderr.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from gpmpc_ros.cli import check_option
from gpmpc_ros.io.output import json_text, output_directory

ITEMS = ('cuts', 'kills', 'soak', 'two-hosts')


def _item(name: str) -> str:
    """An item name, checked (argparse `choices` rejects an empty `nargs='*'`)."""
    if name not in ITEMS:
        raise argparse.ArgumentTypeError(f'invalid item {name!r} (choose from {", ".join(ITEMS)})')
    return name


def add_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of `gpmpc stress`."""
    parser.add_argument('items', nargs='*', type=_item, metavar='ITEM',
                        help=f'any of {", ".join(ITEMS)} (default: all)')
    parser.add_argument('--out', type=Path, default=Path('stress_out'), metavar='DIR', help='default ./stress_out')
    parser.add_argument('--kind', choices=('gpmpc', 'tmpc', 'qgpmpc'), default='gpmpc')
    parser.add_argument('--cuts', type=int, default=20, metavar='N', help='cuts per input stream (default 20)')
    parser.add_argument('--timeout', type=float, default=0.15, metavar='S',
                        help='controller input timeout for cuts and kills [s] (default 0.15)')
    parser.add_argument('--soak-minutes', type=float, default=30.0, metavar='M',
                        help='simulated minutes, more than the 2 min warm-up (default 30)')
    parser.add_argument('--task-period', type=float, default=30.0, metavar='S',
                        help='soak: a new servo task every S simulated seconds (default 30)')
    parser.add_argument('--duration', type=float, default=90.0, metavar='S',
                        help='two-hosts: wall-time limit of the run [s] (default 90)')
    parser.add_argument('--domain-id', type=int, default=None, metavar='N',
                        help='ROS_DOMAIN_ID of the cuts, kills and soak loops, 0..232 (default: derived from the '
                             'pid, as gpmpc loop; two-hosts runs in network namespaces of its own)')


def run(args: argparse.Namespace) -> int:
    """0 when every item run met its target, 1 otherwise."""
    from gpmpc_ros.commands.loop import MAX_DOMAIN_ID
    from gpmpc_ros.stress.faults import run_faults
    from gpmpc_ros.stress.soak import WARMUP_S, run_soak
    from gpmpc_ros.stress.two_hosts import run_two_hosts

    check_option('--cuts', args.cuts, at_least=1)
    check_option('--timeout', args.timeout, above=0)
    check_option('--soak-minutes', args.soak_minutes, above=WARMUP_S / 60.0)
    check_option('--task-period', args.task_period, above=0)
    check_option('--duration', args.duration, above=0)
    if args.domain_id is not None:
        check_option('--domain-id', args.domain_id, at_least=0, at_most=MAX_DOMAIN_ID)
    output_directory(args.out)
    verdicts = {}
    for item in args.items or ITEMS:
        if item in ('cuts', 'kills'):
            r = run_faults(out=args.out, item=item, cuts=args.cuts, timeout_s=args.timeout, kind=args.kind,
                           domain_id=args.domain_id)
            ok = r['meets_target'] and all(s['resumed'] == s['moving_at_cut'] for s in r['per_stream'].values()) \
                if item == 'cuts' else r['all_resumed'] and r['converged_after_faults']
            verdicts[item] = {'ok': ok, **({'all': r['all']} if item == 'cuts' else {'gp_size': r['gp_size']})}
        elif item == 'soak':
            r = run_soak(out=args.out / 'soak', sim_minutes=args.soak_minutes, task_period_s=args.task_period,
                         kind=args.kind, domain_id=args.domain_id)
            verdicts[item] = {'ok': r['growth_ok'] and bool(r['gp_size']['bounded']),
                              'max_growth_mb': r['max_growth_mb'], 'wall_minutes': r['wall_minutes']}
        else:
            r = run_two_hosts(out=args.out, duration_s=args.duration)
            verdicts[item] = {'ok': bool(r['converged']), 'image_to_twist_ms': r['image_to_twist_ms']}
    print(json_text(verdicts))
    return 0 if all(v['ok'] for v in verdicts.values()) else 1
