"""Contact sheets (`render --contact-sheet`): a PNG grid of stills evenly spaced over a clip."""

import cv2
import numpy as np
import pytest

from jaxschur import cli
from jaxschur.render import SHEET_COLUMNS, contact_sheet
from jaxschur.robot import constants as C
from jaxschur.robot.motion import Motion, save_motion
from tests.helpers import spinning_qpos

W, H = 160, 120
LABEL_ROWS = 36  # the time label's box sits in the top rows of each still


def _tiles(img: np.ndarray, n: int, top: int = 0) -> list[np.ndarray]:
    """The n stills of a sheet whose grid starts at row `top`, without their label rows."""
    out = []
    for k in range(n):
        r, c = divmod(k, SHEET_COLUMNS)
        out.append(img[top + r * H + LABEL_ROWS : top + (r + 1) * H, c * W : (c + 1) * W].astype(np.int16))
    return out


@pytest.mark.parametrize("backend", ["stick", "auto"])
def test_sheet_grid_size_and_moving_frames_differ(tmp_path, backend):
    m = Motion.from_qpos(spinning_qpos(24))
    out = tmp_path / "sheet.png"
    used = contact_sheet(m, out, frames=6, size=(W, H), backend=backend)
    assert used in ("mujoco", "stick")
    img = cv2.imread(str(out))
    assert img.shape == (2 * H, SHEET_COLUMNS * W, 3)  # 6 stills: two rows of four, no caption band
    tiles = _tiles(img, 6)
    for i in range(6):
        assert np.std(tiles[i]) > 5  # something was drawn
        for j in range(i):
            assert np.abs(tiles[i] - tiles[j]).mean() > 0.5, (i, j)  # a moving clip: every still differs
    assert (img[H:, 2 * W :] == 255).all()  # the two empty cells are blank
    assert [p.name for p in tmp_path.iterdir()] == ["sheet.png"]  # written atomically: no temp file left


@pytest.mark.parametrize("backend", ["stick", "auto"])
def test_still_clip_gives_equal_frames_and_caption_title(tmp_path, backend):
    q = np.tile(C.stand_qpos(), (10, 1))
    m = Motion.from_qpos(q, text="a robot stands still")
    out = tmp_path / "still.png"
    contact_sheet(m, out, frames=4, size=(W, H), backend=backend)
    img = cv2.imread(str(out))
    band = img.shape[0] - H
    assert img.shape[1] == 4 * W and 0 < band < H  # one row of four under a caption band
    assert (img[:band] < 128).any() and (img[:band] == 255).mean() > 0.5  # dark caption text on white
    tiles = _tiles(img, 4, top=band)
    for t in tiles[1:]:
        np.testing.assert_array_equal(t, tiles[0])  # nothing moves: only the time labels differ


def test_short_clip_and_bad_arguments(tmp_path):
    m = Motion.from_qpos(spinning_qpos(3))
    contact_sheet(m, tmp_path / "s.png", frames=8, size=(W, H), backend="stick")
    assert cv2.imread(str(tmp_path / "s.png")).shape == (H, 3 * W, 3)  # 3 frames: 3 stills
    with pytest.raises(ValueError, match="at least one frame"):
        contact_sheet(m, tmp_path / "t.png", frames=0, backend="stick")
    with pytest.raises(ValueError, match="unknown render backend"):
        contact_sheet(m, tmp_path / "t.png", backend="povray")


def test_cli_contact_sheet(tmp_path, capsys):
    save_motion(tmp_path / "m.npz", Motion.from_qpos(spinning_qpos(20), text="spins"))
    sheet = tmp_path / "m.png"
    args = [
        "render",
        str(tmp_path / "m.npz"),
        "--contact-sheet",
        str(sheet),
        "--frames",
        "5",
        "--width",
        "100",
        "--height",
        "80",
        "--backend",
        "stick",
    ]
    assert cli.main(args) == 0
    assert "5 frames" in capsys.readouterr().out
    img = cv2.imread(str(sheet))
    assert img.shape[1] == 4 * 100 and img.shape[0] > 2 * 80  # 2 rows under the caption "spins"
    assert cli.main(["render", str(tmp_path / "m.npz")]) == 2  # neither --out nor --contact-sheet
    assert "--contact-sheet" in capsys.readouterr().err
