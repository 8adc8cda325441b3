#!/usr/bin/env bash
# Rewrite constraints.txt from what .venv holds now: every installed distribution at its exact
# version, bevbuild itself left out. Run it after changing a dependency and installing it.
set -euo pipefail
cd "$(dirname "$0")/.."
{
  echo "# The exact set \`make\` and CI install (pip install -c constraints.txt -e '.[...]'),"
  echo "# so the demo is reproduced with the versions it was measured with. pyproject.toml"
  echo "# declares the compatible ranges; tests/test_packaging.py checks this set lies in them."
  echo "# Regenerate: scripts/lock.sh (torch's local label +cpu dropped: ==2.13.0 matches it)."
  .venv/bin/python -m pip freeze --exclude-editable --all \
    | grep -v -i -E '^(bevbuild|pip)(==| @)' \
    | sed -E 's/^(torch==[^+]+)\+cpu$/\1/' \
    | LC_ALL=C sort -f
} > constraints.txt.tmp
mv constraints.txt.tmp constraints.txt
