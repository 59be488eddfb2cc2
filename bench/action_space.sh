#!/usr/bin/env bash
# Delta actions against absolute pose targets (issue 16): the same scripted Lift demonstrations
# recorded in both action spaces (the same motions: tests/actors/test_action_space.py), one
# Diffusion Policy per space (configs/lift_smoke.toml's network and [train], 1000 steps at batch
# 128), the absolute one with its rotation as 6-D (the reference's setting) and as axis-angle,
# each evaluated on the same seeded trials through `autoil eval`. Resumable: a step whose output
# exists is skipped. Logs and results under $OUT (default runs/bench-action-space).
#   bash bench/action_space.sh        # ~30 min on a 2-vCPU machine
set -euo pipefail
OUT=${OUT:-runs/bench-action-space}
PY=${PY:-.venv/bin/python}
DEMOS=${DEMOS:-20}
STEPS=${STEPS:-1000}
TRIALS=${TRIALS:-100}
SEED=${SEED:-500000}
mkdir -p "$OUT"
autoil() { "$PY" -m autoil.cli "$@"; }
for space in delta absolute; do
  if [ ! -f "$OUT/demos-$space.json" ]; then
    rm -rf "$OUT/demos-$space"
    autoil demo --env Lift --episodes "$DEMOS" --out "$OUT/demos-$space" --seed 0 \
      --action-space "$space" | tail -1 > "$OUT/demos-$space.tmp"
    mv "$OUT/demos-$space.tmp" "$OUT/demos-$space.json"
  fi
done
run() {  # name space rotation
  local name=$1 space=$2 rotation=$3
  if [ ! -f "$OUT/$name.eval.json" ]; then
    local t0=$SECONDS
    autoil train --root "$OUT/demos-$space" --config configs/lift_smoke.toml --out "$OUT/$name" \
      --steps "$STEPS" --set "policy.action_rotation=\"$rotation\"" --set "policy.name=\"$name\"" \
      --no-progress > "$OUT/$name.train.log" 2>&1
    echo "train_wall_s $((SECONDS - t0))" >> "$OUT/$name.train.log"
    local ckpt
    ckpt=$(ls -t "$OUT/$name"/checkpoints/*.safetensors | head -1)
    autoil eval --checkpoint "$ckpt" --env Lift --trials "$TRIALS" --seed "$SEED" --actors 2 \
      --json 2> "$OUT/$name.eval.log" > "$OUT/$name.eval.tmp"
    mv "$OUT/$name.eval.tmp" "$OUT/$name.eval.json"
  fi
  "$PY" -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[2], r['successes'], '/', r['trials'], r['ci95'])" \
    "$OUT/$name.eval.json" "$name"
}
run delta-axis_angle delta axis_angle
run absolute-rotation_6d absolute rotation_6d
run absolute-axis_angle absolute axis_angle
"$PY" - "$OUT" <<'PY'
import json, sys
from pathlib import Path
from autoil.results.stats import compare, sentence
out = Path(sys.argv[1])
res = {n: json.loads((out / f"{n}.eval.json").read_text()) for n in
       ("delta-axis_angle", "absolute-rotation_6d", "absolute-axis_angle")}
trials = {n: {t["seed"]: bool(t["success"]) for t in r["per_trial"]} for n, r in res.items()}
pairs = [("delta-axis_angle", "absolute-rotation_6d"), ("delta-axis_angle", "absolute-axis_angle"),
         ("absolute-axis_angle", "absolute-rotation_6d")]
summary = {n: {k: r[k] for k in ("successes", "trials", "ci95")} for n, r in res.items()}
summary["paired"] = [compare(trials[a], trials[b], first_name=a, second_name=b) for a, b in pairs]
(out / "summary.json").write_text(json.dumps(summary, indent=1))
for cmp in summary["paired"]:
    print(sentence(cmp))
PY
