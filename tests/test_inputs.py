"""Input loading: every accepted format, and one test per class of bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import ExifTags, Image

from cast_sim.errors import InputError
from cast_sim.reconstruct.inputs import load_inputs

H, W = 40, 60


def _photo(
    tmp_path: Path, name: str = "photo.png", mode: str = "RGB", exif: Image.Exif | None = None
) -> Path:
    a = np.full((H, W, 3), 60, np.uint8)
    a[:10, :20] = 250  # a bright top-left block shows where orientation moved the image
    img = Image.fromarray(a)
    if mode == "RGBA":
        img = img.convert("RGBA")
        img.putalpha(128)
    elif mode != "RGB":
        img = img.convert(mode)
    path = tmp_path / name
    img.save(path, **({"exif": exif} if exif is not None else {}))
    return path


def _labels_image() -> np.ndarray:
    m = np.zeros((H, W), np.uint16)
    m[5:15, 5:15] = 1
    m[20:30, 30:50] = 2
    return m


def _save_json(path: Path, data) -> Path:
    path.write_text(json.dumps(data))
    return path


def _error(tmp_path: Path, bad: Path | None, **kwargs) -> InputError:
    with pytest.raises(InputError) as info:
        load_inputs(kwargs.pop("photo", None) or _photo(tmp_path), **kwargs)
    message = str(info.value)
    assert "\n" not in message
    if bad is not None:
        assert info.value.path == bad and message.startswith(str(bad))
    return info.value


# ------------------------------------------------------------------ photo: happy paths


def test_png_photo_default_intrinsics(tmp_path):
    inp = load_inputs(_photo(tmp_path))
    assert inp.photo.shape == (H, W, 3) and inp.photo.dtype == np.uint8
    assert inp.intrinsics_source == "default"
    assert inp.fx == pytest.approx(W / 2 / math.tan(math.radians(30)))
    assert (inp.cx, inp.cy) == (W / 2, H / 2)
    assert any("60 deg" in w for w in inp.warnings)
    assert inp.depth is None and inp.masks is None and inp.labels == {}


@pytest.mark.parametrize("mode", ["RGBA", "L", "LA", "P"])
def test_alpha_dropped_and_grayscale_promoted(tmp_path, mode):
    inp = load_inputs(_photo(tmp_path, mode=mode))
    assert inp.photo.shape == (H, W, 3) and inp.photo.dtype == np.uint8
    assert inp.photo[0, 0].min() > 200 and inp.photo[-1, -1].max() < 100


@pytest.mark.parametrize("name", ["photo.jpg", "photo.png"])
def test_exif_orientation_and_35mm_focal(tmp_path, name):
    exif = Image.Exif()
    exif[ExifTags.Base.Orientation] = 6  # stored sideways: display rotated 90 deg clockwise
    exif.get_ifd(ExifTags.IFD.Exif)[ExifTags.Base.FocalLengthIn35mmFilm] = 28
    inp = load_inputs(_photo(tmp_path, name, exif=exif))
    assert inp.photo.shape == (W, H, 3)
    assert inp.photo[:20, -10:].mean() > 200 and inp.photo[-20:, :10].mean() < 100
    assert inp.intrinsics_source == "exif"
    assert inp.fx == pytest.approx(28 / 36 * max(H, W))  # 36 mm is the long side
    assert (inp.cx, inp.cy) == (H / 2, W / 2)


def test_exif_focal_length_and_focal_plane_resolution(tmp_path):
    exif = Image.Exif()
    exif.get_ifd(ExifTags.IFD.Exif).update(
        {
            ExifTags.Base.FocalLength: 4.0,
            ExifTags.Base.FocalPlaneXResolution: 25.0,
            ExifTags.Base.FocalPlaneResolutionUnit: 4,
        }  # 25 px per mm
    )
    inp = load_inputs(_photo(tmp_path, "photo.jpg", exif=exif))
    assert inp.intrinsics_source == "exif"
    assert inp.fx == pytest.approx(100.0) and inp.fy == pytest.approx(100.0)


# ------------------------------------------------------------------ depth: happy paths


def test_depth_16bit_png_with_scale(tmp_path):
    raw = np.full((H, W), 12345, np.uint16)
    raw[0, 0] = 0
    Image.fromarray(raw).save(tmp_path / "depth.png")
    inp = load_inputs(_photo(tmp_path), depth=tmp_path / "depth.png", depth_scale=0.0001)
    assert inp.depth.dtype == np.float32 and inp.depth.shape == (H, W)
    assert np.isnan(inp.depth[0, 0])
    assert inp.depth[1, 1] == pytest.approx(1.2345, abs=1e-6)
    mm = load_inputs(_photo(tmp_path), depth=tmp_path / "depth.png")
    assert mm.depth[1, 1] == pytest.approx(12.345, rel=1e-6)


def test_depth_npy_float_metres_missing_values(tmp_path):
    d = np.full((H, W), 0.8, np.float64)
    d[0, :3] = [0.0, np.nan, np.inf]
    np.save(tmp_path / "d.npy", d)
    inp = load_inputs(
        _photo(tmp_path), depth=tmp_path / "d.npy", depth_scale=5.0
    )  # floats ignore scale
    assert np.isnan(inp.depth[0, :3]).all()
    assert np.nanmax(inp.depth) == pytest.approx(0.8)


def test_depth_npy_integer_uses_scale(tmp_path):
    np.save(tmp_path / "d.npy", np.full((H, W), 750, np.uint16))
    inp = load_inputs(_photo(tmp_path), depth=tmp_path / "d.npy")
    assert inp.depth[3, 3] == pytest.approx(0.75)


def test_depth_npz_single_array_and_depth_key(tmp_path):
    np.savez(tmp_path / "one.npz", np.full((H, W), 1.5, np.float32))
    np.savez(tmp_path / "many.npz", rgb=np.zeros((H, W, 3)), depth=np.full((H, W), 2.5, np.float32))
    assert load_inputs(_photo(tmp_path), depth=tmp_path / "one.npz").depth[0, 0] == 1.5
    assert load_inputs(_photo(tmp_path), depth=tmp_path / "many.npz").depth[0, 0] == 2.5


def test_depth_of_another_size_is_resized_with_a_warning(tmp_path):
    small = np.arange(1, (H // 2) * (W // 2) + 1, dtype=np.float32).reshape(H // 2, W // 2) / 100
    small[0, 0] = np.nan
    np.save(tmp_path / "d.npy", small)
    inp = load_inputs(_photo(tmp_path), depth=tmp_path / "d.npy")
    assert inp.depth.shape == (H, W)
    assert np.isnan(inp.depth[:2, :2]).all() and np.isfinite(inp.depth[2:, 2:]).all()
    np.testing.assert_array_equal(
        inp.depth[::2, ::2][1:, 1:], small[1:, 1:]
    )  # nearest: no new values
    assert any("resized" in w for w in inp.warnings)


# ------------------------------------------------------------------ intrinsics


def test_intrinsics_json_and_scaling(tmp_path):
    path = _save_json(tmp_path / "k.json", {"fx": 50, "fy": 52, "cx": 29.5, "cy": 19.5})
    inp = load_inputs(_photo(tmp_path), intrinsics=path)
    assert (inp.fx, inp.fy, inp.cx, inp.cy, inp.intrinsics_source) == (50, 52, 29.5, 19.5, "file")
    assert inp.warnings == ()
    big = _save_json(
        tmp_path / "k2.json", {"fx": 100, "fy": 100, "cx": 60, "cy": 40, "width": 120, "height": 80}
    )
    inp = load_inputs(_photo(tmp_path), intrinsics=big)
    assert (inp.fx, inp.fy, inp.cx, inp.cy) == (50, 50, 30, 20)
    assert any("scaled" in w for w in inp.warnings)
    inp = load_inputs(_photo(tmp_path), intrinsics={"fx": 40.0, "fy": 40.0, "cx": 30, "cy": 20})
    assert inp.fx == 40.0


def test_fov(tmp_path):
    inp = load_inputs(_photo(tmp_path), fov=90.0)
    assert inp.intrinsics_source == "fov" and inp.fx == pytest.approx(W / 2) and inp.fy == inp.fx


# ------------------------------------------------------------------ masks and labels


def test_label_png_8_and_16_bit(tmp_path):
    m = _labels_image()
    Image.fromarray(m.astype(np.uint8)).save(tmp_path / "m8.png")
    m16 = m.copy()
    m16[m16 == 2] = 700
    Image.fromarray(m16).save(tmp_path / "m16.png")
    a = load_inputs(_photo(tmp_path), masks=tmp_path / "m8.png")
    assert a.masks.dtype == np.uint16 and a.mask_ids == [1, 2]
    np.testing.assert_array_equal(a.masks, m)
    b = load_inputs(_photo(tmp_path), masks=tmp_path / "m16.png")
    assert b.mask_ids == [1, 700]


def test_folder_of_binary_masks_in_name_order_with_overlap(tmp_path):
    folder = tmp_path / "masks"
    folder.mkdir()
    a = np.zeros((H, W), np.uint8)
    a[0:20, 0:20] = 255
    b = np.zeros((H, W), np.uint8)
    b[10:30, 10:30] = 1  # 0/1 masks are fine too
    Image.fromarray(b).save(folder / "b_plate.png")
    Image.fromarray(a).save(folder / "a_mug.png")
    c = np.zeros((H, W, 4), np.uint8)
    c[..., :3] = 255
    c[35:, 50:, 3] = 255  # white cut-out whose shape is only in the alpha channel
    Image.fromarray(c, mode="RGBA").save(folder / "c_cutout.png")
    (folder / "notes.txt").write_text("ignored")
    labels = _save_json(tmp_path / "l.json", ["mug", "plate", "cutout"])
    inp = load_inputs(_photo(tmp_path), masks=folder, labels=labels)
    assert inp.mask_ids == [1, 2, 3] and (inp.masks == 3).sum() == 5 * 10
    assert inp.masks[5, 5] == 1 and inp.masks[25, 25] == 2
    assert inp.masks[15, 15] == 2  # overlap goes to the later file
    assert any("overlaps" in w and "b_plate.png" in w for w in inp.warnings)
    assert inp.labels == {1: "mug", 2: "plate", 3: "cutout"}


def test_npz_masks_label_array_and_stack(tmp_path):
    np.savez(tmp_path / "labels.npz", masks=_labels_image().astype(np.int32))
    stack = np.zeros((3, H, W), bool)
    stack[0, :5, :5] = True
    stack[2, 30:, 30:] = True
    np.savez(tmp_path / "stack.npz", stack)
    a = load_inputs(_photo(tmp_path), masks=tmp_path / "labels.npz")
    np.testing.assert_array_equal(a.masks, _labels_image())
    b = load_inputs(_photo(tmp_path), masks=tmp_path / "stack.npz")
    assert b.mask_ids == [1, 3] and b.masks[0, 0] == 1 and b.masks[-1, -1] == 3
    assert any("empty" in w for w in b.warnings)


def test_labels_json_string_and_int_ids(tmp_path):
    Image.fromarray(_labels_image().astype(np.uint8)).save(tmp_path / "m.png")
    path = _save_json(tmp_path / "labels.json", {"1": "mug", "2": " red plate "})
    inp = load_inputs(_photo(tmp_path), masks=tmp_path / "m.png", labels=path)
    assert inp.labels == {1: "mug", 2: "red plate"}
    inp = load_inputs(_photo(tmp_path), masks=tmp_path / "m.png", labels={2: "plate"})
    assert inp.labels == {2: "plate"}


# ------------------------------------------------------------------ bad inputs


def test_missing_files(tmp_path):
    gone = tmp_path / "nope.png"
    assert "not found" in str(_error(tmp_path, gone, photo=gone))
    for kw in ("depth", "masks", "intrinsics", "labels"):
        ext = ".json" if kw in ("intrinsics", "labels") else ".png"
        missing = tmp_path / f"missing_{kw}{ext}"
        extra = {"masks": tmp_path / "m.png"} if kw == "labels" else {}
        if kw == "labels":
            Image.fromarray(_labels_image().astype(np.uint8)).save(tmp_path / "m.png")
        assert "not found" in str(_error(tmp_path, missing, **{kw: missing}, **extra))


def test_text_file_renamed_png(tmp_path):
    fake = tmp_path / "fake.png"
    fake.write_text("this is not an image")
    assert "not a readable photo image" in str(_error(tmp_path, fake, photo=fake))
    assert "not a readable depth image" in str(_error(tmp_path, fake, depth=fake))
    assert "not a readable masks image" in str(_error(tmp_path, fake, masks=fake))
    junk = tmp_path / "junk.npy"
    junk.write_text("nope")
    assert "NumPy" in str(_error(tmp_path, junk, depth=junk))


def test_unsupported_extensions_list_the_supported_ones(tmp_path):
    bmp = tmp_path / "photo.bmp"
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(bmp)
    msg = str(_error(tmp_path, bmp, photo=bmp))
    assert "'.bmp'" in msg and ".png, .jpg, .jpeg" in msg
    tif = tmp_path / "depth.tiff"
    tif.write_bytes(b"x")
    assert ".png, .npy, .npz, .exr" in str(_error(tmp_path, tif, depth=tif))
    k = tmp_path / "k.yaml"
    k.write_text("fx: 1")
    assert ".json" in str(_error(tmp_path, k, intrinsics=k))


def test_unreadable_exr(tmp_path):
    exr = tmp_path / "depth.exr"
    exr.write_bytes(b"v/1\x01" + bytes(64))
    assert "EXR" in str(_error(tmp_path, exr, depth=exr))


def test_depth_all_missing(tmp_path):
    d = np.zeros((H, W), np.float32)
    d[0, 0] = np.nan
    np.save(tmp_path / "d.npy", d)
    assert "no valid value" in str(_error(tmp_path, tmp_path / "d.npy", depth=tmp_path / "d.npy"))


def test_depth_of_another_aspect_ratio(tmp_path):
    np.save(tmp_path / "d.npy", np.ones((H, H), np.float32))
    msg = str(_error(tmp_path, tmp_path / "d.npy", depth=tmp_path / "d.npy"))
    assert "aspect" in msg and f"{H}x{H}" in msg and f"{W}x{H}" in msg


def test_depth_negative(tmp_path):
    d = np.ones((H, W), np.float32)
    d[3, 3] = -0.5
    np.save(tmp_path / "d.npy", d)
    assert "negative" in str(_error(tmp_path, tmp_path / "d.npy", depth=tmp_path / "d.npy"))


def test_depth_png_not_16_bit_and_bad_arrays(tmp_path):
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(tmp_path / "rgb.png")
    assert "16-bit" in str(_error(tmp_path, tmp_path / "rgb.png", depth=tmp_path / "rgb.png"))
    np.savez(tmp_path / "two.npz", a=np.ones((H, W)), b=np.ones((H, W)))
    msg = str(_error(tmp_path, tmp_path / "two.npz", depth=tmp_path / "two.npz"))
    assert "'depth'" in msg and "a, b" in msg
    np.save(tmp_path / "cube.npy", np.ones((2, H, W)))
    assert "H x W" in str(_error(tmp_path, tmp_path / "cube.npy", depth=tmp_path / "cube.npy"))


def test_depth_scale_must_be_positive(tmp_path):
    np.save(tmp_path / "d.npy", np.ones((H, W), np.float32))
    err = _error(tmp_path, None, depth=tmp_path / "d.npy", depth_scale=0.0)
    assert err.path is None and "depth scale" in str(err)


@pytest.mark.parametrize(
    ("content", "expect"),
    [
        ("{fx: 1", "malformed"),
        (json.dumps({"fx": 50, "fy": 50, "cx": 30}), "missing cy"),
        (json.dumps([1, 2, 3, 4]), "is a list"),
        (json.dumps({"fx": 0, "fy": 50, "cx": 30, "cy": 20}), "must be > 0"),
        (json.dumps({"fx": "50", "fy": 50, "cx": 30, "cy": 20}), "not a finite number"),
        (json.dumps({"fx": 50, "fy": 50, "cx": 30, "cy": 99}), "outside"),
        (json.dumps({"fx": 50, "fy": 50, "cx": 30, "cy": 20, "width": 80, "height": 80}), "aspect"),
        (json.dumps({"fx": 50, "fy": 50, "cx": 30, "cy": 20, "width": 80}), "width/height"),
    ],
)
def test_bad_intrinsics(tmp_path, content, expect):
    path = tmp_path / "k.json"
    path.write_text(content)
    assert expect in str(_error(tmp_path, path, intrinsics=path))


@pytest.mark.parametrize("fov", [0.5, 1.0, 179.0, 200.0, float("nan")])
def test_bad_fov(tmp_path, fov):
    err = _error(tmp_path, None, fov=fov)
    assert err.path is None and "(1, 179)" in str(err)


def test_intrinsics_and_fov_together(tmp_path):
    err = _error(tmp_path, None, intrinsics={"fx": 1, "fy": 1, "cx": 1, "cy": 1}, fov=60.0)
    assert "not both" in str(err)


def test_masks_of_another_size(tmp_path):
    Image.fromarray(np.ones((H, H), np.uint8)).save(tmp_path / "m.png")
    msg = str(_error(tmp_path, tmp_path / "m.png", masks=tmp_path / "m.png"))
    assert f"masks are {H}x{H}" in msg
    folder = tmp_path / "folder"
    folder.mkdir()
    Image.fromarray(np.ones((H, H), np.uint8)).save(folder / "0.png")
    assert "mask is" in str(_error(tmp_path, folder / "0.png", masks=folder))


def test_masks_with_no_object(tmp_path):
    Image.fromarray(np.zeros((H, W), np.uint8)).save(tmp_path / "m.png")
    assert "no object" in str(_error(tmp_path, tmp_path / "m.png", masks=tmp_path / "m.png"))
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no .png" in str(_error(tmp_path, empty, masks=empty))


@pytest.mark.parametrize("bad_value", [70000, -3])
def test_mask_id_out_of_range(tmp_path, bad_value):
    # A PNG cannot hold such ids (Pillow writes no mode 'I' PNG); an int32 label array can.
    m = _labels_image().astype(np.int32)
    m[0, 0] = bad_value
    np.savez(tmp_path / "m.npz", masks=m)
    msg = str(_error(tmp_path, tmp_path / "m.npz", masks=tmp_path / "m.npz"))
    assert "65535" in msg and str(bad_value) in msg


def test_non_integer_mask_ids(tmp_path):
    np.save(tmp_path / "m.npy", _labels_image() + 0.5)
    assert "non-integer" in str(_error(tmp_path, tmp_path / "m.npy", masks=tmp_path / "m.npy"))


def test_colour_mask_png(tmp_path):
    a = np.zeros((H, W, 3), np.uint8)
    a[:5, :5] = (255, 0, 0)
    Image.fromarray(a).save(tmp_path / "m.png")
    assert "colour" in str(_error(tmp_path, tmp_path / "m.png", masks=tmp_path / "m.png"))


def test_labels_refer_to_unknown_ids(tmp_path):
    Image.fromarray(_labels_image().astype(np.uint8)).save(tmp_path / "m.png")
    path = _save_json(tmp_path / "labels.json", {"1": "mug", "7": "ghost"})
    msg = str(_error(tmp_path, path, masks=tmp_path / "m.png", labels=path))
    assert "[7]" in msg and "[1, 2]" in msg
    bad = tmp_path / "bad.json"
    bad.write_text('{"x": "mug"}')
    assert "not a mask id" in str(_error(tmp_path, bad, masks=tmp_path / "m.png", labels=bad))
    assert "without masks" in str(_error(tmp_path, path, labels=path))
