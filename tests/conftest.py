import os
import subprocess
import sys

import pytest


def run_cli(*args, env=None, cwd=None):
    """Run `python -m stbn.client.cli ARGS` in a subprocess; returns CompletedProcess."""
    full_env = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "stbn.client.cli", *map(str, args)],
                          capture_output=True, text=True, env=full_env, cwd=cwd, timeout=600)


@pytest.fixture
def cli():
    return run_cli
