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


def test_a_scan_with_corrupted_bytes_in_its_gzip_stream_is_refused(tmp_path: Path) -> None:
    # Random voxels make deflate store its blocks as they are: 8 flipped bytes there break no
    # code, only the stream's CRC-32, which nibabel's reader never checks.
    import nibabel as nib

    from biomill_core.frames import Specimen
    from biomill_plugins.datasets.maga2017 import read_volume

    path = tmp_path / "scan.nii.gz"
    data = np.random.default_rng(0).integers(0, 255, (40, 40, 40), dtype=np.uint8)
    nib.save(nib.Nifti1Image(data, np.eye(4)), str(path))
    assert read_volume(path, Specimen).data.shape == (40, 40, 40)
    raw = bytearray(path.read_bytes())
    mid = len(raw) // 2
    raw[mid : mid + 8] = bytes(b ^ 0xFF for b in raw[mid : mid + 8])
    path.write_bytes(bytes(raw))
    silently = np.asarray(nib.load(str(path)).dataobj)  # the reader alone: no error
    assert not np.array_equal(silently, data)
    with pytest.raises(InputError) as err:
        read_volume(path, Specimen)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_a_second_builder_of_a_cache_entry_waits_for_the_first_and_reads_it(
    tmp_path: Path,
) -> None:
    # Unit: one cache entry, two builders (threads: flock locks per open file, so two opens
    # in one process exclude each other as two processes would).
    import threading
    import time

    from biomill_core.paths import cache_lock

    entry = tmp_path / "prior.npz"
    inside = threading.Event()
    seen: list[bool] = []

    def first() -> None:
        with cache_lock(entry):
            inside.set()
            time.sleep(0.3)
            entry.write_bytes(b"built")

    def second() -> None:
        inside.wait()
        with cache_lock(entry):
            seen.append(entry.is_file())

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert seen == [True]  # it found the entry built, so it need not build it again


def test_a_binary_config_file_is_one_line(tmp_path: Path) -> None:
    from biomill_core.config import read_toml
    from biomill_core.errors import ConfigError

    path = tmp_path / "run.toml"
    path.write_bytes(bytes(range(128, 256)))
    with pytest.raises(ConfigError) as err:
        read_toml(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_a_cache_directory_that_is_a_file_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from biomill_core.paths import cache_dir

    root = tmp_path / "cache"
    root.write_text("not a directory")
    monkeypatch.setenv("BIOMILL_CACHE", str(root))
    with pytest.raises(InputError) as err:
        cache_dir("priors")
    assert "BIOMILL_CACHE" in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("thickness", "outer_nan", "says"),
    [(0.0, False, "0.000 mm thick"), (2.5, False, "2.500 mm thick"), (0.3, True, "not finite")],
)
def test_a_vault_no_skull_has_is_refused_naming_the_scan(
    thickness: float, outer_nan: bool, says: str
) -> None:
    # Unit: one decoded scan. The 16 maga2017 scans read 0.256-0.307 mm at the site.
    from biomill_hardware.specimens.mouse import check_vault

    outer = np.zeros((4, 4))
    inner = outer - 0.3
    if outer_nan:
        outer[1, 2] = np.nan
    path = Path("/data/targets/X_.nii.gz")
    with pytest.raises(InputError) as err:
        check_vault("X_", path, outer, inner, thickness)
    msg = str(err.value)
    assert "X_" in msg and says in msg and "\n" not in msg
    check_vault("X_", path, np.zeros((4, 4)), inner, 0.3)  # a real skull passes
