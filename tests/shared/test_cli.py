"""The covgs command's dispatch: unknown names, and a reader that goes away."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from covgs_shared import cli

CHATTY = '''
def main(argv, prog):
    for i in range(200_000):
        print(f"line {i}")
    return 0
'''


def test_an_unknown_name_is_named(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli._dispatch({"known": ("x:y", "help")}, ["unknown"], "covgs t") == 2
    assert "unknown name 'unknown'" in capsys.readouterr().err


def test_a_reader_that_stops_early_gets_no_traceback_or_message(tmp_path: Path) -> None:
    (tmp_path / "chatty.py").write_text(CHATTY)
    code = ("import sys; from covgs_shared import cli; "
            "sys.exit(cli._dispatch({'talk': ('chatty:main', 'many lines')}, ['talk'], 'covgs'))")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=env)
    assert p.stdout is not None and p.stderr is not None
    assert p.stdout.readline() == b"line 0\n"
    p.stdout.close()  # as `| head -1` does
    err = p.stderr.read().decode()
    assert p.wait(timeout=30) == cli.EXIT_BROKEN_PIPE
    assert err == ""
