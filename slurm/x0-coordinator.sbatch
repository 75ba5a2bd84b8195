#!/bin/bash
# The coordinator as a small CPU job, for runs whose workers come as a job array
# (x0-workers-array.sbatch). It publishes RUN/coordinator.json (host and port) on the shared
# file system; the workers read it. The queue database is on this node's $TMPDIR.
#
#   X0_RUN="$SCRATCH/x0/hopev2" sbatch slurm/x0-coordinator.sbatch
#SBATCH --job-name=x0-coordinator
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=2
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --signal=B:USR1@120
#SBATCH --output=x0-coordinator-%j.out
#SBATCH --open-mode=append
set -uo pipefail
# x0 itself, or x0 inside an Apptainer image (X0_CONTAINER, set by `x0 slurm submit
# --container`): `apptainer exec` with the GPU flag (X0_CONTAINER_GPU: --nv, --rocm or empty)
# and the run folder, the dataset and this node's $TMPDIR bound (X0_BINDS, comma-separated).
if [ -n "${X0_CONTAINER:-}" ]; then
  X0=(apptainer exec ${X0_CONTAINER_GPU:-} --bind "${X0_BINDS:+$X0_BINDS,}${TMPDIR:-/tmp}" "$X0_CONTAINER" x0)
else
  X0=("${X0_BIN:-x0}")
fi
RUN=${X0_RUN:?set X0_RUN to the run folder made by x0 plan}
DB_ARGS=()
[ -n "${X0_DB:-}" ] && DB_ARGS=(--db "$X0_DB")
rm -f "$RUN/coordinator.json"
"${X0[@]}" coordinator --run "$RUN" "${DB_ARGS[@]}" --bind 0.0.0.0 --port 0 &
COORD=$!
stop() { kill -TERM "$COORD" 2>/dev/null; wait "$COORD"; scontrol requeue "$SLURM_JOB_ID"; exit 0; }
trap stop USR1
# Exit when the queue is drained and no worker is left: poll the status.
while kill -0 "$COORD" 2>/dev/null; do
  sleep 10 &
  wait $!
  if "${X0[@]}" status "$RUN" --json 2>/dev/null | grep -q '"pending": 0' && \
     "${X0[@]}" status "$RUN" --json 2>/dev/null | grep -q '"leased": 0'; then
    break
  fi
done
kill -TERM "$COORD" 2>/dev/null
wait "$COORD"
"${X0[@]}" status "$RUN"
