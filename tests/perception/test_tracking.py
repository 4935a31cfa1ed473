"""InstanceTracker: ids that follow objects from frame to frame, and only them."""

from __future__ import annotations

import numpy as np

from polyhop.perception.segmenter import Instance
from polyhop.perception.tracking import InstanceTracker, mask_iou


def _box(x: int, y: int, w: int = 20, h: int = 20) -> Instance:
    """A solid w x h object with its top-left pixel at (x, y)."""
    return Instance(id=-1, mask=np.ones((h, w), dtype=bool), bbox=(x, y, x + w, y + h))


def test_mask_iou_of_shifted_boxes() -> None:
    a = _box(0, 0)
    assert mask_iou(a, _box(0, 0)) == 1.0
    assert mask_iou(a, _box(10, 0)) == 200 / 600  # half overlap: 200 px of a 600 px union
    assert mask_iou(a, _box(40, 40)) == 0.0


def test_ids_follow_objects_and_are_never_reused() -> None:
    tr = InstanceTracker(min_iou=0.2, max_jump_px=40.0, max_missed=2)
    first = tr.update([_box(0, 0), _box(100, 100)])
    a, b = (d.id for d in first)
    assert a != b
    # both move a little (overlap), listed in the other order: the ids follow the objects
    moved = tr.update([_box(104, 100), _box(5, 0)])
    assert [d.id for d in moved] == [b, a]
    # a fast move without overlap but within the jump radius and of the same size: same id
    assert tr.update([_box(35, 0), _box(104, 100)])[0].id == a
    # a new object gets a new id; one far away too (beyond the jump radius)
    new = tr.update([_box(35, 0), _box(104, 100), _box(300, 300)])
    c = new[2].id
    assert c not in (a, b)
    assert tr.update([_box(500, 10), _box(104, 100)])[0].id not in (a, b, c)
    # b unseen for more than max_missed frames is forgotten: its return is a new object
    for _ in range(3):
        tr.update([])
    back = tr.update([_box(104, 100)])[0].id
    assert back not in (a, b, c)


def test_a_different_object_in_the_same_place_is_not_the_same_track() -> None:
    tr = InstanceTracker(min_iou=0.2, max_jump_px=40.0)
    a = tr.update([_box(0, 0, 20, 20)])[0].id
    # no overlap, 30 px away but four times the area: not a jump of the same object
    assert tr.update([_box(30, 0, 40, 40)])[0].id != a


def test_only_the_selected_tracks_are_reported() -> None:
    tr = InstanceTracker()
    a, b = (d.id for d in tr.update([_box(0, 0), _box(100, 100)]))
    tr.select({b})
    assert tr.has_selection and tr.selected_ids() == {b}
    out = tr.update([_box(2, 0), _box(102, 100)], only_selected=True)
    assert [d.id for d in out] == [b]
    tr.deselect({b})
    assert not tr.has_selection
    assert len(tr.update([_box(2, 0), _box(102, 100)])) == 2
