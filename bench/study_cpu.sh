#!/usr/bin/env bash
# The shipped CPU study grids (configs/study/), one after another, each resumable: run it again
# after an interruption and it continues where it stopped. Tables: runs/study/<grid>/results.md;
# docs/STUDY.md has what they produced on the project's machine.
#   bench/study_cpu.sh [GRID ...]      default: scales strategies rounds
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(scales strategies rounds)
for name in "${names[@]}"; do
  out=runs/study/lift-$name
  resume=(); [ -f "$out/experiment.json" ] && resume=(--resume)
  echo "== $(date +%T) lift_$name.toml -> $out ${resume[*]}"
  start=$(date +%s)
  "$PY" -m autoil.cli experiment "configs/study/lift_$name.toml" --out "$out" "${resume[@]}"
  echo "== $(date +%T) lift_$name done in $(( $(date +%s) - start )) s"
done
