"""gpmpc stress kills, shortened: SIGKILL of perception stops the base and the loop resumes; the learned
GP survives a controller restart with gp_file and starts fresh without."""
from gpmpc_ros.stress.faults import run_faults


def test_kill_restart_and_gp_file(tmp_path):
    r = run_faults(out=tmp_path, item='kills', kills=('perception_node',), converge_limit_s=0.0)
    assert r['nodes_died'] == []
    perception = r['kills'][0]
    assert perception['node'] == 'perception_node' and perception['latency_s'] is not None, perception
    assert r['all_resumed'], [{k: e.get(k) for k in ('node', 'signal', 'resumed_after_s', 'retry')} for e in r['kills']]
    kept, fresh = r['gp_size']['kept'], r['gp_size']['fresh']
    assert kept['before'] > 1 and kept['after'] >= kept['before'], kept
    # 'after' is read from the first diagnostics after the restart (1 s period): a fresh GP holds only the
    # points of those first steps, a kept one the loaded set plus them.
    assert fresh['after'] < fresh['before'] and fresh['after'] < kept['after'], (fresh, kept)
