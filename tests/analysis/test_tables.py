"""CSV round trips, empty cells, the incremental appender and atomic writes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bumarl.analysis.tables import (
    CsvAppender,
    RowCheck,
    atomic_open,
    format_cell,
    per_trial_mean,
    read_csv,
    read_csv_lines,
    shortened,
    write_csv,
)

COLUMNS = ["condition", "trial", "episode", "agent", "return", "steps", "utility_return"]


def test_round_trip_keeps_floats_exact_and_empty_cells(tmp_path: Path) -> None:
    values = [0.1, 1 / 3, -2.5e-300, 123456789.123456789, float(np.float32(0.7))]
    rows = [
        ["interests", 0, k, np.int64(1), v, 100, None if k == 1 else math.nan if k == 2 else v]
        for k, v in enumerate(values)
    ]
    path = write_csv(tmp_path / "episodes.csv", COLUMNS, rows)
    table = read_csv(path)
    assert list(table) == COLUMNS
    assert table["condition"].tolist() == ["interests"] * 5
    assert table["return"].dtype == np.float64
    assert table["return"].tolist() == values  # exact, not approximately equal
    np.testing.assert_array_equal(table["episode"], np.arange(5.0))
    assert np.isnan(table["utility_return"][[1, 2]]).all()
    assert path.read_text().splitlines()[2] == "interests,0,1,1,0.3333333333333333,100,"


def test_format_cell_is_compact_for_numpy_types() -> None:
    assert format_cell(np.float32(0.1)) == "0.1"  # shortest for float32, reads back exactly
    assert np.float32(float(format_cell(np.float32(0.1)))) == np.float32(0.1)
    assert format_cell(np.float64(2.0)) == "2.0"
    assert format_cell(np.array(1.5)) == "1.5"
    assert format_cell(np.int32(7)) == "7"
    assert format_cell(True) == "1"
    assert format_cell(np.float64("nan")) == ""
    assert format_cell(float("inf")) == "inf"  # left for check_results.py to flag


def test_mixed_column_stays_strings_and_all_empty_is_nan(tmp_path: Path) -> None:
    path = write_csv(tmp_path / "t.csv", ["a", "b"], [["1", None], ["x", None]])
    table = read_csv(path)
    assert table["a"].tolist() == ["1", "x"]
    assert table["b"].dtype == np.float64 and np.isnan(table["b"]).all()


def test_write_rejects_ragged_rows_and_leaves_no_temp_file(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    write_csv(path, ["a"], [[1]])
    with pytest.raises(ValueError, match="cells"):
        write_csv(path, ["a", "b"], [[1, 2], [3]])
    # The failed write neither replaced the old file nor left its temporary behind.
    assert path.read_text() == "a\n1\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv"]


def test_atomic_open_creates_parents_and_cleans_up(tmp_path: Path) -> None:
    target = tmp_path / "figures" / "x.bin"
    with atomic_open(target, "wb") as f:
        f.write(b"abc")
        assert not target.exists()  # invisible until complete
    assert target.read_bytes() == b"abc"
    assert [p.name for p in target.parent.iterdir()] == ["x.bin"]
    # Permissions follow the umask like a plain open(), not mkstemp's owner-only 0o600.
    plain = tmp_path / "plain.bin"
    plain.write_bytes(b"")
    assert target.stat().st_mode == plain.stat().st_mode


def test_read_rejects_ragged_files(tmp_path: Path) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("a,b\n1,2\n3\n")
    with pytest.raises(ValueError, match="line 3"):
        read_csv(path)


def test_read_skips_blank_lines_and_names_the_lines_of_the_file(tmp_path: Path) -> None:
    path = tmp_path / "blank.csv"
    path.write_text("\na,b\n1,2\n\n3,x\n\n")  # blank lines first, between and last
    table = read_csv(path)
    assert table["a"].tolist() == [1.0, 3.0]
    with pytest.raises(ValueError, match="line 5, column 'b'"):
        read_csv(path, text={})


def test_read_with_the_label_columns_known_names_a_bad_cell(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    labels = {"condition": ("interests", "no-interests")}
    path.write_text("condition,episode\ninterests,0\nno-interests,x\n")
    with pytest.raises(ValueError, match=r"t\.csv line 3, column 'episode': 'x' is not a number$"):
        read_csv(path, labels)
    assert read_csv(path)["episode"].tolist() == ["0", "x"]  # unchecked: as its cells say
    path.write_text("condition,episode\nbogus,0\n")
    with pytest.raises(ValueError, match=r"line 2, column 'condition': 'bogus' is not allowed"):
        read_csv(path, labels)
    table = read_csv(path, {"condition": None})  # any label
    assert table["condition"].tolist() == ["bogus"] and table["episode"].tolist() == [0.0]
    for spelled in ("nan", "NaN", "-nan"):
        path.write_text(f"condition,episode,zeta\ninterests,0,\ninterests,1,{spelled}\n")
        with pytest.raises(
            ValueError, match=rf"line 3, column 'zeta': '{spelled}' is not a number \(an empty"
        ):
            read_csv(path, labels)
        assert read_csv(path)["zeta"].shape == (2,)  # unchecked: as its cells say
    # as written; also in YAML's spelling, which config.yaml uses
    for inf, minus_inf in (("inf", "-inf"), (".inf", "-.INF")):
        path.write_text(f"condition,episode,zeta\ninterests,0,{inf}\ninterests,1,{minus_inf}\n")
        assert read_csv(path, labels)["zeta"].tolist() == [np.inf, -np.inf]


@pytest.mark.parametrize("cell", ["1_0", " 2.5", "2.5 ", "\u0663"])
def test_cells_that_float_reads_but_nothing_writes_are_not_numbers(tmp_path: Path, cell) -> None:
    """float() reads '1_0' as 10 and ' 2.5 ' as 2.5: a damaged cell read as a value."""
    path = tmp_path / "t.csv"
    path.write_text(f"condition,episode\ninterests,0\ninterests,{cell}\n")
    with pytest.raises(ValueError, match=rf"line 3, column 'episode': '{cell}' is not a number$"):
        read_csv(path, {"condition": None})
    assert read_csv(path)["episode"].tolist() == ["0", cell]  # unchecked: text, as it is


def test_read_of_a_binary_file_says_so_in_a_line(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    path.write_bytes(bytes(range(128, 256)) * 20)
    with pytest.raises(ValueError, match=r"t\.csv is not \S+ text \(a binary or damaged file\)$"):
        read_csv(path)


def test_appender_writes_header_once_and_resumes(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "episodes.csv"
    with CsvAppender(path, ["trial", "episode", "return"]) as out:
        out.append([0, 0, 1.5])
        # Flushed per call: a reader sees the rows while the run goes on.
        assert read_csv(path)["return"].tolist() == [1.5]
        out.extend([[0, 1, None], [1, 0, -0.25]])
    with CsvAppender(path, ["trial", "episode", "return"]) as out:
        out.append([1, 1, 2.0])
    table = read_csv(path)
    assert path.read_text().count("trial") == 1
    np.testing.assert_array_equal(table["episode"], [0, 1, 0, 1])
    np.testing.assert_array_equal(table["return"], [1.5, np.nan, -0.25, 2.0])
    with pytest.raises(ValueError, match="differs"):
        CsvAppender(path, ["trial", "epoch", "return"])


def test_appender_drops_a_row_cut_short_by_a_crash(tmp_path: Path) -> None:
    path = tmp_path / "episodes.csv"
    path.write_text("trial,return\n0,1.5\n1,2.")
    with CsvAppender(path, ["trial", "return"]) as out:
        out.append([1, 2.25])
    assert path.read_text() == "trial,return\n0,1.5\n1,2.25\n"


def test_per_trial_mean_by_trial_id_fills_missing_trials_and_refuses_bad_ids() -> None:
    table = {"trial": np.array([0.0, 0.0, 2.0]), "x": np.array([1.0, 3.0, 5.0])}
    rows = np.ones(3, dtype=bool)
    assert per_trial_mean(table, "x", rows).tolist() == [2.0, 5.0]
    dense = per_trial_mean(table, "x", rows, n_trials=4)
    np.testing.assert_array_equal(dense, [2.0, np.nan, 5.0, np.nan])
    for bad in ([0.0, 1.5, 2.0], [0.0, np.nan, 2.0], [0.0, 1.0, 4.0], [-1.0, 0.0, 1.0]):
        with pytest.raises(ValueError, match=r"trial ids must be integers in \[0, 4\)"):
            per_trial_mean({**table, "trial": np.array(bad)}, "x", rows, n_trials=4)


def test_read_csv_lines_gives_each_rows_line_and_checks_the_header_first(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    path.write_text("\ncondition,trial,zeta\ninterests,0,1\n\n\ninterests,1,0.5\n")
    table, lines = read_csv_lines(path, {"condition": None}, ("condition", "trial"))
    assert lines.tolist() == [3, 6]  # as an editor counts: a blank line first, two between
    assert table["trial"].tolist() == [0.0, 1.0]
    # A renamed column is named as missing before any cell is parsed (its cells are labels
    # here, which would otherwise be blamed as "not a number").
    path.write_text("cond,trial\ninterests,0\n")
    message = (
        r"t\.csv line 1 \(the header\), column 'condition': missing; required: condition, "
        r"trial; it has 'cond', which no run writes$"
    )
    with pytest.raises(ValueError, match=message):
        read_csv_lines(path, {"condition": None}, ("condition", "trial"), ("zeta",))
    with pytest.raises(ValueError, match=r"columns 'condition', 'zeta': missing; required: "):
        read_csv_lines(path, {}, ("condition", "trial", "zeta"))
    assert read_csv(path)["cond"].tolist() == ["interests"]  # nothing required: as it is


def _check(tmp_path: Path, text: str) -> RowCheck:
    path = tmp_path / "t.csv"
    path.write_text(text)
    return RowCheck(path, *read_csv_lines(path, {"condition": None}))


def test_row_check_names_the_first_offending_line_column_value_and_rule(tmp_path: Path) -> None:
    check = _check(
        tmp_path,
        "condition,trial,zeta\ninterests,0,0.5\nbogus,3,\nother,0.5,2\n\ninterests,-1,-1\n",
    )
    with pytest.raises(
        ValueError,
        match=r"t\.csv line 3, column 'condition': 'bogus' is not allowed; allowed: "
        r"'interests', 'no-interests' \(conditions in config\.yaml\)$",
    ):
        check.labels("condition", ("interests", "no-interests"), "conditions in config.yaml")
    with pytest.raises(ValueError, match=r"line 3, column 'condition': 'bogus' .* allowed: any$"):
        check.labels("condition", ("interests",), rule="any")
    with pytest.raises(
        ValueError,
        match=r"line 3, column 'trial': '3' is not allowed; allowed: integers 0 to 1 \(trials\)$",
    ):
        check.integers("trial", 0, 1, "trials")
    with pytest.raises(ValueError, match=r"line 4, column 'trial': '0\.5' is not allowed"):
        check.integers("trial", 0, 3)
    with pytest.raises(
        ValueError, match=r"line 3, column 'trial': '-1' is not allowed; allowed: integers 0$"
    ):
        _check(tmp_path, "condition,trial,zeta\na,0,0\na,-1,0\n").integers("trial", 0, 0)
    with pytest.raises(
        ValueError,
        match=r"line 3, column 'zeta': an empty cell is not allowed; allowed: "
        r"numbers from -1 to 1 \(a correlation\)$",
    ):
        check.numbers("zeta", -1.0, 1.0, "a correlation")
    empty = np.array([False, True, False, False])
    with pytest.raises(
        ValueError,
        match=r"line 4, column 'zeta': '2' is not allowed; allowed: numbers from "
        r"-1 to 1, or an empty cell for Mean$",
    ):
        check.numbers("zeta", -1.0, 1.0, empty=empty, empty_why="for Mean")


def test_row_check_passes_rows_that_fit(tmp_path: Path) -> None:
    check = _check(tmp_path, "condition,trial,zeta\ninterests,0,0.5\nno-interests,1,\n")
    check.labels("condition", ("interests", "no-interests"))
    check.integers("trial", 0, 1)
    check.numbers("zeta", -1.0, 1.0, empty=np.array([False, True]))
    check.unique(("condition", "trial"))
    empty = _check(tmp_path, "condition,trial,zeta\n")
    empty.integers("trial", 0, 1)
    empty.unique(("condition", "trial"))


def test_row_check_finds_repeated_keys_of_labels_and_numbers(tmp_path: Path) -> None:
    rows = ["interests,0,0.1", "interests,1,0.2", "no-interests,0,0.3", "interests,1,0.4"]
    check = _check(tmp_path, "condition,trial,zeta\n" + "\n".join(rows * 2) + "\n")
    with pytest.raises(
        ValueError,
        match=r"t\.csv line 5, columns \(condition, trial\): \('interests', '1'\) repeats line "
        r"3; allowed: one row per \(condition, trial\)$",
    ):
        check.unique(("condition", "trial"))
    with pytest.raises(ValueError, match=r"line 6, columns \(condition, trial, zeta\): "):
        check.unique(("condition", "trial", "zeta"))


def test_row_check_is_vectorised_over_large_tables(tmp_path: Path) -> None:
    """200,000 rows of labels and ids, checked by array operations (no loop per row); the
    repeat named is the first in the file."""
    n = 200_000
    labels = np.where(np.arange(n) % 3 == 0, "interests", "no-interests")
    trial = (np.arange(n) // 3).astype(float)
    table = {"condition": labels, "trial": trial, "agent": np.arange(n) % 3.0}
    check = RowCheck(tmp_path / "t.csv", table, np.arange(2, n + 2))
    check.labels("condition", ("interests", "no-interests"))
    check.integers("trial", 0, n)
    check.unique(("condition", "trial", "agent"))
    table["agent"][n - 1], table["trial"][n - 1] = table["agent"][10], table["trial"][10]
    with pytest.raises(ValueError, match=rf"line {n + 1}, .* repeats line 12;"):
        check.unique(("condition", "trial", "agent"))


def test_shortened_keeps_the_ends_of_a_long_list() -> None:
    assert shortened([0, 0.05, 0.1]) == "0, 0.05, 0.1"
    assert shortened(range(21)) == "0, 1, 2, 3, ..., 20"
    assert shortened(["a", "b", "c", "d"], 3, quote=True) == "'a', ..., 'd'"
