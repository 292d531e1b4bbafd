"""Motion gain (cam4docc.metrics.motion): a forecast's IoU_f over that of its own present held still."""

import numpy as np

from cam4docc.io.sparse import SparseFrames
from cam4docc.metrics.counts import occupancy_counts
from cam4docc.metrics.motion import held_counts, held_present, motion_gain, summarise_motion
from cam4docc.tasks import GMO, GSO, IGNORE

SHAPE = (8, 1, 1)


def frames(*voxels_per_frame, label=GMO):
    return SparseFrames.from_frames(SHAPE, [(np.asarray(v, np.int64), {"label": np.full(len(v), label, np.uint8)})
                                            for v in voxels_per_frame])


def test_held_present_repeats_frame_zero():
    pred = frames([1, 2], [3], [4])
    held = held_present(pred)
    assert held.num_frames == 3
    for t in range(3):
        assert held.frame(t)[0].tolist() == [1, 2]


def test_a_moving_object_forecast_gains_and_a_still_one_does_not():
    gt = frames([0], [1], [2])  # one voxel moving +1 per frame
    moving, still = frames([0], [1], [2]), frames([0], [0], [0])
    classes = (GMO,)
    for pred, gain in ((moving, None), (still, None)):
        result = summarise_motion(classes, occupancy_counts(gt, pred, classes), held_counts(gt, pred, classes))
        assert result["held_IoU_f"]["GMO"] == 0.0  # the present held still never meets the moved object
        assert result["motion_gain"]["GMO"] is gain  # nothing to compare against: undefined, not infinite
    half = frames([0, 1], [1, 2], [2, 3])  # covers the object now and where it goes
    result = summarise_motion(classes, occupancy_counts(gt, half, classes), held_counts(gt, half, classes))
    assert result["held_IoU_f"]["GMO"] == 25.0  # {0, 1} vs {1}: 1/2; vs {2}: 0
    assert result["motion_gain"]["GMO"] == 2.0  # IoU_f 50 / 25


def test_static_forecast_has_gain_one_and_ignored_voxels_do_not_count():
    gt = SparseFrames.from_frames(SHAPE, [(np.array([0, 5]), {"label": np.array([GMO, IGNORE], np.uint8)})] * 3)
    pred = SparseFrames.from_frames(SHAPE, [(np.array([0, 5, 6]), {"label": np.array([GMO, GMO, GSO], np.uint8)})] * 3)
    result = summarise_motion((GMO, GSO), occupancy_counts(gt, pred, (GMO, GSO)), held_counts(gt, pred, (GMO, GSO)))
    assert result["held_IoU_f"]["GMO"] == 100.0
    assert result["motion_gain"] == {"GMO": 1.0, "GSO": None, "mean": 1.0}  # GSO: IoU 0 held, undefined gain


def test_motion_gain_undefined_inputs():
    assert motion_gain(None, 10.0) is None and motion_gain(10.0, None) is None
    assert motion_gain(10.0, float("nan")) is None and motion_gain(10.0, 0.0) is None
    assert motion_gain(15.0, 10.0) == 1.5
