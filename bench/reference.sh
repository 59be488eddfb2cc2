#!/usr/bin/env bash
# The reference Diffusion Policy (real-stanford/diffusion_policy) beside autoil, for the
# side-by-side benchmarks (bench/train_step.py, bench/inference.py; `make bench` runs them
# against it when this has been run). Clones it into runs/reference/diffusion_policy (git-ignored,
# never imported by autoil itself) and installs what its low-dim policy imports into
# runs/reference/deps with `pip --target` (einops, diffusers 0.11.1, huggingface_hub < 0.26):
# nothing goes into .venv. Needs the network, or REF_URL pointing at a local clone.
#   bash bench/reference.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
REF=${REF:-runs/reference/diffusion_policy}
DEPS=${DEPS:-runs/reference/deps}
REF_URL=${REF_URL:-https://github.com/real-stanford/diffusion_policy}
REF_COMMIT=${REF_COMMIT:-5ba07ac6661db573af695b419a7947ecb704690f}
mkdir -p "$(dirname "$REF")"
if [ ! -d "$REF/diffusion_policy" ]; then
  git clone -q "$REF_URL" "$REF" || test -d "$REF/diffusion_policy"  # a partial checkout will do
  git -C "$REF" checkout -q "$REF_COMMIT" 2>/dev/null || echo "note: commit $REF_COMMIT not found; using the clone's HEAD $(git -C "$REF" rev-parse --short HEAD)"
fi
if [ ! -d "$DEPS/diffusers" ]; then
  "$PY" -m pip install -q --target "$DEPS" einops "diffusers==0.11.1" "huggingface_hub<0.26"
fi
echo "reference at $REF ($(git -C "$REF" rev-parse --short HEAD)), its dependencies in $DEPS"
