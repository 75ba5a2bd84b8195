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
X0=${X0_BIN:-x0}
RUN=${X0_RUN:?set X0_RUN to the run folder made by x0 plan}
DB_ARGS=()
[ -n "${X0_DB:-}" ] && DB_ARGS=(--db "$X0_DB")
rm -f "$RUN/coordinator.json"
"$X0" coordinator --run "$RUN" "${DB_ARGS[@]}" --bind 0.0.0.0 --port 0 &
COORD=$!
stop() { kill -TERM "$COORD" 2>/dev/null; wait "$COORD"; scontrol requeue "$SLURM_JOB_ID"; exit 0; }
trap stop USR1
# Exit when the queue is drained and no worker is left: poll the status.
while kill -0 "$COORD" 2>/dev/null; do
  sleep 10 &
  wait $!
  if "$X0" status "$RUN" --json 2>/dev/null | grep -q '"pending": 0' && \
     "$X0" status "$RUN" --json 2>/dev/null | grep -q '"leased": 0'; then
    break
  fi
done
kill -TERM "$COORD" 2>/dev/null
wait "$COORD"
"$X0" status "$RUN"
