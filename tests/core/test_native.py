"""core.native: what C code writes on file descriptors 1 and 2 goes to a file, or nowhere,
for a block, and everything is put back after."""

import os
import sys

import pytest

from vpsim.core.native import native_output_to


def test_native_output_goes_to_the_log_and_python_stderr_does_not(tmp_path, capfd,
                                                                  monkeypatch):
    path = tmp_path / "native.log"
    with open(2, "w", closefd=False) as stderr:  # Python's stderr on fd 2, as in a terminal
        monkeypatch.setattr(sys, "stderr", stderr)
        with native_output_to(path, keep_python_stderr=True):
            os.write(2, b"native\n")
            print("a progress bar", file=sys.stderr, flush=True)
    assert path.read_text() == "native\n"
    assert "a progress bar" in capfd.readouterr().err


def test_native_output_can_be_dropped_and_is_put_back(capfd):
    with native_output_to(os.devnull, (1,)):
        os.write(1, b"a banner\n")
    os.write(1, b"after\n")
    out = capfd.readouterr().out
    assert "a banner" not in out and "after" in out


def test_descriptors_are_put_back_when_the_block_fails(tmp_path, capfd):
    with pytest.raises(RuntimeError), native_output_to(tmp_path / "log", (2,)):
        os.write(2, b"logged\n")
        raise RuntimeError("the native call failed")
    os.write(2, b"on stderr again\n")
    assert (tmp_path / "log").read_text() == "logged\n"
    assert "on stderr again" in capfd.readouterr().err
