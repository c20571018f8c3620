"""The two-fold held-out statistics (qvla_compiler/core/heldout.py) for any batch and sample count."""

import numpy as np
import onnx_ir as ir
import pytest

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.heldout import ChannelStatsObserver


@pytest.mark.parametrize("fixed,samples,calib_batch", [(1, 5, 8), (2, 6, 8), (None, 7, 3), (None, 1, 8)])
def test_observer_folds_follow_the_samples_for_any_batch(fixed, samples, calib_batch):
    """A model exported at batch 1 runs one sample per ORT call whatever --calib-batch says; every
    sample must land in fold (index mod 2) and nothing may be dropped or counted twice."""
    x = np.arange(samples * 3 * 4, dtype=np.float32).reshape(samples, 3, 4)
    buffer = CalibrationBuffer({"x": x}, fixed_batch=fixed)
    value = ir.Value(name="x")
    observer = ChannelStatsObserver({"g": (4, [value])}, buffer, calib_batch)
    for feeds in buffer.batches(calib_batch):
        observer({"x": feeds["x"]})
    stats = observer.stats["g"]
    for f in (0, 1):
        members = x[f::2]
        expected = np.abs(members).reshape(-1, 4).max(axis=0) if len(members) else np.zeros(4)
        np.testing.assert_array_equal(stats.absmax[f], expected)
    assert sum(len(stats.fold_rows(f)) for f in (0, 1)) == samples * 3  # rows kept: all of them here
