"""eval's public API: ``eval.__all__`` (imported on first use) and each module's ``__all__``."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest
from _badinput_util import ROOT

import eval as eval_pkg

MODULES = sorted(
    p.relative_to(ROOT).with_suffix("").as_posix().replace("/", ".").removesuffix(".__init__")
    for p in (ROOT / "eval").rglob("*.py")
    if p.name != "__main__.py"
)


@pytest.mark.parametrize("name", eval_pkg.__all__)
def test_every_public_name_resolves_to_its_module(name):
    obj = getattr(eval_pkg, name)
    module = importlib.import_module(eval_pkg._MODULE_OF[name])
    assert obj is getattr(module, name) and name in module.__all__


@pytest.mark.parametrize("module", MODULES)
def test_every_module_lists_what_it_exports(module):
    m = importlib.import_module(module)
    assert isinstance(m.__all__, list), module
    missing = [n for n in m.__all__ if not hasattr(m, n)]
    assert not missing, missing


def test_importing_eval_stays_light():
    code = "import sys, eval; print('torch' in sys.modules, 'eval.views' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
