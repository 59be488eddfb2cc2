#!/usr/bin/env bash
# IDQL beside Diffusion Policy on the same scripted Lift demos (successes *and* failures) and
# the same seeded trials (issue 20): DP on the successes only, SUB (DP on successes + failures)
# and IDQL (its DP actor on all, its critic ranking K proposals). Resumable: every step skips
# what its output already holds. Logs and results under $OUT (default runs/bench-idql).
# IDQL's critic is also trained for 1500 steps (idql-1500), and both IDQL checkpoints are
# evaluated with one proposal (--set num_samples=1: the actor alone) to isolate the critic.
#   bash bench/idql_lift.sh            # ~4 h on a 2-vCPU machine (IDQL decides 3x slower)
set -euo pipefail
OUT=${OUT:-runs/bench-idql}
PY=${PY:-.venv/bin/python}
DEMOS=${DEMOS:-16}
STEPS=${STEPS:-600}
TRIALS=${TRIALS:-100}
mkdir -p "$OUT"
autoil() { "$PY" -m autoil.cli "$@"; }
exec 8>"$OUT/demos.lock"
flock 8
if [ ! -f "$OUT/demos.done" ]; then
  rm -rf "$OUT/demos"
  # quality 0.3 and a 100-step cut: slow, hesitant demonstrations, about half of them too slow
  autoil demo --env Lift --episodes "$DEMOS" --out "$OUT/demos" --quality 0.3 --seed 0 \
    --max-steps 100 | tail -1 > "$OUT/demos.json"
  touch "$OUT/demos.done"
fi
flock -u 8
mkdir -p "$OUT/successes"
"$PY" - "$OUT" <<'PY'
import shutil, sys
from pathlib import Path
from episodes.format import read_meta
out = Path(sys.argv[1])
for p in sorted((out / "demos").glob("*.mcap")):
    if read_meta(p).env_success:
        shutil.copy(p, out / "successes" / p.name)
PY
# Each step holds a lock on its output, so two runners share the work on a 2-core machine:
#   bash bench/idql_lift.sh & REVERSE=1 bash bench/idql_lift.sh
train() {  # name root config
  exec 9>"$OUT/$1.lock"
  flock 9
  if [ ! -f "$OUT/$1.done" ]; then
    /usr/bin/time -f "%e s wall" -o "$OUT/$1.time" "$PY" -m autoil.cli train --root "$2" \
      --config "$3" --out "$OUT/$1" --steps "$STEPS" --no-progress > "$OUT/$1.log" 2>&1
    touch "$OUT/$1.done"
  fi
  flock -u 9
}
evaluate() {  # name [run [trials [autoil eval flags...]]]: run defaults to name
  local name=$1 run=${2:-$1} trials=${3:-$TRIALS}
  shift $(( $# < 3 ? $# : 3 ))
  exec 9>"$OUT/eval-$name.lock"
  flock 9
  ck=$(ls "$OUT/$run/checkpoints/"*.safetensors | sort | tail -1)
  if [ ! -f "$OUT/eval-$name.json" ]; then
    /usr/bin/time -f "%e s wall" -o "$OUT/eval-$name.time" "$PY" -m autoil.cli eval \
      --checkpoint "$ck" --env Lift --trials "$trials" --seed 500000 --json "$@" \
      > "$OUT/eval-$name.tmp" 2> "$OUT/eval-$name.log"
    mv "$OUT/eval-$name.tmp" "$OUT/eval-$name.json"
  fi
  flock -u 9
}
NAMES="dp-successes dp-sub idql idql-1500"
[ -n "${REVERSE:-}" ] && NAMES="idql-1500 idql dp-sub dp-successes"
for n in $NAMES; do
  case $n in
    dp-successes) train dp-successes "$OUT/successes" configs/lift_smoke.toml ;;
    dp-sub) train dp-sub "$OUT/demos" configs/lift_smoke.toml ;;
    idql) train idql "$OUT/demos" configs/lift_idql.toml ;;
    # the critic's losses flatten only after ~1100 steps (losses/q, losses/v in its metrics)
    idql-1500) STEPS=1500 train idql-1500 "$OUT/demos" configs/lift_idql.toml ;;
  esac
done
for n in $NAMES; do evaluate "$n"; done
# the critic's part: the same checkpoints with one proposal (their Diffusion Policy actor alone)
evaluate idql-k1 idql 30 --set num_samples=1
evaluate idql-1500-k1 idql-1500 "$TRIALS" --set num_samples=1
"$PY" - "$OUT" <<'PY'
import json, sys
from pathlib import Path
from autoil.results import stats
out = Path(sys.argv[1])
runs = {}
for n in ("dp-successes", "dp-sub", "idql", "idql-k1", "idql-1500", "idql-1500-k1"):
    ev = json.loads((out / f"eval-{n}.json").read_text())
    runs[n] = {t["seed"]: t["success"] for t in ev["per_trial"]}
    print(f"{n}: {ev['successes']}/{ev['trials']} = {ev['success_rate']:.2f} {ev['ci95']} "
          f"stages {ev['stages']} {ev.get('overrides') or ''}")
for a, b in (("dp-successes", "idql"), ("dp-sub", "idql"), ("dp-successes", "dp-sub"),
             ("idql-k1", "idql"), ("idql-1500-k1", "idql-1500"), ("dp-sub", "idql-1500"),
             ("dp-sub", "idql-1500-k1"), ("dp-successes", "idql-1500")):
    print(stats.sentence(stats.compare(runs[a], runs[b], first_name=a, second_name=b)))
PY
