"""`import gpmpc_ros`: BLAS runs one thread, and a too-late import says so."""
import os
import subprocess
import sys

import pytest

BLAS_VARS = ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS')


def _import(code: str, **env: str) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k not in BLAS_VARS}
    return subprocess.run([sys.executable, '-c', code], env={**clean, **env}, capture_output=True, text=True,
                          check=True)


def test_importing_the_package_first_sets_one_blas_thread_silently():
    done = _import('import gpmpc_ros, os, numpy; print(os.environ["OPENBLAS_NUM_THREADS"])')
    assert done.stdout.strip() == '1'
    assert 'RuntimeWarning' not in done.stderr


@pytest.mark.parametrize('env, warned', [({}, True), ({'OPENBLAS_NUM_THREADS': '2'}, False)])
def test_importing_it_after_numpy_warns_unless_the_threads_were_chosen(env, warned):
    done = _import('import numpy, gpmpc_ros', **env)
    assert ('imported after numpy' in done.stderr) == warned, done.stderr
