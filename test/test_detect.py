"""`gpmpc detect`: the upstream reference corners of real photographs, JSON and table output, bad files."""
import json
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from gpmpc_ros.cli import main
from gpmpc_ros.perception.render import PAPER_INTRINSICS, TagRenderer, tag_corners


def _apriltag_data() -> Path:
    """GPMPC_SHARED_DATA, else the shared/data folder beside the repository (as in CI)."""
    root = Path(os.environ.get('GPMPC_SHARED_DATA', Path(__file__).resolve().parents[1].parent / 'shared' / 'data'))
    folder = root / 'apriltag'
    if not any(folder.glob('*.jpg')):
        pytest.skip(f'no AprilTag photographs in {folder} (set GPMPC_SHARED_DATA to the shared data folder)')
    return folder


def _reference(path: Path) -> list[tuple[int, np.ndarray]]:
    """(id, (4, 2) corners [px]) per line `id, (x0 y0), (x1 y1), (x2 y2), (x3 y3)`."""
    tags = []
    for line in path.read_text().splitlines():
        numbers = [float(n) for n in re.findall(r'-?\d+(?:\.\d+)?', line)]
        if numbers:
            tags.append((int(numbers[0]), np.reshape(numbers[1:], (4, 2))))
    return tags


def _detect_json(capsys, *args: str) -> list[dict]:
    assert main(['detect', '--json', *args]) == 0
    return json.loads(capsys.readouterr().out)


def test_photographs_reproduce_the_upstream_corners(capsys):
    """Reference settings (quad_decimate 1, no edge refinement) are the command's defaults."""
    images = sorted(_apriltag_data().glob('*.jpg'))
    results = _detect_json(capsys, *map(str, images))
    assert [r['image'] for r in results] == list(map(str, images))
    matched, total, errors, shifts = 0, 0, [], set()
    for image, result in zip(images, results):
        found = result['detections']
        centres = np.array([d['center'] for d in found]).reshape(-1, 2)
        for tag_id, corners in _reference(image.with_suffix('.txt')):
            total += 1
            distance = np.linalg.norm(centres - corners.mean(axis=0), axis=1)
            if distance.size == 0 or distance.min() > 2.0 or found[int(distance.argmin())]['id'] != tag_id:
                continue
            detected = np.array(found[int(distance.argmin())]['corners'])
            # the starting corner could differ from upstream's: take the best cyclic shift
            per_shift = [np.max(np.abs(np.roll(detected, s, axis=0) - corners)) for s in range(4)]
            shifts.add(int(np.argmin(per_shift)))
            errors.append(min(per_shift))
            matched += 1
    assert matched >= 0.95 * total, f'{matched} of {total} reference tags found'
    assert max(errors) < 0.25  # [px]
    assert shifts == {0}  # pupil-apriltags starts at the same corner as the upstream C detector


def test_rendered_tag_json(tmp_path, capsys):
    corners = tag_corners(np.array([0.0, 0.0, 1.0]), size=0.16, facing=np.array([0.0, 0.0, -1.0]),
                          up=np.array([0.0, 1.0, 0.0]))
    path = tmp_path / 'tag.png'
    cv2.imwrite(str(path), cv2.cvtColor(TagRenderer(**PAPER_INTRINSICS, tag_id=12).render(corners),
                                        cv2.COLOR_RGB2BGR))
    [result] = _detect_json(capsys, str(path), '--family', 'tag36h11')
    [detection] = result['detections']
    assert detection['id'] == 12
    assert np.shape(detection['corners']) == (4, 2) and np.shape(detection['center']) == (2,)
    assert main(['detect', str(path)]) == 0
    table = capsys.readouterr().out
    assert f'{path}: 1 tag(s)' in table and re.search(r'^\s+12\s', table, re.MULTILINE)


@pytest.mark.parametrize('content, reason', [(None, 'No such file'), (b'', 'cannot decode'),
                                             (b'not an image', 'cannot decode')])
def test_unreadable_file_is_one_error_line_and_no_output(tmp_path, capsys, content, reason):
    """Before, exit 1 after the other images' results, which looked complete."""
    good = tmp_path / 'good.png'
    cv2.imwrite(str(good), np.full((64, 64), 255, np.uint8))
    path = tmp_path / 'broken.png'
    if content is not None:
        path.write_bytes(content)
    assert main(['detect', '--json', str(good), str(path)]) == 2
    captured = capsys.readouterr()
    [line] = captured.err.splitlines()
    assert str(path) in line and reason in line
    assert captured.out == ''


@pytest.mark.parametrize('option, value, error', [
    ('--quad-decimate', 'inf', '--quad-decimate: must be a finite number >= 1, got inf'),   # found nothing, exit 0
    ('--quad-decimate', 'nan', '--quad-decimate: must be a finite number >= 1, got nan'),   # taken as 1
    ('--quad-decimate', '0.5', '--quad-decimate: must be >= 1, got 0.5'),
    ('--nthreads', '0', '--nthreads: must be >= 1, got 0'),
])
def test_a_bad_option_is_one_error_line(tmp_path, capsys, option, value, error):
    good = tmp_path / 'good.png'
    cv2.imwrite(str(good), np.full((64, 64), 255, np.uint8))
    assert main(['detect', str(good), option, value]) == 2
    captured = capsys.readouterr()
    assert captured.err.strip() == f'gpmpc detect: error: {error}' and captured.out == ''
