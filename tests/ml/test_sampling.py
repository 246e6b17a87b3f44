"""Evenly spaced picks."""

from ml.sampling import evenly_spaced


def test_picks_are_spread_over_the_whole_list_from_its_first_item():
    items = list(range(10))
    assert evenly_spaced(items, 4) == [0, 2, 5, 7]
    assert evenly_spaced(range(200), 60)[-1] == 196  # reaches the last class of a manifest


def test_fewer_items_than_asked_are_all_kept_and_none_asked_gives_none():
    assert evenly_spaced([0, 1, 2], 8) == [0, 1, 2]
    assert evenly_spaced(list(range(10)), 0) == []
