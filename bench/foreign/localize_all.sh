#!/usr/bin/env bash
# Localise every test scene of a dataset with `x0 localize` against an existing onboarding,
# join the scenes' CSVs and print the mean time per image.
#
#   bench/foreign/localize_all.sh X0 DATASET ONBOARDING OUT [x0 localize options...]
#
# e.g. ... --oracle-masks, or --eval-config tuned.json. OUT/x0_NAME-test.csv is the joined file and
# OUT/scene_N/ each scene's results.csv, routes.jsonl and stats.json.
set -euo pipefail
x0=$(realpath "$1"); dataset=$2; onboarding=$3; out=$4; shift 4
mkdir -p "$out"
name=$(basename "$(realpath "$dataset")")
joined="$out/x0_${name}-test.csv"
first=1
for scene in "$dataset"/test/*/; do
  id=$((10#$(basename "$scene")))
  "$x0" localize --dataset "$dataset" --scene "$id" --onboarding "$onboarding" \
    --out "$out/scene_$id" "$@" 2>"$out/scene_$id.log" || { tail -5 "$out/scene_$id.log"; exit 1; }
  # awk ends every row with a newline, whether or not the scene's file does
  if [ $first = 1 ]; then awk 'NR == 1' "$out/scene_$id/results.csv" > "$joined.tmp"; first=0; fi
  awk 'FNR > 1' "$out/scene_$id/results.csv" >> "$joined.tmp"
done
mv "$joined.tmp" "$joined"
python3 - "$joined" <<'EOF'
import csv, sys
times = {}
for r in csv.DictReader(open(sys.argv[1])):
    times[(r["scene_id"], r["im_id"])] = float(r["time"])
print(f"{len(times)} images, {sum(times.values()) / max(len(times), 1):.2f} s/image")
EOF
