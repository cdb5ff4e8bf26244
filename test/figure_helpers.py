"""The matplotlib figures a call saves, for tests that read what a PNG shows."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import pytest
from matplotlib.figure import Figure


def saved_figures(monkeypatch: pytest.MonkeyPatch, write: Callable[[], object]) -> dict[str, Figure]:
    """The figures `write()` saves, by file name (each is still written)."""
    saved: dict[str, Figure] = {}
    real_savefig = Figure.savefig

    def savefig(self, fname, *args, **kwargs):
        saved[Path(fname).name] = self
        return real_savefig(self, fname, *args, **kwargs)

    monkeypatch.setattr(Figure, 'savefig', savefig)
    write()
    monkeypatch.undo()
    return saved
