"""batchik.io.load_npy: the one .npy reader of the library and the command line."""

from __future__ import annotations

import numpy as np
import pytest

import batchik
from batchik.io import load_npy


def test_load_npy_returns_the_stored_numbers(tmp_path):
    a = np.arange(12.0).reshape(3, 4)
    np.save(tmp_path / "a.npy", a)
    np.testing.assert_array_equal(load_npy(tmp_path / "a.npy", "targets"), a)
    np.testing.assert_array_equal(load_npy(str(tmp_path / "a.npy"), "targets"), a)


def test_load_npy_refuses_what_is_not_a_numeric_npy_naming_the_argument(tmp_path):
    with pytest.raises(batchik.InputError, match="^targets: no file"):
        load_npy(tmp_path / "missing.npy", "targets")
    with pytest.raises(batchik.InputError, match="^--q-file: no file"):
        load_npy(tmp_path, "--q-file")  # a directory is no file
    (tmp_path / "junk.npy").write_bytes(b"\x00junk")
    with pytest.raises(batchik.InputError, match=r"^targets: .*junk.npy' is not a .npy array file") as info:
        load_npy(tmp_path / "junk.npy", "targets")
    assert "pickle" not in str(info.value)  # not numpy's advice to load it unsafely
    (tmp_path / "text.npy").write_text("1 2 3\n4 5 6\n")
    with pytest.raises(batchik.InputError, match="is not a .npy array file") as info:
        load_npy(tmp_path / "text.npy", "targets")
    assert "pickle" not in str(info.value)
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(batchik.InputError, match="^targets: cannot read .* holds Python objects") as info:
        load_npy(tmp_path / "obj.npy", "targets")  # pickles are not loaded
    assert "allow_pickle" not in str(info.value)
    np.save(tmp_path / "words.npy", np.array(["x", "y"]))
    with pytest.raises(batchik.InputError, match="holds <U1 values, expected numbers"):
        load_npy(tmp_path / "words.npy", "targets")
    np.save(tmp_path / "flags.npy", np.array([True, False]))
    with pytest.raises(batchik.InputError, match="holds bool values"):
        load_npy(tmp_path / "flags.npy", "targets")
    np.savez(tmp_path / "two.npz", a=np.zeros(2))
    with pytest.raises(batchik.InputError, match="an .npz archive"):
        load_npy(tmp_path / "two.npz", "targets")
