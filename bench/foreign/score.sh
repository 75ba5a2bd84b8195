#!/usr/bin/env bash
# Score an x0 results CSV on a foreign dataset with the official BOP toolkit (bop19 AR with VSD,
# MSSD, MSPD; optionally bop24 mAP), from a toolkit checkout outside the project.
#
#   bench/foreign/score.sh DATASET RESULTS.csv OUT [bop19|bop24]
#
# DATASET is the folder make_foreign.py wrote (named as a toolkit registry entry, e.g. .../lm).
# Environment: BOP_TOOLKIT (a checkout of thodan/bop_toolkit), PY (a Python with numpy<2, scipy,
# pypng, imageio, pillow, tqdm, vispy, pyopengl). OUT receives the toolkit's score files and
# scores.json (the numbers this script prints).
set -euo pipefail

dataset=$(realpath "$1")
results=$(realpath "$2")
out=$(mkdir -p "$3" && realpath "$3")
task=${4:-bop19}
: "${BOP_TOOLKIT:?set BOP_TOOLKIT to a bop_toolkit checkout}"
: "${PY:?set PY to the scoring Python}"
name=$(basename "$dataset")

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/bop/$name" "$work/results" "$work/bin"
# A shadow of the dataset: its files linked, and models_eval/ padded with stand-ins for the
# registry's object ids the set does not use (the toolkit's VSD workers load every one of them;
# no estimate or GT ever names them).
for f in "$dataset"/*; do
  [ "$(basename "$f")" = models_eval ] || ln -s "$f" "$work/bop/$name/"
done
mkdir "$work/bop/$name/models_eval"
ln -s "$dataset"/models_eval/obj_*.ply "$work/bop/$name/models_eval/"
PYTHONPATH="$BOP_TOOLKIT" "$PY" - "$dataset" "$work/bop/$name" "$name" <<'EOF'
import json, os, sys
from bop_toolkit_lib import dataset_params
src, dst, name = sys.argv[1:4]
info = json.load(open(os.path.join(src, "models_eval", "models_info.json")))
first = sorted(info, key=int)[0]
for obj_id in dataset_params.get_model_params("/nonexistent", name, "eval")["obj_ids"]:
    if str(obj_id) not in info:
        info[str(obj_id)] = info[first]
        os.symlink(os.path.join(src, "models_eval", f"obj_{int(first):06d}.ply"),
                   os.path.join(dst, "models_eval", f"obj_{obj_id:06d}.ply"))
json.dump(info, open(os.path.join(dst, "models_eval", "models_info.json"), "w"))
EOF
# The toolkit names the method and dataset from the file name: METHOD_DATASET-SPLIT.csv.
csv="x0_${name}-test.csv"
cp "$results" "$work/results/$csv"
# Its scripts start their stages with a bare `python`: point that at the scoring interpreter.
printf '#!/bin/sh\nexec %s "$@"\n' "$PY" > "$work/bin/python"
chmod +x "$work/bin/python"

export PATH="$work/bin:$PATH" PYTHONPATH="$BOP_TOOLKIT${PYTHONPATH:+:$PYTHONPATH}"
export BOP_PATH="$work/bop" BOP_RESULTS_PATH="$work/results" BOP_EVAL_PATH="$out"
export PYOPENGL_PLATFORM=egl EGL_PLATFORM=surfaceless

if [ "$task" = bop24 ]; then
  "$PY" "$BOP_TOOLKIT/scripts/eval_bop24_pose.py" --renderer_type=vispy \
    --result_filenames="$csv" --targets_filename=test_targets_bop24.json >"$out/toolkit.log" 2>&1 \
    || { tail -30 "$out/toolkit.log"; exit 1; }
  scores="$out/x0_${name}-test/scores_bop24.json"
else
  "$PY" "$BOP_TOOLKIT/scripts/eval_bop19_pose.py" --renderer_type=vispy \
    --result_filenames="$csv" --targets_filename=test_targets_bop19.json >"$out/toolkit.log" 2>&1 \
    || { tail -30 "$out/toolkit.log"; exit 1; }
  scores="$out/x0_${name}-test/scores_bop19.json"
fi
cp "$scores" "$out/scores.json"
"$PY" - "$out/scores.json" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
keys = [k for k in ("bop19_average_recall", "bop19_average_recall_mssd", "bop19_average_recall_mspd",
                    "bop19_average_recall_vsd", "bop24_mAP", "bop24_mAP_mssd", "bop24_mAP_mspd",
                    "bop19_average_time_per_image", "bop24_average_time_per_image") if k in s]
print("  ".join(f"{k}={s[k]:.4f}" for k in keys))
EOF
