"""daemon.writable: what a file already at an output's path is (named, never overwritten) and the
image marks, on damaged and unreadable files."""

import os
import zipfile

import numpy as np
import pytest

from mocapd.daemon.writable import foreign_file, image_marked, mark_image, write_marked_image


def test_a_file_that_cannot_be_read_is_named_unreadable_not_overwritten(tmp_path):
    p = tmp_path / "take.npz"
    p.write_bytes(b"PK\x03\x04 the user's")
    p.chmod(0)
    try:
        if os.access(p, os.R_OK):
            pytest.skip("runs as a user who reads any file (root)")
        assert foreign_file(p, "npz").startswith("unreadable (Permission denied")
        assert not image_marked(p, "mocapd")
    finally:
        p.chmod(0o644)


def test_a_directory_in_the_way_is_unreadable_to_the_mark_check(tmp_path):
    assert not image_marked(tmp_path, "mocapd")  # (IsADirectoryError: no mark, no traceback)


def test_a_damaged_zip_and_a_binary_file_are_named(tmp_path):
    z = tmp_path / "a.npz"
    z.write_bytes(b"PK\x03\x04" + b"\x00" * 40)  # a zip's local header, nothing whole behind it
    assert foreign_file(z, "npz", npz_members=("poses",)) == "a damaged zip or npz"
    b = tmp_path / "b.npz"
    b.write_bytes(bytes(range(256)) * 4)
    assert foreign_file(b, "npz") == "a binary file"
    ok = tmp_path / "c.npz"
    with zipfile.ZipFile(ok, "w") as f:
        f.writestr("poses.npy", b"")
    assert foreign_file(ok, "npz", npz_members=("poses",)) is None


def test_mark_image_leaves_data_it_does_not_know_as_it_is():
    for data in (b"GIF89a\x01\x00\x01\x00", b"II*\x00" + (10**6).to_bytes(4, "little"),
                 b"MM\x00+\x00\x08\x00\x00"):  # a GIF; a TIFF whose directory is past its end; a BigTIFF
        assert mark_image(data, "mocapd") == data


def test_an_image_no_format_can_hold_is_refused_naming_it(tmp_path):
    with pytest.raises(ValueError, match=r"cannot encode an image as \.xyz for .*out\.xyz"):
        write_marked_image(tmp_path / "out.xyz", np.zeros((4, 4, 3), np.uint8), "mocapd")
    assert not (tmp_path / "out.xyz").exists()


def test_a_cut_tiff_or_a_text_under_an_image_name_carries_no_mark(tmp_path):
    cut = tmp_path / "cut.tif"
    cut.write_bytes(b"II*\x00" + (4096).to_bytes(4, "little"))  # its directory past the end
    assert not image_marked(cut, "mocapd")
    txt = tmp_path / "notes.png"
    txt.write_text("mocapd")
    assert not image_marked(txt, "mocapd")
