#!/bin/bash
# Workers as a job array, one GPU per task, reading RUN/coordinator.json (written by
# x0-coordinator.sbatch). On USR1 (120 s before the time limit) the task's worker drains (its
# job is released, not failed, and resumes from its checkpoint elsewhere) and the task requeues
# itself; on TERM (preemption, scancel) it drains and ends.
#
#   X0_RUN="$SCRATCH/x0/hopev2" sbatch --array=0-15%8 slurm/x0-workers-array.sbatch
#SBATCH --job-name=x0-workers
#SBATCH --ntasks=1
#SBATCH --gpus=1
#SBATCH --cpus-per-task=4
#SBATCH --time=04:00:00
#SBATCH --requeue
#SBATCH --signal=B:USR1@120
#SBATCH --output=x0-worker-%A_%a.out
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
"${X0[@]}" worker --run "$RUN" --grace "${X0_GRACE:-90}" &
W=$!
REQUEUE=0
trap 'REQUEUE=1; kill -USR1 "$W" 2>/dev/null' USR1
trap 'kill -USR1 "$W" 2>/dev/null' TERM
wait "$W"
# A trap interrupts the first wait; wait again for the worker's own exit code.
wait "$W"
STATUS=$?
if [ "$REQUEUE" = 1 ]; then
  echo "x0-workers: USR1: drained, requeueing task ${SLURM_ARRAY_TASK_ID:-?} (job ${SLURM_JOB_ID})"
  scontrol requeue "$SLURM_JOB_ID"
  exit 0
fi
exit "$STATUS"
