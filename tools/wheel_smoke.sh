#!/usr/bin/env bash
# An installed wheel needs no checkout: build the wheel, install it into a fresh venv outside the checkout,
# and run a smoke from an empty temporary directory (scenarios by name, a 20 s headless run, the version).
set -euo pipefail
cd "$(dirname "$0")/.."
work=$(mktemp -d /tmp/tprl-wheel-smoke.XXXXXX)
trap 'rm -rf "$work"' EXIT

python -m build --wheel --outdir "$work/dist" . >"$work/build.log" 2>&1 || { cat "$work/build.log"; exit 1; }
wheel=$(ls "$work"/dist/tprl_sumo-*.whl)
python -m venv "$work/venv"
# torch==2.13.0 first: the CPU build on this disk, before the wheel's deps could pull a CUDA one
{ "$work/venv/bin/pip" install torch==2.13.0 && "$work/venv/bin/pip" install "$wheel"; } >"$work/pip.log" 2>&1 \
    || { tail -50 "$work/pip.log"; exit 1; }

mkdir "$work/cwd" && cd "$work/cwd"
tprl="$work/venv/bin/tprl"
"$tprl" --version
"$tprl" scenario check oval_train crossroad_test
"$tprl" scenario run oval_train --policy rule --duration 20 --no-progress
"$work/venv/bin/python" -c "import tprl_sumo, sys; assert 'site-packages' in tprl_sumo.__file__, tprl_sumo.__file__"
echo "wheel smoke: ok ($(basename "$wheel"))"
