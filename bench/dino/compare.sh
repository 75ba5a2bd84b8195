#!/usr/bin/env bash
# The built-in descriptor against DINOv2 on one BOP dataset, with the user's weights: each is
# planned, run (onboarding every object, evaluating every test scene), merged and scored with
# `x0 eval`, in its own run folder; the two scores are printed side by side.
#
#   bash bench/dino/compare.sh DATASET WEIGHTS OUT [extra x0 plan options...]
#   e.g. bash bench/dino/compare.sh /data/bop/ycbv dinov2_vits14_pretrain.pth /scratch/cmp \
#          --onboard-iterations 1000 --onboard-downscale 2 --workers 1
#
# X0 names the binary (default: x0 on PATH); X0_BACKEND (the workers' backend) and the plan
# options pass through. DINO_ARGS adds options to the DINOv2 run alone, e.g.
#   DINO_ARGS="--grid shifted --pca 64 --template-size 224" bash bench/dino/compare.sh ...
set -euo pipefail
if [[ $# -lt 3 ]]; then
  sed -n '2,13p' "$0"
  exit 2
fi
DATASET=$1
WEIGHTS=$2
OUT=$3
shift 3
X0=${X0:-x0}

mkdir -p "$OUT"
for features in gradient dinov2; do
  run="$OUT/$features"
  args=()
  if [[ $features == dinov2 ]]; then
    # shellcheck disable=SC2206 # DINO_ARGS is a list of options, split on purpose.
    args=(--features dinov2 --weights "$WEIGHTS" ${DINO_ARGS:-})
  fi
  echo "== $features" >&2
  "$X0" run --run "$run" --dataset "$DATASET" "${args[@]}" "$@"
  "$X0" merge "$run"
  for csv in "$run"/results/*.csv; do
    "$X0" eval "$csv" --dataset "$DATASET" --json >"$run/eval.json"
  done
done
python3 - "$OUT" <<'PY'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
for f in ("gradient", "dinov2"):
    s = json.loads((out / f / "eval.json").read_text())["scores"]
    print(f"{f:9s}", " ".join(f"{k}={v:.3f}" for k, v in s.items() if isinstance(v, float)))
PY
