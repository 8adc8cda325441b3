"""The JSON-table reader nuScenes' import streams with: the rows json.load reads, for any
chunk size, and one-line errors for what is not an array of objects."""

from __future__ import annotations

import json
import tracemalloc

import pytest

from bevbuild.errors import BevbuildError
from bevbuild.importers.json_tables import table_rows


def _rows(n: int) -> list[dict]:
    return [
        {
            "token": f"{i:032x}",
            "timestamp": 1533151603547590 + i,
            "rotation": [0.70779551, -0.0064922, 0.0106462, -0.70630731 * i],
            "filename": f"samples/LIDAR_TOP/n008__LIDAR_TOP__{i}.pcd.bin",
            "note": 'ünïcode "quoted" \\ , ] }' if i % 3 == 0 else None,
            "is_key_frame": i % 2 == 0,
            "nested": {"a": [{"b": i}], "c": []},
        }
        for i in range(n)
    ]


@pytest.mark.parametrize("chunk", [1, 7, 64, 1 << 20])
@pytest.mark.parametrize("indent", [None, 2])
def test_rows_are_json_loads_rows_for_any_chunk(tmp_path, chunk, indent):
    rows = _rows(50)
    path = tmp_path / "t.json"
    path.write_text(json.dumps(rows, indent=indent, ensure_ascii=False))
    assert list(table_rows(path, chunk_bytes=chunk)) == json.loads(path.read_text())


def test_an_empty_table_and_one_with_spaces_around(tmp_path):
    path = tmp_path / "t.json"
    path.write_text(" \n[ ]\n")
    assert list(table_rows(path)) == []
    path.write_text('\n [\n{"a": 1}\n]\n ')
    assert list(table_rows(path)) == [{"a": 1}]


@pytest.mark.parametrize(
    "text, message",
    [
        ('{"a": 1}', "not a JSON table"),
        ('[{"a": 1},]', "row 1: invalid JSON"),
        ('[{"a": 1} {"b": 2}]', "row 0: expected ',' or ']'"),
        ("[1, 2]", "row 0 is int, not an object"),
        ('[{"a": 1}', "the table ends before its closing ']'"),
        ('[{"a": ', "row 0: invalid JSON"),
        ("", "not a JSON table"),
    ],
)
def test_what_is_not_a_table_of_objects_is_a_one_line_error(tmp_path, text, message):
    path = tmp_path / "t.json"
    path.write_text(text)
    with pytest.raises(BevbuildError, match=message) as err:
        list(table_rows(path, chunk_bytes=3))
    assert err.value.path == path and "\n" not in str(err.value)


def test_memory_is_that_of_a_chunk_not_of_the_table(tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps(_rows(20000)))
    size = path.stat().st_size
    tracemalloc.start()
    count = sum(1 for _ in table_rows(path, chunk_bytes=1 << 16))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert count == 20000
    assert peak < size / 10, (peak, size)
