from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

import gpmpc_ros.core.kernels as kernels
from gpmpc_ros.core.kernels import SOURCES_STAMP, drop_stale_kernel_caches, kernel_cache_dir, njit, sources_digest


def _cached(cache: Path, *names: str) -> None:
    for name in names:
        (cache / name).write_bytes(b'kernel')


def test_kernels_built_from_other_sources_are_dropped(tmp_path):
    src, cache = tmp_path / 'src', tmp_path / 'cache'
    src.mkdir()
    cache.mkdir()
    (src / 'gp.py').write_text('x = 1\n')
    (src / 'adm.py').write_text('from gp import x\n')
    _cached(cache, 'adm.propagate-84.py311.nbi', 'adm.propagate-84.py311.1.nbc', 'other.f-1.py311.nbi')
    assert drop_stale_kernel_caches(src, cache)         # no stamp: built from unknown sources
    assert sorted(p.name for p in cache.iterdir()) == sorted(['other.f-1.py311.nbi', SOURCES_STAMP])
    _cached(cache, 'adm.propagate-84.py311.nbi')
    assert not drop_stale_kernel_caches(src, cache)     # same sources: kept
    assert (cache / 'adm.propagate-84.py311.nbi').exists()
    (src / 'gp.py').write_text('x = 2\n')               # another file than the kernel's own
    assert drop_stale_kernel_caches(src, cache)
    assert not (cache / 'adm.propagate-84.py311.nbi').exists()
    assert (cache / SOURCES_STAMP).read_text().strip() == sources_digest(src)


def test_no_cache_directory_is_nothing_to_do(tmp_path):
    assert not drop_stale_kernel_caches(tmp_path, None)
    assert not drop_stale_kernel_caches(tmp_path, tmp_path / 'missing')


def test_the_kernel_cache_is_stamped_when_kernels_load():
    source_dir = Path(kernels.__file__).parent
    cache = kernel_cache_dir(source_dir)
    assert cache is not None and cache.is_dir()
    assert (cache / SOURCES_STAMP).read_text().strip() == sources_digest(source_dir)


@njit(nogil=True)
def _produce(values, counter, abort_after):
    for t in range(values.shape[0]):
        if t == abort_after:
            kernels.store_release(counter, -t - 1)
            return
        values[t] = 3.0 * t + 1.0
        kernels.store_release(counter, t + 1)


@njit(nogil=True)
def _consume(values, counter, out):
    for t in range(values.shape[0]):
        got = kernels.wait_for(counter, t + 1)
        if got < 0 and -got - 1 <= t:
            return t
        out[t] = values[t]
    return values.shape[0]


@pytest.mark.parametrize('abort_after', [-1, 0, 37])
def test_a_kernel_on_another_thread_reads_what_the_counter_says_is_written(abort_after):
    n = 200
    for _ in range(20):
        values, out, counter = np.zeros(n), np.full(n, np.nan), np.zeros(1, dtype=np.int64)
        with ThreadPoolExecutor(1) as pool:
            consumer = pool.submit(_consume, values, counter, out)
            _produce(values, counter, abort_after)
            stopped = consumer.result(timeout=10)
        complete = n if abort_after < 0 else abort_after
        assert stopped == complete                          # it stops where the producer did
        np.testing.assert_array_equal(out[:complete], 3.0 * np.arange(complete) + 1.0)
        assert np.isnan(out[complete:]).all()


@njit(nogil=True)
def _count(counter, times):
    for _ in range(times):
        kernels.fetch_add(counter, 1)


def test_fetch_add_from_two_threads_loses_no_increment():
    counter = np.zeros(1, dtype=np.int64)
    with ThreadPoolExecutor(1) as pool:
        other = pool.submit(_count, counter, 200_000)
        _count(counter, 200_000)
        other.result(timeout=30)
    assert counter[0] == 400_000
    assert _fetch_add(counter, -5) == 400_000 and counter[0] == 399_995


@njit
def _fetch_add(counter, value):
    return kernels.fetch_add(counter, value)


def test_an_awake_call_returns_its_value_or_raises_its_exception():
    with ThreadPoolExecutor(1) as pool:
        assert kernels.AwakeCall(pool, lambda a, b: a + b, 2, 3).result() == 5
        failing = kernels.AwakeCall(pool, lambda: 1 / 0)
        failing.join()                      # waits without raising
        with pytest.raises(ZeroDivisionError):
            failing.result()
