"""`gpmpc bench`: controller, GP, perception and loop speed, with the IPOPT reference side by side."""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from gpmpc_ros.cli import check_option
from gpmpc_ros.io.output import json_text, output_file, write_json

REFERENCE_RESTART = 210   # [step] the Table 1 loop starts again from o_0 here, its GP full (200 points)
REFERENCE_SKIP = 215      # [step] first state solved by IPOPT: 0.25 s into that second approach
REFERENCE_PERIOD = 5      # [step] between recorded states, over all starts together


def add_parser(parser: argparse.ArgumentParser) -> None:
    """Options of `gpmpc bench`."""
    parser.add_argument('--out', type=Path, default=Path('results/bench.json'), help='JSON file (a PNG beside it)')
    parser.add_argument('--only', choices=SECTIONS, action='append', help='run only these sections (repeatable)')
    parser.add_argument('--steps', type=int, default=300, help='timed controller steps per controller')
    parser.add_argument('--reference-states', type=int, default=20, help='recorded states solved by IPOPT')
    parser.add_argument('--reference-starts', type=int, default=4,
                        help='Table 1 starts (1e-6 apart) the recorded states are spread over')
    parser.add_argument('--loop-seconds', type=float, default=20.0, help='real-time sim loop for image_to_twist')


def _progress(message: str) -> None:
    print(f'[bench] {message}', file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    """Run the selected sections and write the JSON and a PNG summary.

    A section that fails (a node of the loop died, CasADi missing) or is interrupted is named in
    `failed_sections`; what the others measured is written all the same, and the exit code is 1
    (130 after Ctrl-C).
    """
    sections = args.only or list(SECTIONS)
    check_option('--steps', args.steps, at_least=1)
    check_option('--reference-states', args.reference_states, at_least=1)
    if not 1 <= args.reference_starts <= args.reference_states:
        raise ValueError(f'--reference-starts: need 1 <= starts <= --reference-states ({args.reference_states}), '
                         f'got {args.reference_starts}')
    check_option('--loop-seconds', args.loop_seconds, above=0)
    if args.out.suffix == '.png':
        raise ValueError(f'--out: {args.out}: the PNG is written beside the JSON, with the suffix .png; '
                         'name the JSON file')
    out = output_file(args.out)
    result: dict = {}
    failed: dict[str, str] = {}
    for name in SECTIONS:
        if name not in sections:
            continue
        try:
            result.update(_SECTION_RUNS[name](args))
        except (RuntimeError, ImportError) as exc:  # the sections already measured are kept
            failed[name] = str(exc)
            _progress(f'{name}: failed: {exc}')
        except KeyboardInterrupt:
            failed[name] = 'interrupted'
            break
    if failed:
        result['failed_sections'] = failed
    write_json(out, result)
    _plot(result, out.with_suffix('.png'))
    print(json_text(result))
    if failed:
        print(f'gpmpc bench: error: {"; ".join(f"{n}: {why}" for n, why in failed.items())} '
              f'(what was measured is in {out})', file=sys.stderr)
        return 130 if 'interrupted' in failed.values() else 1
    return 0


def _controller(args: argparse.Namespace) -> dict:
    from gpmpc_ros.analysis.benchmarks import controller_timing, gp_refit_timing

    step_ms, gp_ms = {}, {}
    for kind in ('gpmpc', 'tmpc'):
        gp = 'with the GP at its full budget' if kind == 'gpmpc' else '(nominal model, no GP)'
        _progress(f'{kind}: {args.steps} steps {gp}')
        timing = controller_timing(kind=kind, steps=args.steps)
        step_ms[kind] = timing['solve_ms']
        if kind == 'gpmpc':
            gp_ms = {'add': timing['gp_add_ms'], 'gp_size': timing['gp_size']}
            if 'gp_add_and_refit_ms' in timing:   # steps whose update refitted inline: none in a short run
                gp_ms['add_and_refit'] = timing['gp_add_and_refit_ms']
    _progress('GP hyperparameter refit at 200 points')
    gp_ms['refit'] = gp_refit_timing()
    return {'controller_step_ms': step_ms, 'gp_update_ms': gp_ms}


def _reference(args: argparse.Namespace) -> dict:
    try:
        from gpmpc_ros.bench.reference import compare, record_transients
    except ModuleNotFoundError as exc:
        if exc.name != 'casadi':
            raise
        raise RuntimeError("the IPOPT reference needs CasADi, a bench extra: pip install -e '.[bench]'") from None

    _progress(f'recording {args.reference_states} closed-loop states from {args.reference_starts} starts for IPOPT')
    # The Table 1 loop is at rest by the time the GP is full (step ~200): start it again from o_0
    # at step 210, GP kept, and take states of that second approach, where the solver has work:
    # whatever the number of starts, each start's states span the same 5 * count steps of it.
    states = record_transients(count=args.reference_states, starts=args.reference_starts,
                               restart_at=REFERENCE_RESTART, skip=REFERENCE_SKIP,
                               every=REFERENCE_PERIOD * args.reference_starts)
    _progress('solving them with iLQR and with CasADi/IPOPT')
    ref = compare(states, progress=_progress)
    ref['speedup_median'] = ref['step_ms']['median'] / ref['ilqr_step_ms']['median']
    return {'reference_solver': ref}


def _perception(args: argparse.Namespace) -> dict:
    from gpmpc_ros.analysis.benchmarks import benchmark_perception

    _progress('perception on rendered 640x480 frames')
    return {'perception_ms': benchmark_perception()}


def _loop(args: argparse.Namespace) -> dict:
    from gpmpc_ros.commands.loop import measure_image_to_twist

    _progress(f'real-time sim loop, {args.loop_seconds:.0f} s, for image_to_twist')
    return {'image_to_twist_ms': measure_image_to_twist(duration_s=args.loop_seconds)}


_SECTION_RUNS = {'controller': _controller, 'reference': _reference, 'perception': _perception, 'loop': _loop}
SECTIONS = tuple(_SECTION_RUNS)  # in the order they run


#: The GP update times of `gp_update_ms` drawn, and their bars' names.
GP_BARS = {'add': 'GP add', 'add_and_refit': 'GP add + inline refit', 'refit': 'GP refit, full budget'}


def _bars(result: dict) -> dict[str, dict]:
    """The timings `_plot` draws, by bar name: each with a finite median and p95 [ms]."""
    bars = {}
    for kind, t in result.get('controller_step_ms', {}).items():
        bars[f'{kind} step'] = t
    gp = result.get('gp_update_ms', {})
    bars.update({name: gp[key] for key, name in GP_BARS.items() if key in gp})
    if 'reference_solver' in result:
        bars['iLQR (ref. states)'] = result['reference_solver']['ilqr_step_ms']
        bars['IPOPT (ref. states)'] = result['reference_solver']['step_ms']
        bars['IPOPT, inputs bounded'] = result['reference_solver']['input_bounded']['step_ms']
    if 'perception_ms' in result:
        bars['perception'] = {'median': result['perception_ms']['median_ms'], 'p95': result['perception_ms']['p95_ms']}
    if 'image_to_twist_ms' in result:
        at_recorder = result['image_to_twist_ms']['at_recorder']
        bars['image→Twist (loop)'] = {'median': at_recorder['p50'], 'p95': at_recorder['p95']}
    # A section that measured nothing (e.g. a loop without a command) has None or NaN there: no bar.
    return {name: t for name, t in bars.items() if all(isinstance(t[k], (int, float)) and math.isfinite(t[k])
                                                       for k in ('median', 'p95'))}


def _plot(result: dict, path: Path) -> None:
    """The summary PNG: median and p95 of every timing measured (`_bars`), and the reference's cost ratios."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    bars = _bars(result)
    ratios = result.get('reference_solver', {}).get('cost_ratios')
    fig, axes = plt.subplots(1, 2 if ratios else 1, figsize=(14 if ratios else 8, 4), squeeze=False)
    ax = axes[0, 0]
    if bars:
        names = list(bars)
        x = range(len(names))
        ax.bar([i - 0.2 for i in x], [bars[n]['median'] for n in names], width=0.4, label='median')
        ax.bar([i + 0.2 for i in x], [bars[n]['p95'] for n in names], width=0.4, label='p95')
        ax.set_xticks(list(x), names, rotation=20, ha='right')
        ax.set_yscale('log')
        ax.set_ylabel('ms (log)')
        ax.legend()
        ax.grid(alpha=0.3, axis='y')
    else:
        ax.text(0.5, 0.5, 'no timing was measured', ha='center', va='center')
        ax.set_axis_off()
    if ratios:
        _plot_cost_ratios(axes[0, 1], result['reference_solver'])
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_cost_ratios(ax, reference: dict) -> None:
    """Per recorded state, the C = 2 iLQR's cost over IPOPT's, with the issue's 1.05 and the median."""
    from matplotlib.ticker import MaxNLocator

    ratios = reference['cost_ratios']
    ax.bar(range(len(ratios)), ratios, color='tab:gray')
    ax.axhline(1.05, color='tab:green', label='target 1.05')
    ax.axhline(reference['cost_ratio_median'], color='tab:blue', ls='--',
               label=f"median {reference['cost_ratio_median']:.2f}")
    ax.axhline(reference['cost_ratio'], color='tab:red', ls=':', label=f"mean {reference['cost_ratio']:.2f}")
    ax.set_yscale('log')
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel('recorded state')
    ax.set_ylabel('iLQR / IPOPT cost (shifted by λ log α)')
    ax.legend()
    ax.grid(alpha=0.3, axis='y')
