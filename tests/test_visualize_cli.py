"""`python -m livip3d.visualize`: a valid, non-blank BEV PNG (matplotlib, written by Pillow), with
the camera row; the PNG writer round trip."""
import io
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from livip3d import visualize as visualize_cli


def read_png(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def test_png_round_trip(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    visualize_cli.write_png(tmp_path / "a.png", image)
    assert np.array_equal(read_png((tmp_path / "a.png").read_bytes()), image)
    with pytest.raises((ValueError, TypeError)):
        visualize_cli.write_png(tmp_path / "b.png", np.zeros((4, 4, 2), np.float32))


def test_bev_png_is_valid_and_not_blank(tmp_path, capsys):
    path = tmp_path / "scene.png"
    result = visualize_cli.visualize(["--untrained", "--out", str(path), "--seed", "1", "--size", "256",
                                      "--all-queries"])
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    length, kind = struct.unpack(">I4s", data[8:16])
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    assert (kind, length, width, height, depth, colour) == (b"IHDR", 13, 256, 256, 8, 2)
    idat = data.index(b"IDAT")
    (size,) = struct.unpack(">I", data[idat - 4:idat])
    raw = zlib.decompress(data[idat + 4:idat + 4 + size])
    assert len(raw) == 256 * (256 * 3 + 1)
    image = read_png(data)
    colours = {tuple(c) for c in image.reshape(-1, 3)[::7]}
    assert len(colours) > 10  # points, rings, boxes, trajectories
    assert (image == visualize_cli.COLOURS["truth"]).all(-1).sum() > 20  # ground-truth outlines
    assert (image == visualize_cli.COLOURS["best_mode"]).all(-1).sum() > 20  # most likely trajectories
    assert result["num_truth"] > 0 and result["num_detections"] > 0 and "wrote" in capsys.readouterr().out
    for action in visualize_cli.build_parser()._actions:
        assert action.help, action.option_strings


def test_camera_row_shows_the_projected_boxes(tmp_path):
    path = tmp_path / "cameras.png"
    result = visualize_cli.visualize(["--untrained", "--out", str(path), "--seed", "1", "--size", "480", "--cameras"])
    image = read_png(path.read_bytes())
    assert image.shape[1] == 480 and image.shape[0] > 480 and np.array_equal(image, result["image"])
    cameras = image[480:]  # below the BEV panel: the six images, ground-truth boxes drawn in green
    assert (np.abs(cameras.astype(int) - visualize_cli.COLOURS["truth"]).max(-1) < 40).sum() > 50
