"""Strict table parsing: every malformed-file mode raises DataFormatError naming file and line."""

import gzip

import numpy as np
import pytest

from msjax.data._text import DataFormatError, check_increasing, read_table


def _write(tmp_path, text, name="t.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("text", "line", "fragment"),
    [
        ("# h\n1,2,3\n4,5\n", 3, "truncated"),  # truncated last row
        ("1,2,3\n4,5,6,7\n", 2, "expected 3 columns, got 4"),  # extra column
        ("1,2\n", 1, "expected 3 columns"),  # first row already wrong
        ("1,2,3\n\n4,x,6\n", 3, "non-numeric"),
        ("1,2,3\n4,,6\n", 2, "empty field"),
        ("1,2,3\n4,nan,6\n", 2, "non-finite"),
        ("1,2,3\n1.5,2,3\n", 2, "must be an integer"),  # ns column must be an integer
    ],
)
def test_malformed_rows(tmp_path, text, line, fragment):
    path = _write(tmp_path, text)
    with pytest.raises(DataFormatError, match=rf"t\.csv:{line}: .*{fragment}"):
        read_table(path, columns=3, delimiter=",", int_columns=(0,))


@pytest.mark.parametrize(("times", "kind"), [([1, 3, 2], "decreasing"), ([1, 2, 2], "duplicated")])
def test_non_monotonic_times(tmp_path, times, kind):
    path = _write(tmp_path, "# c\n" + "".join(f"{t} 0\n" for t in times))
    table = read_table(path, columns=2)
    with pytest.raises(DataFormatError, match=rf"t\.csv:4: {kind} timestamp"):
        check_increasing(path, table.values[:, 0], table.lines)


@pytest.mark.parametrize("dtype", [np.int64, np.float64])
def test_non_monotonic_message_shows_plain_numbers(tmp_path, dtype):
    # The message shows the values as a user wrote them, not numpy reprs (`np.int64(5)`).
    times = np.array([1403715273262142976, 1403715273262142000], dtype)
    with pytest.raises(DataFormatError) as info:
        check_increasing(tmp_path / "t.csv", times, np.array([2, 3]))
    message = str(info.value)
    assert "np." not in message and f"{times[1].item()!r} after {times[0].item()!r}" in message


def test_comments_blank_lines_gzip_and_exact_values(tmp_path):
    text = "# header\n\n1403715273262142976, 0.1 ,-2.5e-3\n  # indented comment\n7,1e300,3\n"
    path = tmp_path / "t.csv.gz"
    with gzip.open(path, "wt") as f:
        f.write(text)
    table = read_table(path, columns=3, delimiter=",", int_columns=(0,))
    assert table.integers[:, 0].tolist() == [1403715273262142976, 7]  # exact int64, no float
    np.testing.assert_array_equal(table.values[:, 1:], [[0.1, -2.5e-3], [1e300, 3.0]])
    np.testing.assert_array_equal(table.lines, [3, 5])


def test_header_required(tmp_path):
    path = _write(tmp_path, "Time X\n1 2\n")
    assert read_table(path, columns=2, header=("Time", "X")).values.shape == (1, 2)
    with pytest.raises(DataFormatError, match=r"t\.csv:1: expected header"):
        read_table(path, columns=2, header=("Time", "Y"))


def test_missing_file_names_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        read_table(tmp_path / "nope.csv", columns=1)
