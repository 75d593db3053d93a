"""A truncated cache entry or weights file: the cache is rebuilt, the weights refused in one
line that names the file and never advises loading unsafely. Unit: one file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from biomill_core.errors import InputError
from biomill_core.paths import CORRUPT_FILE_ERRORS, load_weights_file


def _truncated_npz(tmp_path: Path) -> Path:
    path = tmp_path / "entry.npz"
    np.savez_compressed(path, a=np.arange(10_000.0))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def test_reading_a_truncated_cache_entry_raises_what_the_caches_rebuild_on(tmp_path: Path) -> None:
    path = _truncated_npz(tmp_path)
    with pytest.raises(CORRUPT_FILE_ERRORS), np.load(path, allow_pickle=False) as z:
        z["a"]


@pytest.mark.parametrize("content", [b"", b"not a torch file", b"PK\x03\x04broken"])
def test_a_bad_weights_file_is_one_line_without_unsafe_advice(
    tmp_path: Path, content: bytes
) -> None:
    path = tmp_path / "w.pt"
    path.write_bytes(content)
    with pytest.raises(InputError) as err:
        load_weights_file(path, "learned_unet", "`scripts/train_segmenter.py`")
    msg = str(err.value)
    assert str(path) in msg and "scripts/train_segmenter.py" in msg
    assert "weights_only" not in msg and "\n" not in msg


def test_good_weights_load(tmp_path: Path) -> None:
    path = tmp_path / "w.pt"
    torch.save({"state": {"x": torch.zeros(2)}}, path)
    assert load_weights_file(path, "x", "y")["state"]["x"].shape == (2,)
