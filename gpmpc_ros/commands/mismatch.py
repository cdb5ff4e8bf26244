"""`gpmpc mismatch BAG` and `gpmpc mismatch --demo`: the sim-versus-real mismatch analyser."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from gpmpc_ros.analysis.demo import MIN_DEMO_DURATION_S, detection_markdown, run_demo
from gpmpc_ros.analysis.mismatch import REFERENCES, AnalysisOptions, analyse
from gpmpc_ros.analysis.recording import TopicNames, load_recording
from gpmpc_ros.analysis.report import staged_directory, write_report
from gpmpc_ros.cli import stop_on_sigterm
from gpmpc_ros.core.plant import PlantConfig
from gpmpc_ros.io.config import load_yaml, naming
from gpmpc_ros.io.output import json_text


#: AnalysisOptions fields set from the command line, and the option that sets each (named in its errors).
OPTIONS = {name: '--' + name.replace('_', '-')
           for name in ('reference', 'dt', 'fit_fraction', 'bic_threshold', 'max_effects')}
DEMO_SEEDS = 5
DEMO_DURATION_S = 60.0  # [s]


def add_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of `gpmpc mismatch`."""
    parser.add_argument('bag', nargs='?', help='ROS 2 bag (directory, .mcap, .db3) or ROS 1 .bag')
    parser.add_argument('--sim', metavar='CONFIG', help='reference plant configuration (YAML); default: nominal model')
    parser.add_argument('--out', default='mismatch_report',
                        help='output directory (created if needed); once the output is complete its entries of '
                             'the same names are replaced, report.json (--demo: detection.json) last; anything '
                             'else in it is kept')
    parser.add_argument('--reference', choices=REFERENCES, default='commands',
                        help="'commands': replay /cmd_vel; 'odom-yaw-rate': odometry w drives, gyro measures")
    parser.add_argument('--cmd-topic', default='/cmd_vel',
                        help="Twist or TwistStamped commands (--reference commands only); a Twist is timed by the "
                             "bag's receive time, so with sim-time stamps elsewhere use a TwistStamped topic")
    parser.add_argument('--odom-topic', default='/odom', help='nav_msgs/Odometry (else the only Odometry topic)')
    parser.add_argument('--imu-topic', default='/imu', help='sensor_msgs/Imu (else the only Imu topic)')
    parser.add_argument('--imu-axis', default='z', choices=['x', 'y', 'z', '-x', '-y', '-z'],
                        help="IMU-frame axis pointing up (the gyro's yaw axis) when imu_link is not base-aligned")
    defaults = AnalysisOptions()
    parser.add_argument('--dt', type=float, default=defaults.dt,
                        help='step of the delay search, and the longest replay step where a slew limit feeds a lag [s]')
    parser.add_argument('--fit-fraction', type=float, default=defaults.fit_fraction,
                        help='fit on the part of the recording that holds this share of the input activity '
                             '(total variation of the commands), validate on the rest')
    parser.add_argument('--bic-threshold', type=float, default=defaults.bic_threshold,
                        help='BIC drop an effect must bring to be kept')
    parser.add_argument('--max-effects', type=int, default=defaults.max_effects)
    parser.add_argument('--demo', action='store_true',
                        help='generate concealed-effect bags with the plant, analyse them, write the detection table')
    # Defaults applied in run(): a value given with a BAG is refused, not ignored.
    parser.add_argument('--seeds', type=int, help=f'--demo: seeds per scenario (default {DEMO_SEEDS})')
    parser.add_argument('--duration', type=float,
                        help=f'--demo: recording length [s], at least {MIN_DEMO_DURATION_S:g} '
                             f'(default {DEMO_DURATION_S:g})')


def _progress(message: str) -> None:
    print(f'[mismatch] {message}', file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    """Analyse one bag, or run the demo; SIGTERM (a CI job's timeout) ends it as Ctrl-C does, its staging
    directory removed."""
    stop_on_sigterm()
    if args.demo and args.bag is not None:
        raise ValueError(f'give either a BAG or --demo, not both (got {args.bag} and --demo)')
    demo_only = [f'--{name} {value:g}' for name, value in (('seeds', args.seeds), ('duration', args.duration))
                 if value is not None]
    if demo_only and not args.demo:
        raise ValueError(f'{" and ".join(demo_only)}: only for --demo (the generated bags), not with a BAG')
    options = AnalysisOptions(**{name: getattr(args, name) for name in OPTIONS})
    options.validate(OPTIONS)
    if args.demo:
        out = Path(args.out)
        table = run_demo(out, seeds=DEMO_SEEDS if args.seeds is None else args.seeds,
                         duration_s=DEMO_DURATION_S if args.duration is None else args.duration, options=options,
                         progress=_progress)
        print(detection_markdown(table))
        print(f'wrote {out}/detection.json, detection.md, reports/ (a report per scenario, seed 0) and bags/')
        return 0
    if args.bag is None:
        raise ValueError('give a BAG to analyse, or --demo')
    base = None
    if args.sim:
        values = load_yaml(args.sim)   # names the file itself
        with naming(args.sim):
            base = PlantConfig.from_dict(values)
    start = time.perf_counter()
    topics = TopicNames(cmd=args.cmd_topic, odom=args.odom_topic, imu=args.imu_topic, imu_axis=args.imu_axis)
    out = Path(args.out)
    with staged_directory(out, marker='report.json') as tmp:
        recording = load_recording(args.bag, topics, need_cmd=args.reference == 'commands')
        _progress(f'read {args.bag}: {recording.duration:.1f} s in {time.perf_counter() - start:.2f} s; topics '
                  + ', '.join(f'{stream} {topic}' for stream, topic in recording.topics.items())
                  + f' (gyro axis {recording.imu_axis})')
        result = analyse(recording, base=base, base_source=args.sim, options=options, progress=_progress)
        report = write_report(result, tmp, final_dir=out)
    elapsed = time.perf_counter() - start
    _progress(f'wrote {out}/report.md, report.json, corrected_sim.yaml, overlay.png and residuals.png in '
              f'{elapsed:.2f} s total')
    for effect in report['effects']:
        print(effect['explanation'])
    print(json_text({name: {k: round(v, 5) for k, v in f.items()} for name, f in report['fit'].items()}, indent=None))
    return 0
