"""Writing a mismatch result: report.json, report.md, corrected_sim.yaml and PNG figures.

Everything is written into a hidden staging directory inside the destination and moved into place
at the end, the completion marker (report.json) last, so an interrupted run never leaves a report
that looks complete; whatever else the destination holds is left alone.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402

from gpmpc_ros.analysis.mismatch import MismatchResult  # noqa: E402
from gpmpc_ros.io.output import output_directory, write_json  # noqa: E402

UNITS = {'linear': 'v [m/s]', 'angular': 'w [rad/s]', 'gyro': 'gyro [rad/s]'}


class staged_directory:
    """Context manager yielding a staging directory whose entries are moved into `final` on success.

    `final` is created (or validated) on entry, so an unusable destination fails before the work.
    On success each staged entry replaces the entry of the same name in `final`, `marker` last
    (after the old marker is removed: a half-moved output must not look complete); nothing else in
    `final` is touched. On failure only the staging directory is removed, and the directories this
    created, if they are still empty.
    """

    def __init__(self, final: str | Path, *, marker: str) -> None:
        self.final = Path(final)
        self.marker = marker

    def __enter__(self) -> Path:
        self.created = [p for p in (self.final, *self.final.parents) if not p.exists()]
        output_directory(self.final)
        self.tmp = Path(tempfile.mkdtemp(prefix='.staging-', dir=self.final))
        return self.tmp

    def __exit__(self, exc_type, exc, tb) -> None:
        done = False
        try:
            if exc_type is None:
                self._publish()
                done = True
        finally:
            shutil.rmtree(self.tmp, ignore_errors=True)
            if not done:
                for directory in self.created:  # deepest first; rmdir refuses one that is not empty
                    with contextlib.suppress(OSError):
                        directory.rmdir()

    def _publish(self) -> None:
        names = sorted(p.name for p in self.tmp.iterdir() if p.name != self.marker)
        replaced = Path(tempfile.mkdtemp(prefix='.replaced-', dir=self.tmp))  # removed with the staging dir

        def set_aside(name: str) -> None:
            target = self.final / name
            if target.exists() or target.is_symlink():
                os.replace(target, replaced / name)

        set_aside(self.marker)
        for name in [*names, self.marker]:
            set_aside(name)
            os.replace(self.tmp / name, self.final / name)


def write_report(result: MismatchResult, out: Path, *, final_dir: Path | None = None,
                 source: str | None = None) -> dict:
    """Write all outputs of `result` into the existing directory `out`; returns the report dict.

    `final_dir` is where `out` will end up (see `staged_directory`): the report names paths there; `source`
    where the recording will be, if not where it was read (the demo's staged bags).
    """
    report = dict(result.report)
    report['corrected_sim'] = str((final_dir or out) / 'corrected_sim.yaml')
    if source is not None:
        report['source'] = source
    (out / 'corrected_sim.yaml').write_text(yaml.safe_dump(result.config_after.to_dict(), sort_keys=False))
    _plot_overlay(result, out / 'overlay.png')
    _plot_residuals(result, out / 'residuals.png')
    (out / 'report.md').write_text(_markdown(report))
    write_json(out / 'report.json', report)  # last: marks the report complete
    return report


def _plot_overlay(result: MismatchResult, path: Path) -> None:
    fig, axes = plt.subplots(len(result.channels), 1, figsize=(11, 2.8 * len(result.channels)), sharex=True,
                             squeeze=False)
    for ax, c in zip(axes[:, 0], result.channels):
        ax.plot(c.t, c.measured, '.', ms=2, color='0.6', label='recorded')
        ax.plot(c.t, result.before[c.name], lw=1.0, color='tab:red', label='reference (before)')
        ax.plot(c.t, result.after[c.name], lw=1.0, color='tab:blue', label='corrected (after)')
        ax.axvline(result.t_split, color='k', ls='--', lw=0.8)
        ax.set_ylabel(UNITS[c.name])
    _legend_beside(axes, 'recording vs simulator; dashed: fit | held-out split')
    axes[-1, 0].set_xlabel('t [s]')
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches='tight')
    plt.close(fig)


def _legend_beside(axes: np.ndarray, title: str) -> None:
    """The title over the first panel, and one legend of every panel's artists to the right of it: inside a
    panel it hid the held-out residuals, and a panel's own artists (bumps) were missing from the first's."""
    found: dict[str, object] = {}
    for ax in axes[:, 0]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            found.setdefault(label, handle)
    axes[0, 0].legend(list(found.values()), list(found), loc='upper left', bbox_to_anchor=(1.01, 1.0), fontsize=8)
    axes[0, 0].set_title(title)


def _plot_residuals(result: MismatchResult, path: Path) -> None:
    fig, axes = plt.subplots(len(result.channels), 1, figsize=(11, 2.8 * len(result.channels)), sharex=True,
                             squeeze=False)
    for ax, c in zip(axes[:, 0], result.channels):
        ax.plot(c.t, c.measured - result.before[c.name], lw=0.6, color='tab:red', label='before')
        ax.plot(c.t, c.measured - result.after[c.name], lw=0.6, color='tab:blue', label='after')
        ax.axhspan(-2 * c.noise, 2 * c.noise, color='0.85', label='±2σ noise floor')
        for w in result.report['located']:
            if w['channel'] == c.name:
                ax.axvspan(w['t_start'], w['t_end'], color='gold', alpha=0.3)
        bumps = ~c.usable & (c.t >= 0.5)
        if np.any(bumps):
            ax.plot(c.t[bumps], np.zeros(bumps.sum()), 'kx', ms=4, label='bump (masked)')
        ax.axvline(result.t_split, color='k', ls='--', lw=0.8)
        ax.set_ylabel('residual ' + UNITS[c.name])
    _legend_beside(axes, 'residuals; shaded: located windows (significant vs the noise floor)')
    axes[-1, 0].set_xlabel('t [s]')
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches='tight')
    plt.close(fig)


def _sim_words(report: dict) -> str:
    """The reference simulator: its file and what it sets apart from the nominal model."""
    changes = '; '.join(f'{section} {values}' for section, values in report['sim_changes'].items())
    source = f'`{report["sim"]}`' if report['sim'] else 'the nominal model'
    return f'{source} ({changes})' if changes else source


def _markdown(report: dict) -> str:
    lines = [f'# Mismatch report: {report["source"]}', '',
             f'Reference: `{report["reference"]}`; {report["duration_s"]:.1f} s, fitted on t < '
             f'{report["split_time_s"]:.1f} s, validated on the rest. '
             f'Mismatch found: **{"yes" if report["mismatch_found"] else "no"}**.', '',
             'Topics: ' + ', '.join(f'{stream} `{topic}`' for stream, topic in report['topics'].items()) + '. '
             f'Reference simulator: {_sim_words(report)}.', '']
    if report['warnings']:
        lines += ['## Warnings', ''] + [f'- {w}' for w in report['warnings']] + ['']
    lines += ['## Effects', '']
    if not report['effects']:
        lines.append('No candidate effect paid for itself (BIC and held-out deviance).')
    for e in report['effects']:
        ev = e['evidence']
        stat = '' if ev.get('delta_bic') is None else f' (ΔBIC {ev["delta_bic"]:.1f}, p = {ev["p_value"]:.2g})'
        if e['name'] == 'bumps':
            lines.append(f'- **bumps** ({e["channel"]}): {e["explanation"]}')
        else:
            rival = ev.get('runner_up')
            behind = '' if rival is None else (f'; runner-up {rival["name"]} ({rival["channel"]}), ΔBIC '
                                                f'{rival["delta_bic_behind"]:.1f} behind')
            lines.append(f'- **{e["name"]}** ({e["channel"]}, {e["params"]}): {e["explanation"]}{stat}{behind}')
    leads = {ch: d['timing_lead'] for ch, d in report['diagnostics'].items() if d['timing_lead']['lead_s'] is not None}
    if leads:
        lines += ['', '## Timing', '']
        for ch, lead in leads.items():
            lines.append(f'- **{ch}** leads its input by {lead["lead_s"]:.2f} s: shifted by that, its residual RMSE '
                         f'falls from {lead["rmse_no_shift"]:.4g} to {lead["rmse_best_shift"]:.4g} (ΔBIC '
                         f'{lead["delta_bic"]:.1f}). No candidate effect can put a measurement ahead of its input '
                         '(delays are ≥ 0): the streams\' stamps are offset (the input stamped late or the '
                         'measurement early). Correct the stamps and analyse again before trusting the effects above.')
    lines += ['', '## Fit (RMSE, bump samples excluded)', '',
              '| channel | noise floor | fitted before | fitted after | held-out before | held-out after |',
              '|---|---|---|---|---|---|']
    for ch, f in report['fit'].items():
        lines.append(f'| {ch} | {f["noise_floor"]:.4g} | {f["rmse_before"]:.4g} | {f["rmse_after"]:.4g} | '
                     f'{f["heldout_rmse_before"]:.4g} | {f["heldout_rmse_after"]:.4g} |')
    lines += ['', '## Residual after the correction', '',
              '| channel | one-step RMSE before → after | Ljung–Box p | input cross-corr p |', '|---|---|---|---|']
    for ch, d in report['diagnostics'].items():
        r = report['residual_rmse'][ch]
        lines.append(f'| {ch} | {r["one_step_before"]:.4g} → {r["one_step_after"]:.4g} | '
                     f'{d["ljung_box"]["p_value"]:.2g} (dof {d["ljung_box"]["dof"]}) | '
                     f'{d["cross_correlation_input"]["p_value"]:.2g} |')
    lines += ['', '## Located windows (before the correction)', '']
    if not report['located']:
        lines.append('None: the reference residual stays at the noise floor.')
    else:
        lines += ['| channel | t [s] | regime | χ² | p |', '|---|---|---|---|---|']
        for w in report['located'][:40]:
            lines.append(f'| {w["channel"]} | {w["t_start"]:.1f}–{w["t_end"]:.1f} | {w["regime"]} | '
                         f'{w["statistic"]:.0f} | {w["p_value"]:.2g} |')
        if len(report['located']) > 40:
            lines.append(f'\n… and {len(report["located"]) - 40} more in report.json.')
    lines += ['', '## Regimes (reference residual / noise floor)', '', '| channel | regime | share | RMS/σ | p |',
              '|---|---|---|---|---|']
    for ch, table in report['regimes'].items():
        for regime, r in table.items():
            lines.append(f'| {ch} | {regime} | {100 * r["fraction"]:.0f} % | {r["rms_over_noise"]:.2f} | '
                         f'{r["p_value"]:.2g} |')
    lines += ['', f'Corrected simulator: `{report["corrected_sim"]}` (use with `--sim`).', '',
              '![overlay](overlay.png)', '', '![residuals](residuals.png)', '']
    return '\n'.join(lines)
