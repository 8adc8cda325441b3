#!/usr/bin/env bash
# The installation checks of bevbuild's packaging, each in a fresh virtualenv under DIR
# (default: a new temporary folder):
#   locked  the built wheel with constraints.txt (the exact set), then `bevbuild -p tiny run`;
#   beside  a researcher's environment first (torch and numpy of other allowed versions, the
#           other declared lower bounds), then the wheel alone: none of them may be reinstalled,
#           and `bevbuild -p tiny run` must pass on them.
# Usage: scripts/check_install.sh [DIR] [locked|beside|all]. Needs the package index (or its
# local mirror) and several GB of disk for the beside check's torch.
set -euo pipefail
cd "$(dirname "$0")/.."
SRC=$PWD
DIR=${1:-$(mktemp -d -t bevbuild-install-XXXX)}
WHICH=${2:-all}
PYTHON=${PYTHON:-python3}
# The environment the wheel must install beside: torch and numpy other than the lock's, and
# the lower bounds pyproject.toml declares where an older release is at hand.
BESIDE=(
  torch==2.14.1 numpy==2.0.2 scipy==1.13.1 scikit-learn==1.6.1 matplotlib==3.10.9
  rich==13.9.4 pyarrow==25.0.1 pydantic==2.13.5 typer==0.27.2 gymnasium==1.3.0
  numcodecs==0.16.5 sentence-transformers==6.0.1
)
mkdir -p "$DIR"
echo "checking in $DIR"

rm -rf "$DIR/dist"
.venv/bin/python -m pip wheel -q --no-deps --no-build-isolation -w "$DIR/dist" "$SRC"
WHEEL=$(ls "$DIR"/dist/bevbuild-*.whl)
echo "wheel: $WHEEL"

smoke() {  # $1: a venv; runs the smoke recipe outside the source tree
  local venv=$1
  (cd "$DIR" && rm -rf "$venv-ws" && "$venv/bin/bevbuild" -w "$venv-ws" -p tiny run >"$venv-run.log" 2>&1) \
    || { tail -20 "$venv-run.log"; echo "FAIL: bevbuild -p tiny run in $venv"; exit 1; }
  grep -E "stages run|report:" "$venv-run.log"
  "$venv/bin/python" -c "import bevbuild, json, pathlib; r = bevbuild.Results.load(pathlib.Path('$venv-ws/reports/hvae')); print('tiny:', r)"
}

versions() {  # $1: a venv
  "$1/bin/python" -m pip list --format=freeze 2>/dev/null | grep -i -E '^(torch|numpy|scipy|zarr|kiss-icp|open3d|bevbuild)=='
}

if [[ $WHICH == all || $WHICH == locked ]]; then
  V=$DIR/locked
  rm -rf "$V" && $PYTHON -m venv "$V"
  "$V/bin/python" -m pip install -q -c "$SRC/constraints.txt" "$WHEEL"
  versions "$V"
  smoke "$V"
  echo "OK locked"
fi

if [[ $WHICH == all || $WHICH == beside ]]; then
  V=$DIR/beside
  rm -rf "$V" && $PYTHON -m venv "$V"
  "$V/bin/python" -m pip install -q "${BESIDE[@]}"
  "$V/bin/python" -m pip freeze >"$DIR/beside-before.txt"
  "$V/bin/python" -m pip install "$WHEEL" >"$DIR/beside-install.log" 2>&1
  "$V/bin/python" -m pip freeze | grep -v -i '^bevbuild' >"$DIR/beside-after.txt"
  if grep -i "uninstalling" "$DIR/beside-install.log"; then
    echo "FAIL: installing the wheel reinstalled the packages above"; exit 1
  fi
  for pin in "${BESIDE[@]}"; do
    grep -qix "$pin" "$DIR/beside-after.txt" || { echo "FAIL: $pin was replaced"; exit 1; }
  done
  if ! diff <(grep -v -i '^bevbuild' "$DIR/beside-before.txt") "$DIR/beside-after.txt" \
    | grep '^<'; then
    echo "nothing that was there before was reinstalled or changed"
  else
    echo "FAIL: the wheel changed the packages above"; exit 1
  fi
  versions "$V"
  smoke "$V"
  echo "OK beside"
fi
