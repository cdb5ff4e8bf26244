from pathlib import Path

import gpmpc_ros.core.kernels as kernels
from gpmpc_ros.core.kernels import SOURCES_STAMP, drop_stale_kernel_caches, kernel_cache_dir, sources_digest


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
