"""scripts/capture_width.py: the offset lands in the log's frame, and its prediction under position
noise is the mean of the success curve over the sphere's vertical extent."""

import math

import numpy as np
import pytest
from conftest import load_script


@pytest.fixture(scope="module")
def capture():
    return load_script("capture_width")


def test_a_step_curve_predicts_its_share_of_the_sphere(capture):
    # Success 1 for |up| <= 0.08 m and 0 from 0.10 m on: under R = 0.16 m the vertical coordinate
    # is uniform on [-0.16, 0.16], so the share with |up| < 0.09 (the trapezoids' midpoint) is 0.5625.
    rates = {("across", 0.0): 1.0}
    for v, r in ((0.04, 1.0), (0.08, 1.0), (0.10, 0.0), (0.16, 0.0)):
        rates[("up", v)] = rates[("up", -v)] = r
    assert capture.predicted_success(rates, 0.16) == pytest.approx(0.09 / 0.16)
    assert capture.predicted_success(rates, 0.08) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="must reach"):
        capture.predicted_success(rates, 0.2)


def test_the_offset_is_taken_in_the_logs_frame(capture):
    from cranebench.observation import OBS_LOG_POS, OBS_LOG_QUAT

    yaw = 0.7
    frame = np.zeros(30)
    frame[OBS_LOG_QUAT] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    capture.LogFrameOffset(across_m=0.1, up_m=-0.05).observe(None, frame, None)
    # across is horizontal and square to the log's axis (cos yaw, sin yaw): no part along it
    dx, dy, dz = frame[OBS_LOG_POS]
    assert dx * math.cos(yaw) + dy * math.sin(yaw) == pytest.approx(0.0, abs=1e-12)
    assert math.hypot(dx, dy) == pytest.approx(0.1)
    assert dz == pytest.approx(-0.05)
