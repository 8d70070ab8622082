"""The layers of DESIGN section 2: each top-level package imports alone, and the
import-linter contracts hold."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from tests.conftest import ROOT


@pytest.mark.parametrize(
    "package", ["semslam", "perception", "mapping", "datasets_synthetic", "semslam.core"]
)
def test_package_imports_in_a_fresh_interpreter(package: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", f"import {package}"], capture_output=True, text=True, cwd=ROOT
    )
    assert proc.returncode == 0, proc.stderr


def test_import_semslam_does_not_pull_in_the_facade_or_heavy_libraries() -> None:
    code = (
        "import sys, semslam, perception; "
        "bad = [m for m in ('semslam.cli.main', 'semslam.config', 'gtsam', 'open3d', 'cv2', 'mapping') if m in sys.modules]; "
        "print(','.join(bad))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ""


def test_import_linter_contracts_are_kept() -> None:
    exe = shutil.which("lint-imports", path=str(ROOT / ".venv" / "bin")) or shutil.which(
        "lint-imports"
    )
    if exe is None:
        pytest.skip("lint-imports not installed")
    proc = subprocess.run([exe], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_lazy_facade_exports_resolve() -> None:
    import semslam

    assert semslam.load_run.__name__ == "load_run"
    with pytest.raises(AttributeError):
        _ = semslam.no_such_name  # type: ignore[attr-defined]
