"""Flow as a picture: the Middlebury wheel's directions and lengths, and the preview of a
dataset's flow beside its frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from compass.data.flow import main
from compass.data.flow_colour import colour_wheel, flow_to_colour


def test_the_wheel_is_white_at_rest_red_to_the_right_and_dark_beyond_the_scale() -> None:
    assert colour_wheel().shape == (55, 3)
    flow = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0], [2.0, 0.0], [np.nan, 0.0]]])
    c = flow_to_colour(flow, max_norm=1.0)[0].astype(int)
    assert (c[0] == 255).all()  # nothing moves: white
    assert c[1, 0] > 200 and c[1, 1] < 60 and c[1, 2] < 60  # right: red
    assert c[3, 2] > 100 and c[3, 0] < 60  # left: the opposite side of the wheel (cyan)
    assert not np.array_equal(c[2], c[1]) and c[4].max() < c[1].max()  # up differs; beyond the scale: darker
    assert (c[5] == 0).all()  # not finite: black


def test_preview_writes_frames_and_their_flow(tartanair: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "flow.png"
    assert main([str(tartanair), "--preview", str(out)]) == 0
    picture = cv2.imread(str(out))
    assert picture is not None and picture.shape == (4 * 120, 2 * 160, 3)
    assert str(out) in capsys.readouterr().out


def test_preview_of_a_folder_without_flow_or_depth_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(tmp_path), "--preview", str(tmp_path / "x.png")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
