"""gpmpc stress cuts, shortened: one cut per input stream in the real-time loop stops the base; servoing resumes."""
from gpmpc_ros.stress.faults import run_faults


def test_each_cut_stops_the_base_and_servoing_resumes(tmp_path):
    r = run_faults(out=tmp_path, item='cuts', cuts=1)
    assert r['nodes_died'] == []
    moving = sum(s['moving_at_cut'] for s in r['per_stream'].values())
    assert moving >= 2, r['per_stream']  # cuts of a robot at rest say nothing
    for stream, s in r['per_stream'].items():
        assert s['never_stopped'] == 0, (stream, s)
        assert s['resumed'] == s['moving_at_cut'], (stream, s)
    assert r['complete'] and r['cuts_planned'] == 3, r['cuts_planned']
    assert (tmp_path / 'cuts.json').is_file()
