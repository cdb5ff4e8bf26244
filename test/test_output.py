"""Output paths and strict JSON (`gpmpc_ros.io.output`)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gpmpc_ros.io.output import json_text, output_directory, output_file, write_json


@pytest.mark.parametrize('value, expected', [
    (float('nan'), None),
    (math.inf, None),
    (-math.inf, None),
    (np.float64(1.5), 1.5),
    (np.array([1.0, np.nan]), [1.0, None]),
    ((np.int64(3), np.bool_(True)), [3, True]),
    ({'a': {'b': [np.float32(np.inf)]}}, {'a': {'b': [None]}}),
])
def test_json_text_is_strict_json(value, expected):
    text = json_text(value)
    assert json.loads(text, parse_constant=lambda name: pytest.fail(f'non-standard literal {name}')) == expected


def test_write_json_ends_with_a_newline(tmp_path):
    path = write_json(tmp_path / 'r.json', {'x': np.nan})
    assert path.read_text() == '{\n  "x": null\n}\n'


def test_output_directory_creates_the_path(tmp_path):
    assert output_directory(tmp_path / 'a' / 'b').is_dir()


@pytest.mark.parametrize('make', [output_directory, lambda p: output_file(p / 'r.json')])
def test_a_file_in_the_path_is_named(tmp_path, make):
    (tmp_path / 'f').write_text('')
    with pytest.raises(ValueError, match='f exists and is not a directory'):
        make(tmp_path / 'f' / 'sub')


def test_output_file_refuses_a_directory(tmp_path):
    with pytest.raises(ValueError, match='is a directory'):
        output_file(tmp_path)
