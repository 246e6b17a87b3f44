"""The learn and base-training reports' markdown."""

from flows.reports import _busy_text, table_cell


def test_a_pipe_in_a_table_cell_is_escaped_so_the_cell_keeps_all_its_text():
    cell = table_cell("held back (old class a|b: AP50 fell)")
    row = f"| gates | {cell} |"
    assert cell == "held back (old class a\\|b: AP50 fell)"
    assert row.replace("\\|", "").count("|") == 3  # two cells, nothing split off


def test_text_without_a_pipe_is_kept_as_it_is():
    assert table_cell("all gates passed") == "all gates passed"


def test_the_training_row_says_when_the_machine_was_busy_and_nothing_when_quiet():
    assert _busy_text({"slowdown": 2.11, "busy_reserve_s": 19.9}) == \
        "; the machine was busy: 2.1x slower, 19.9 s kept for the judge"
    assert _busy_text({"slowdown": 1.0, "busy_reserve_s": 0.0}) == ""
    assert _busy_text({"slowdown": None}) == ""  # trained without the reserve (none asked for)
