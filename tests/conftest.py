"""Shared fixtures, as pytest plugins: each area keeps its fixtures and helpers in
tests/fixtures/<area>.py (tests import the helpers from there: `from fixtures.bench import
bench_recipe`; `tests/` is on the path, pyproject.toml's `pythonpath`). The test folders
mirror the package: tests/<subpackage>/ for bevbuild/<subpackage>/, tests/test_<module>.py
for the core modules."""

pytest_plugins = [
    "fixtures.accumulate",
    "fixtures.bench",
    "fixtures.importing",
    "fixtures.inputs",
    "fixtures.model",
    "fixtures.world",
]
