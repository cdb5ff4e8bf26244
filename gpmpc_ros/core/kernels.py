"""numba's `njit` for the core's kernels, once their caches are checked against all the core's sources,
and the atomic counters by which kernels on two threads share work and wait for each other's progress.

Imported by every module with kernels, so a process that uses none (perception, the gyro) loads no numba.
"""
from __future__ import annotations

import hashlib
import platform
from collections.abc import Callable
from concurrent.futures import Executor
from pathlib import Path

import numpy as np

from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.core.caching import CacheImpl
from numba.extending import intrinsic

SOURCES_STAMP = 'gpmpc_core_sources.sha256'  # in numba's cache directory: the sources its kernels were built from


def sources_digest(source_dir: Path) -> str:
    """SHA-256 over the names and contents of the `*.py` files in `source_dir`."""
    digest = hashlib.sha256()
    for path in sorted(source_dir.glob('*.py')):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def kernel_cache_dir(source_dir: Path) -> Path | None:
    """Where numba caches the kernels of `source_dir` (NUMBA_CACHE_DIR, the in-tree __pycache__ or the
    user-wide cache, as numba chooses); None when it caches nowhere."""
    for locator in CacheImpl._locator_classes:  # numba's own order of choice
        found = locator.from_function(kernel_cache_dir, str(source_dir / '__init__.py'))
        if found is not None:
            return Path(found.get_cache_path())
    return None


def drop_stale_kernel_caches(source_dir: Path, cache_dir: Path | None) -> bool:
    """Delete the cached kernels in `cache_dir` unless they were built from `source_dir` as it is now.

    numba checks a cached kernel against its own file only, so a kernel that compiled in another
    file's function kept that function's old code after an edit: with gp.py's floating-point flags
    changed, stale callers in adm.py and dmpc.py gave another Table 1 result (e_theta 0.0074 against
    0.0089 from fresh caches) for the same code. Returns whether it deleted anything.
    """
    if cache_dir is None or not cache_dir.is_dir():
        return False
    digest = sources_digest(source_dir)
    stamp = cache_dir / SOURCES_STAMP
    if stamp.is_file() and stamp.read_text().strip() == digest:
        return False
    modules = {path.stem for path in source_dir.glob('*.py')}
    stale = [path for path in cache_dir.glob('*.nb[ic]') if path.name.split('.', 1)[0] in modules]
    for path in stale:
        path.unlink(missing_ok=True)
    try:
        stamp.write_text(digest + '\n')
    except OSError:  # a read-only cache: numba will not write there either
        pass
    return bool(stale)


# Before any kernel of the package is compiled or loaded: they all take `njit` from here.
drop_stale_kernel_caches(Path(__file__).parent, kernel_cache_dir(Path(__file__).parent))


def _int64_counter(counter) -> bool:
    return isinstance(counter, types.Array) and counter.dtype == types.int64


@intrinsic
def load_acquire(typingctx, counter):
    """counter[0] of an int64 array, read atomically with acquire ordering: what another thread wrote
    before its `store_release` of this value is visible after."""
    if not _int64_counter(counter):
        return None

    def codegen(context, builder, signature, args):
        array = context.make_array(signature.args[0])(context, builder, args[0])
        return builder.load_atomic(array.data, 'acquire', 8)
    return types.int64(counter), codegen


@intrinsic
def store_release(typingctx, counter, value):
    """counter[0] = value, written atomically with release ordering (see `load_acquire`)."""
    if not (_int64_counter(counter) and isinstance(value, types.Integer)):
        return None

    def codegen(context, builder, signature, args):
        array = context.make_array(signature.args[0])(context, builder, args[0])
        builder.store_atomic(context.cast(builder, args[1], signature.args[1], types.int64), array.data,
                             'release', 8)
        return context.get_dummy_value()
    return types.void(counter, value), codegen


@intrinsic
def fetch_add(typingctx, counter, value):
    """counter[0] += value atomically (acquire and release ordering); returns the value before."""
    if not (_int64_counter(counter) and isinstance(value, types.Integer)):
        return None

    def codegen(context, builder, signature, args):
        array = context.make_array(signature.args[0])(context, builder, args[0])
        return builder.atomic_rmw('add', array.data, context.cast(builder, args[1], signature.args[1], types.int64),
                                  'acq_rel')
    return types.int64(counter, value), codegen


_sched_yield = types.ExternalFunction('sched_yield', types.intc())   # libc's, linked by name: cacheable
_SPINS = 256   # reads of the counter between yields of the core (a read and a pause: ~20-40 ns)
_MACHINE = platform.machine().lower()


@intrinsic
def _spin_hint(typingctx):
    """The CPU's spin-wait hint (x86 PAUSE, ARM YIELD; nothing elsewhere): a spinning core then takes
    fewer issue slots and no memory-order flushes from the work it waits for. Without it a thread
    waiting for a forward pass's stages slowed that pass by 13 %, with it by 4 % (stop 17)."""
    def codegen(context, builder, signature, args):
        module = builder.module
        if _MACHINE in ('x86_64', 'amd64'):
            pause = cgutils.get_or_insert_function(module, ir.FunctionType(ir.VoidType(), []), 'llvm.x86.sse2.pause')
            builder.call(pause, [])
        elif _MACHINE in ('aarch64', 'arm64'):
            hint = cgutils.get_or_insert_function(module, ir.FunctionType(ir.VoidType(), [ir.IntType(32)]),
                                                  'llvm.aarch64.hint')
            builder.call(hint, [ir.Constant(ir.IntType(32), 1)])   # YIELD
        return context.get_dummy_value()
    return types.void(), codegen


@njit(cache=True, nogil=True)
def publish(counter: np.ndarray, value: int) -> None:
    """`store_release` for Python callers."""
    store_release(counter, value)


@njit(cache=True, nogil=True)
def spin(spins: int) -> int:
    """One turn of a spin-wait, the `spins`-th: the CPU's hint, and the core yielded every `_SPINS`
    turns to any thread that wants it. Returns spins + 1."""
    _spin_hint()
    if (spins + 1) % _SPINS == 0:
        _sched_yield()
    return spins + 1


@njit(cache=True, nogil=True)
def wait_for(counter: np.ndarray, needed: int) -> int:
    """Wait until counter[0] >= needed or < 0, and return it. Spins (a waiting thread is awake when the
    value comes, unlike one woken by the OS; see `spin`)."""
    spins = 0
    value = load_acquire(counter)
    while 0 <= value < needed:
        spins = spin(spins)
        value = load_acquire(counter)
    return value


class AwakeCall:
    """fn(*args) run on `pool`, whose caller waits for it awake: `result` spins on a counter
    (`wait_for`) instead of sleeping on a future, which the OS woke ~0.1 ms late on this VM (480
    such waits took 0.23 ms of each control step)."""

    def __init__(self, pool: Executor, fn: Callable, *args) -> None:
        self._done = np.zeros(1, dtype=np.int64)
        self._outcome: list = []          # [(True, value)] or [(False, exception)], then _done[0] = 1
        pool.submit(self._run, fn, args)

    def _run(self, fn: Callable, args: tuple) -> None:
        try:
            self._outcome.append((True, fn(*args)))
        except BaseException as error:   # noqa: BLE001 - handed to the caller, raised there
            self._outcome.append((False, error))
        finally:
            publish(self._done, 1)

    def join(self) -> None:
        """Wait until the call has ended, however it ended."""
        wait_for(self._done, 1)

    def result(self):
        """The call's value, or its exception raised here."""
        self.join()
        ok, value = self._outcome[0]
        if not ok:
            raise value
        return value


__all__ = ['njit', 'AwakeCall', 'fetch_add', 'load_acquire', 'publish', 'spin', 'store_release', 'wait_for']
