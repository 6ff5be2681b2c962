"""The product code passes the type checker at the strictness pyproject.toml states."""

from __future__ import annotations

import subprocess
import sys

from tests.typecheck import REPO


def test_mypy_finds_no_error_in_the_product_code() -> None:
    run = subprocess.run(
        [sys.executable, str(REPO / "tests" / "typecheck.py")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stdout[-6000:] + run.stderr[-2000:]
    assert "Success: no issues found" in run.stdout, run.stdout[-2000:]
