"""The hostile-input corpus (issue 8 item 4): each bad file is quarantined with a clear reason,
each odd-but-valid file is normalised, each bad folder is a one-line IngestError; the captures
folder is never changed and a refused ingest leaves the workspace as it was."""

from __future__ import annotations

import io
import os
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from ingest_helpers import copy_session, good_view, params, render_session, tree_digest
from PIL import Image

from ml.ingest import IngestError, ingest_into_workspace
from ml.labeling.io import find_images
from ml.labeling.types import read_bgr
from ml.workspace import Workspace


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return render_session(tmp_path_factory.mktemp("tpl") / "session", "mug", seed=3)


def _jpeg(bgr: np.ndarray, quality: int = 92) -> bytes:
    return cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose IHDR claims width x height, with one tiny IDAT: a decompression bomb."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(
        b"IEND", b"")


def _pil_bytes(image: Image.Image, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    image.save(buf, fmt, **kw)
    return buf.getvalue()


def _rgb(bgr: np.ndarray) -> Image.Image:
    return Image.fromarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


# -- bad files: (file name, writer(front folder, a good BGR view) , expected check, text) -------
def _write(name, data):
    return lambda d, v: (d / name).write_bytes(data(v) if callable(data) else data)


def _symlink(name, target):
    return lambda d, v: os.symlink(target, d / name)


def _fifo(name):
    return lambda d, v: os.mkfifo(d / name)


BAD_FILES = [
    ("truncated.jpg", _write("truncated.jpg", lambda v: _jpeg(v)[: len(_jpeg(v)) // 2]), "decode",
     "truncated"),
    ("truncated.png", _write("truncated.png", lambda v: cv2.imencode(".png", v)[1].tobytes()[:3000]),
     "decode", "corrupt"),
    ("zero.jpg", _write("zero.jpg", b""), "empty-file", "0 bytes"),
    ("notes.jpg", _write("notes.jpg", b"this is not a picture\nreally not\n" * 20), "decode", "text file"),
    ("noise.png", _write("noise.png", np.random.default_rng(0).bytes(5000)), "decode", "not a decodable"),
    ("anim.png", _write("anim.png", lambda v: _pil_bytes(_rgb(v), "GIF")), "decode", "not a decodable"),
    ("bomb.png", _write("bomb.png", _png_header_only(50_000, 50_000)), "pixels", "decompression bomb"),
    ("big.png", _write("big.png", lambda v: _pil_bytes(Image.new("1", (9000, 5000)), "PNG")), "pixels",
     "ingest.max_pixels"),
    ("tiny.png", _write("tiny.png", lambda v: cv2.imencode(".png", v[:8, :8])[1].tobytes()), "size",
     "smaller than"),
    ("strip.png", _write("strip.png", lambda v: cv2.imencode(".png", cv2.resize(v, (1200, 70)))[1].tobytes()),
     "aspect", "aspect"),
    ("flat.jpg", _write("flat.jpg", lambda v: _jpeg(np.full_like(v, 200))), "one-colour", "one colour"),
    ("blurred.jpg", _write("blurred.jpg", lambda v: _jpeg(cv2.GaussianBlur(v, (0, 0), 6))), "blurred",
     "Laplacian"),
    ("bright.jpg", _write("bright.jpg", lambda v: _jpeg(cv2.convertScaleAbs(v, alpha=3.0))), "overexposed",
     "overexposed"),
    ("dark.jpg", _write("dark.jpg", lambda v: _jpeg(cv2.convertScaleAbs(v, alpha=0.125))), "underexposed",
     "underexposed"),
    ("zz_copy.jpg", lambda d, v: (d / "zz_copy.jpg").write_bytes((d / "front_000.jpg").read_bytes()),
     "duplicate", "identical bytes"),
    ("zz_resaved.jpg", lambda d, v: (d / "zz_resaved.jpg").write_bytes(_jpeg(good_view(d.parent, 1), 70)),
     "duplicate", "pHash distance"),
    ("zz_link_inside.jpg", _symlink("zz_link_inside.jpg", "front_002.jpg"), "duplicate", "identical bytes"),
    ("outside.jpg", _symlink("outside.jpg", "/etc/hostname"), "file", "outside the captures folder"),
    ("up.jpg", _symlink("up.jpg", "../empty.png"), "file", "outside the captures folder"),
    ("dangling.jpg", _symlink("dangling.jpg", "gone.jpg"), "file", "broken symlink"),
    ("pipe.jpg", _fifo("pipe.jpg"), "file", "not a regular file"),
]


@pytest.mark.parametrize(("name", "make", "check", "text"), BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_a_bad_file_is_quarantined_with_its_reason(tmp_path, template, name, make, check, text):
    session = copy_session(template, tmp_path / "captures")
    make(session / "front", good_view(template, 0))
    before = tree_digest(session)
    ws = Workspace(tmp_path / "ws")
    result = ingest_into_workspace(ws, session, None, params(min_images=15), "s1")
    row = result.quarantined.set_index("file").loc[f"front/{name}"]
    assert row["check"] == check and text in row["reason"] and "\n" not in row["reason"]
    assert result.n_accepted == 20 and tree_digest(session) == before  # captures never modified
    reasons = pd.read_csv(ws.quarantine_dir / "s1" / "reasons.csv", keep_default_na=False)
    assert reasons.loc[reasons.file == f"front/{name}", "reason"].item() == row["reason"]
    if row["copy"]:  # what could be read is kept byte for byte
        kept = (ws.quarantine_dir / "s1" / row["copy"]).read_bytes()
        assert kept == (session / "front" / name).read_bytes()
    else:
        assert check == "file"  # only links and non-files are left where they are, unread
    assert not any(p.is_symlink() for p in (ws.quarantine_dir / "s1").iterdir())


def test_a_file_over_max_file_mb_is_quarantined_unread(tmp_path, template):
    session = copy_session(template, tmp_path / "captures")
    (session / "front" / "huge.png").write_bytes(b"\0" * 300_000)
    result = ingest_into_workspace(Workspace(tmp_path / "ws"), session, None,
                                   params(min_images=15, max_file_mb=0.2), "s1")
    row = result.quarantined.set_index("file").loc["front/huge.png"]
    assert row["check"] == "file-size" and "ingest.max_file_mb" in row["reason"]
    assert (tmp_path / "ws/.objreg/quarantine/s1" / row["copy"]).stat().st_size == 300_000


# -- odd but valid files: normalised into clean 8-bit 3-channel files ---------------------------
def _sixteen_bit_grey(d, v):
    grey = cv2.cvtColor(v, cv2.COLOR_BGR2GRAY).astype(np.uint16) * 257
    cv2.imwrite(str(d / "grey16.png"), grey)


def _sixteen_bit_rgb(d, v):
    cv2.imwrite(str(d / "rgb16.png"), v.astype(np.uint16) * 257)


def _exif_rotated(d, v):
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to display
    _rgb(v).save(d / "rotated.jpg", "JPEG", quality=92, exif=exif.tobytes())


ODD_FILES = [
    ("grey16.png", _sixteen_bit_grey, "I;16"),
    ("rgb16.png", _sixteen_bit_rgb, "RGB"),
    ("grey.jpg", lambda d, v: cv2.imwrite(str(d / "grey.jpg"), cv2.cvtColor(v, cv2.COLOR_BGR2GRAY)), "L"),
    ("alpha.png", lambda d, v: cv2.imwrite(str(d / "alpha.png"), cv2.cvtColor(v, cv2.COLOR_BGR2BGRA)),
     "RGBA"),
    ("cmyk.jpg", lambda d, v: _rgb(v).convert("CMYK").save(d / "cmyk.jpg", "JPEG", quality=92), "CMYK"),
    ("palette.png", lambda d, v: _rgb(v).convert("P", palette=Image.Palette.ADAPTIVE).save(d / "palette.png"),
     "P"),
    ("scan.tiff", lambda d, v: _rgb(v).save(d / "scan.tiff"), "RGB"),
    ("photo.webp", lambda d, v: _rgb(v).save(d / "photo.webp", quality=95), "RGB"),
    ("rotated.jpg", _exif_rotated, "RGB"),
]


@pytest.mark.parametrize(("name", "make", "mode"), ODD_FILES, ids=[o[0] for o in ODD_FILES])
def test_an_odd_valid_file_is_normalised(tmp_path, template, name, make, mode):
    session = copy_session(template, tmp_path / "captures")
    (session / "front" / "front_005.jpg").unlink()  # the odd file replaces this view
    make(session / "front", good_view(template, 5))
    result = ingest_into_workspace(Workspace(tmp_path / "ws"), session, None, params(), "s1")
    assert result.n_quarantined == 0, result.quarantined.reason.tolist()
    row = result.accepted.set_index("name").loc[f"front/{name}"]
    assert row["mode"] == mode
    staged = cv2.imread(row["path"], cv2.IMREAD_UNCHANGED)
    assert staged.dtype == np.uint8 and staged.ndim == 3 and staged.shape[2] == 3
    original = good_view(template, 5)
    if name == "rotated.jpg":
        assert row["exif_rotated"] and (row["width"], row["height"]) == (432, 576)
        original = cv2.rotate(original, cv2.ROTATE_90_CLOCKWISE)
    if mode in ("I;16", "L", "CMYK", "P"):  # colour lost or quantised: compare in grey
        staged, original = (cv2.cvtColor(x, cv2.COLOR_BGR2GRAY) for x in (staged, original))
    assert np.abs(staged.astype(int) - original).mean() < 6.0  # the same picture, upright
    assert Path(row["path"]).suffix == (".jpg" if name.endswith(".jpg") else ".png")


def test_odd_file_names_work_and_are_staged_under_safe_names(tmp_path, template):
    session = copy_session(template, tmp_path / "captures")
    odd = ["view one.jpg", "ansicht-äöü-视图.jpg", "new\nline.jpg", "-rf.jpg", "a;rm -rf ~.jpg", "$(id).jpg",
           " lead space.JPG"]
    for k, name in enumerate(odd):
        (session / "front" / f"front_{k:03d}.jpg").rename(session / "front" / name)
    before = tree_digest(session)
    result = ingest_into_workspace(Workspace(tmp_path / "ws"), session, None, params(), "s1")
    assert result.n_quarantined == 0 and result.n_accepted == 20
    assert set(result.accepted["name"]) >= {f"front/{n}" for n in odd}
    for file in result.accepted["file"]:
        assert all(c.isascii() and (c.isalnum() or c in "/_.") for c in file), file
    assert tree_digest(session) == before
    staged = sorted(Path(p) for p in result.accepted["path"])
    assert sorted(find_images(result.staging)) == staged


# -- bad folders: one-line IngestError, nothing written ---------------------------------------
def _refused(tmp_path, front, back=None, message="", **overrides):
    ws = Workspace(tmp_path / "ws")
    ws.root.mkdir(exist_ok=True)
    before = tree_digest(ws.root)
    with pytest.raises(IngestError) as err:
        ingest_into_workspace(ws, front, back, params(**overrides), "s1")
    assert message in str(err.value) and "\n" not in str(err.value)
    assert tree_digest(ws.root) == before
    return str(err.value)


def test_missing_folder(tmp_path):
    _refused(tmp_path, tmp_path / "nope", message="does not exist")


def test_a_file_is_not_a_folder(tmp_path):
    (tmp_path / "f.jpg").write_bytes(b"x")
    _refused(tmp_path, tmp_path / "f.jpg", message="is not a folder")


def test_empty_folder(tmp_path):
    (tmp_path / "c").mkdir()
    _refused(tmp_path, tmp_path / "c", message="holds no images")


def test_a_folder_of_no_images_names_what_it_ignored(tmp_path):
    (tmp_path / "c" / "sub").mkdir(parents=True)
    (tmp_path / "c" / "readme.txt").write_text("hi")
    text = _refused(tmp_path, tmp_path / "c", message="holds no images")
    assert "readme.txt" in text and "sub/" in text


def test_a_missing_back_folder(tmp_path, template):
    _refused(tmp_path, template / "front", tmp_path / "nope", message="captures-back folder")


def test_ten_thousand_tiny_files_are_refused_before_any_is_opened(tmp_path):
    folder = tmp_path / "c"
    folder.mkdir()
    for k in range(10_000):
        (folder / f"{k:05d}.jpg").write_bytes(b"\xff\xd8")
    _refused(tmp_path, folder, message="more than the 2000 files allowed (ingest.max_files)")


def test_a_used_or_unsafe_session_id(tmp_path, template):
    ws = Workspace(tmp_path / "ws")
    ingest_into_workspace(ws, template, None, params(), "s1")
    with pytest.raises(IngestError, match="already used"):
        ingest_into_workspace(ws, template, None, params(), "s1")
    with pytest.raises(IngestError, match="session id"):
        ingest_into_workspace(ws, template, None, params(), "../../etc")
    assert not (tmp_path / "etc").exists()


def test_too_few_good_images_fails_with_counts_and_reasons_and_keeps_the_quarantine(tmp_path, template):
    session = copy_session(template, tmp_path / "captures")
    for k in range(8):
        path = session / "front" / f"front_{k:03d}.jpg"
        path.write_bytes(_jpeg(cv2.GaussianBlur(read_bgr(path), (0, 0), 8)))
    (session / "front" / "z.jpg").write_bytes(b"")
    before = tree_digest(session)
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(IngestError) as err:
        ingest_into_workspace(ws, session, None, params(min_images=15), "s1")
    text = str(err.value)
    assert "only 12 of 21 images are usable, ingest.min_images 15 needed (8 blurred, 1 empty-file)" in text
    assert "reasons.csv" in text and "\n" not in text
    assert not ws.staging_dir.exists() or not any(ws.staging_dir.iterdir())  # nothing staged
    assert len(pd.read_csv(ws.quarantine_dir / "s1" / "reasons.csv")) == 9  # why, kept for the operator
    assert tree_digest(session) == before


def test_the_corpus_has_at_least_25_cases():
    assert len(BAD_FILES) + len(ODD_FILES) + 1 + 1 + 8 >= 25
