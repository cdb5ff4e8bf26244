"""The `gpmpc` command line: one subcommand per module in `gpmpc_ros.commands`."""
from __future__ import annotations

import argparse
import importlib
import math
import signal
import sys

# Each module defines `add_parser(subparsers)` and `run(args) -> int`; imported lazily so that
# `gpmpc detect` does not pay for rclpy and `gpmpc paper` does not pay for OpenCV.
COMMANDS = {
    'paper': 'the paper\'s Table 1 simulation study (GPMPC, T-MPC, Q-GPMPC)',
    'bench': 'speed benchmarks with medians and p95s',
    'loop': 'the four nodes as processes over DDS, closing the loop on the simulated robot',
    'detect': 'AprilTag detection on image files, as JSON',
    'replay': 'run a recorded bag through perception, gyro and controller without DDS',
    'mismatch': 'sim-versus-real mismatch analysis of a recording',
    'stress': 'fault, load and soak measurements of the sim loop',
}


def check_option(option: str, value: float, *, at_least: float | None = None, above: float | None = None,
                 at_most: float | None = None) -> None:
    """Refuse a numeric option that is not finite or is outside its range.

    Raises:
        ValueError: `OPTION: must be RANGE, got VALUE`, e.g. `--steps: must be >= 2, got 0` (`must be a
            finite number > 0, got inf` for NaN and infinities).
    """
    bounds = {'>=': at_least, '>': above, '<=': at_most}
    ok = math.isfinite(value) and (at_least is None or value >= at_least) and (above is None or value > above) \
        and (at_most is None or value <= at_most)
    if not ok:
        allowed = ' and '.join(f'{op} {bound:g}' for op, bound in bounds.items() if bound is not None)
        raise ValueError(f'{option}: must be a finite number {allowed}, got {value}' if not math.isfinite(value)
                         else f'{option}: must be {allowed}, got {value}')


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def stop_on_sigterm() -> None:
    """From now on SIGTERM (a CI job's timeout, `kill`) raises KeyboardInterrupt, as Ctrl-C does: a command
    cleans up and exits 130 either way."""
    signal.signal(signal.SIGTERM, _interrupt)


def build_parser() -> argparse.ArgumentParser:
    """Parser with a subparser per available command module."""
    parser = argparse.ArgumentParser(prog='gpmpc', description=__doc__)
    sub = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
    for name, help_text in COMMANDS.items():
        try:
            module = importlib.import_module(f'gpmpc_ros.commands.{name}')
        except ModuleNotFoundError as exc:
            if exc.name != f'gpmpc_ros.commands.{name}':
                raise
            continue
        cmd = sub.add_parser(name, help=help_text, description=help_text)
        module.add_parser(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `gpmpc` console script."""
    argv = sys.argv[1:] if argv is None else argv
    # Named before the parser exists: Ctrl-C often comes while build_parser imports the commands (~1.5 s).
    prog = f'gpmpc {argv[0]}' if argv and argv[0] in COMMANDS else 'gpmpc'
    try:
        args = build_parser().parse_args(argv)
        try:
            return int(args._run(args) or 0)
        except (ValueError, FileNotFoundError, OSError) as exc:
            print(f'{prog}: error: {exc}', file=sys.stderr)
            return 2
    except KeyboardInterrupt:  # Ctrl-C: one line and the shell's 128 + SIGINT, not a traceback
        print(f'{prog}: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
