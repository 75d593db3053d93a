"""``biomill rig check``, ``biomill rig calibrate-camera``, ``run --rig`` and ``plugins``
for the real backend, in-process, against the loopback peers."""

from __future__ import annotations

from pathlib import Path

import pytest
from loopback.rig import loopback_rig
from loopback.video import board_views, write_pairs

from biomill_core.cli import main
from biomill_hardware.real.calibrate import Board


def _main(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as ended:
        main(list(args))
    out = capsys.readouterr()
    return int(ended.value.code or 0), out.out, out.err


def test_rig_check_walks_every_device(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with loopback_rig(tmp_path, frames=4) as peers:
        code, out, _ = _main(capsys, "rig", "check", str(peers.rig_toml))
        assert code == 0, out
        steps = [line.split(":")[0] for line in out.splitlines()]
        assert [s.split()[0] for s in steps] == ["ok"] * len(steps)
        for name in (
            "connect arm",
            "read camera",
            "tare force_torque",
            "jog 0.1 mm",
            "spindle pulse",
        ):
            assert any(name in s for s in steps), out
        assert "S20000" in peers.spindle.commands and not peers.spindle.running
        # the jog went 0.1 mm up the tool axis and came back
        zs = [t[2] for t in peers.arm.targets]
        assert max(zs) == pytest.approx(10.1) and zs[-1] == pytest.approx(10.0)


def test_rig_check_names_the_failing_step(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with loopback_rig(tmp_path, frames=4) as peers:
        peers.spindle.mute = True
        code, out, _ = _main(capsys, "rig", "check", str(peers.rig_toml))
        assert code == 1
        assert out.splitlines()[-1].startswith("FAIL  read spindle: spindle at")
        assert peers.bridge.received == 0  # nothing moved
    code, out, _ = _main(capsys, "rig", "check", str(tmp_path / "none.toml"))
    assert code == 1 and out.startswith("FAIL  rig file '") and "does not exist" in out


def test_calibrate_camera_writes_the_rig_calibration(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with loopback_rig(tmp_path, frames=2) as peers:
        _left, _right = write_pairs(tmp_path / "cal", board_views(Board(), 9, seed=1))
        text = peers.rig_toml.read_text().replace(str(tmp_path / "frames"), str(tmp_path / "cal"))
        peers.rig_toml.write_text(text)
        out_yaml = tmp_path / "new.yaml"
        args = ("rig", "calibrate-camera", str(peers.rig_toml), "--out", str(out_yaml))
        code, out, err = _main(capsys, *args, "--pairs", "9", "--interval-s", "0")
        assert code == 0, err
        assert "9 pairs used" in out and out_yaml.is_file()


@pytest.mark.xdist_group("registry")  # both load every plugin: once, in one worker
def test_run_with_a_rig_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = _main(capsys, "run", "eggshell", "--rig", str(tmp_path / "rig.toml"))
    assert code == 2  # a usage mistake, refused before the run starts
    assert err.count("\n") == 1 and "rig file" in err and "does not exist" in err


@pytest.mark.xdist_group("registry")
def test_plugins_lists_the_real_backend_and_its_drivers(capsys: pytest.CaptureFixture[str]) -> None:
    _code, out, _ = _main(capsys, "plugins")
    line = next(ln for ln in out.splitlines() if ln.split()[:2] == ["backend", "real"])
    for driver in ("netft", "opencv", "ros2", "ur_rtde", "serial"):
        assert driver in line
