"""`--rerun` finds the viewer where a virtual environment put it, or says what to do."""

from __future__ import annotations

import os
import sys

import pytest

from servohil.errors import ServohilError
from servohil.telemetry import rerun_view


def _fake_python(directory, with_viewer: bool) -> str:
    directory.mkdir()
    if with_viewer:
        viewer = directory / "rerun"
        viewer.write_text("#!/bin/sh\n")
        viewer.chmod(0o755)
    return str(directory / "python")


def test_the_viewer_beside_the_interpreter_is_found_without_path(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(sys, "executable", _fake_python(tmp_path / "venv-bin", True))
    assert rerun_view.viewer() == os.path.join(tmp_path, "venv-bin", "rerun")


def test_no_viewer_anywhere_is_one_line_suggesting_a_file(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.setattr(sys, "executable", _fake_python(tmp_path / "bare-bin", False))
    with pytest.raises(ServohilError, match=r"--rerun-save FILE\.rrd") as info:
        rerun_view.stream("servohil test", "x", spawn=True)
    assert "\n" not in str(info.value)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a display is Linux's X/Wayland")
def test_no_display_is_one_line_suggesting_a_file(tmp_path, monkeypatch):
    """A viewer that cannot open a window would leave the stream connecting to nobody."""
    monkeypatch.setattr(sys, "executable", _fake_python(tmp_path / "venv-bin", True))
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ServohilError, match=r"no display.*--rerun-save FILE\.rrd") as info:
        rerun_view.viewer()
    assert "\n" not in str(info.value)
