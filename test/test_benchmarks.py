"""The perception benchmark of `gpmpc bench` (`gpmpc_ros.analysis.benchmarks`): what it reports, not how fast."""
import pytest

from gpmpc_ros.analysis.benchmarks import benchmark_perception


def test_benchmark_reports_median_and_p95():
    report = benchmark_perception(n=5)
    assert set(report) == {'median_ms', 'p95_ms', 'found'}
    assert 0 < report['median_ms'] <= report['p95_ms']
    assert report['found'] == 1.0


def test_benchmark_rejects_no_samples():
    with pytest.raises(ValueError, match='n'):
        benchmark_perception(n=0)
