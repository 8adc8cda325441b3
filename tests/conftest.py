"""Shared fixtures. Each area keeps its fixtures in tests/_fixtures_<area>.py; they are all
loaded here so any test can use them."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

_here = Path(__file__).parent
for _path in sorted(_here.glob("_fixtures_*.py")):
    _spec = importlib.util.spec_from_file_location(_path.stem, _path)
    _module = importlib.util.module_from_spec(_spec)
    sys.modules[_path.stem] = _module
    _spec.loader.exec_module(_module)
    globals().update({k: v for k, v in vars(_module).items() if not k.startswith("__")})
