"""torch stays inside lsc.models: importing the package or the compiler core never loads it."""

from __future__ import annotations

import subprocess
import sys

CODE = """
import sys
import lsc.models
import lsc.compiler.importer, lsc.passes.base, lsc.ir.graph, lsc.ir.ort
print("torch" in sys.modules)
"""


def test_importing_lsc_models_package_and_core_does_not_import_torch():
    result = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"
