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
                        help='controller input timeout for cuts and kills [s], 0.01..5 (default 0.15)')
    parser.add_argument('--soak-minutes', type=float, default=30.0, metavar='M',
                        help='simulated minutes, at least 2.5: the 2 min warm-up, then 6 memory samples 5 s apart '
                             '(default 30)')
    parser.add_argument('--task-period', type=float, default=30.0, metavar='S',
                        help='soak: a new servo task every S simulated seconds (default 30)')
    parser.add_argument('--duration', type=float, default=90.0, metavar='S',
                        help='two-hosts: wall-time limit of the run [s] (default 90)')
    parser.add_argument('--domain-id', type=int, default=None, metavar='N',
                        help='ROS_DOMAIN_ID of the cuts, kills and soak loops, 0..232 (default: derived from the '
                             'pid, as gpmpc loop; two-hosts runs in network namespaces of its own)')


def failures(item: str, r: dict) -> list[str]:
    """Why the report `r` of `item` missed its target (empty: it met it)."""
    checks = [(bool(r.get('nodes_died')), f'node(s) died: {", ".join(r.get("nodes_died") or [])}')]
    if item == 'cuts':
        checks += [(not r['complete'], f'{len(r["cuts"])} of the {r["cuts_planned"]} cuts made'),
                   (not r['meets_target'], f'a stop took more than {r["target_s"]} s, or none was measured')]
        checks += [(s['resumed'] != s['moving_at_cut'],
                    f'{stream}: servoing resumed after {s["resumed"]} of {s["moving_at_cut"]} cuts')
                   for stream, s in r['per_stream'].items()]
    elif item == 'kills':
        checks += [(not r['complete'], 'not every kill and GP check was made'),
                   (not r['all_resumed'], 'commands did not resume after every restart'),
                   (not r['converged_after_faults'], 'no convergence after the faults')]
    elif item == 'soak':
        stalled = r.get('stalled') or {}
        checks += [(bool(stalled), f'the loop stalled: {stalled.get("node")} at {stalled.get("servo_s")} s'),
                   (r['max_growth_mb'] is None, 'memory growth not measured: too few samples after the warm-up'),
                   (r['max_growth_mb'] is not None and not r['growth_ok'],
                    f'memory grew {r["max_growth_mb"]} MB after the warm-up'),
                   (not r['gp_size']['bounded'], 'gp_size not bounded')]
    else:
        checks.append((not r['converged'], 'not converged'))
    return [text for failed, text in checks if failed]


def run(args: argparse.Namespace) -> int:
    """0 when every item run met its target, 1 otherwise; SIGTERM ends the run as Ctrl-C does (exit 130,
    the interrupted item writing no report)."""
    from gpmpc_ros.cli import stop_on_sigterm
    from gpmpc_ros.commands.loop import MAX_DOMAIN_ID
    from gpmpc_ros.stress.faults import run_faults, timeout_range
    from gpmpc_ros.stress.soak import min_sim_minutes, run_soak
    from gpmpc_ros.stress.two_hosts import run_two_hosts

    stop_on_sigterm()
    low, high = timeout_range()
    check_option('--cuts', args.cuts, at_least=1)
    check_option('--timeout', args.timeout, at_least=low, at_most=high)
    check_option('--soak-minutes', args.soak_minutes, at_least=min_sim_minutes())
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
            figures = {'all': r['all']} if item == 'cuts' else {'gp_size': r['gp_size']}
        elif item == 'soak':
            r = run_soak(out=args.out / 'soak', sim_minutes=args.soak_minutes, task_period_s=args.task_period,
                         kind=args.kind, domain_id=args.domain_id)
            figures = {'max_growth_mb': r['max_growth_mb'], 'wall_minutes': r['wall_minutes']}
        else:
            r = run_two_hosts(out=args.out, duration_s=args.duration)
            figures = {'image_to_twist_ms': r['image_to_twist_ms']}
        failed = failures(item, r)
        verdicts[item] = {'ok': not failed, **({'failed': failed} if failed else {}), **figures}
    print(json_text(verdicts))
    return 0 if all(v['ok'] for v in verdicts.values()) else 1
