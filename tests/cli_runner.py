"""Run ``llmppo`` in this process through its console entry point, ``pipeline.cli.run``.

``typer.testing.CliRunner.invoke(app)`` would see our errors as raised exceptions: the
mapping to exit codes (0 ok, 1 failed run, 2 bad usage or bad input) lives in ``run``.
Click's runner, which Typer's wraps, still does the isolation: argv, environment, separate
stdout and stderr, SystemExit to an exit code.
"""

from __future__ import annotations

import sys
from pathlib import Path

from click.testing import CliRunner, Result


class EntryPoint:
    """``pipeline.cli.run`` as CliRunner sees a command: argv in, SystemExit out."""

    name = "llmppo"

    def main(self, args=(), prog_name="llmppo", **_):
        from pipeline import cli

        saved = sys.argv
        sys.argv = [prog_name, *args]
        try:
            cli.run()
        finally:
            sys.argv = saved
            cli.STATE["debug"] = False


def llmppo(home: Path | None, *args: str) -> Result:
    """``llmppo ARGS`` with LLMPPO_HOME=home (unset: the default); stdout and stderr apart."""
    env = {"LLMPPO_HOME": str(home)} if home is not None else {}
    return CliRunner().invoke(EntryPoint(), list(args), env=env, catch_exceptions=False)
