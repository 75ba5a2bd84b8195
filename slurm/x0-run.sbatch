#!/bin/bash
# One allocation for a whole x0 run: the batch step runs the coordinator (queue database on
# node-local $TMPDIR), and `srun` starts one worker per task, one GPU each. Before the time
# limit Slurm sends USR1 (120 s ahead): the trap drains the workers (their current jobs are
# released, not failed), the coordinator snapshots the queue into RUN/snapshots and exits, and
# the job requeues itself; the restarted job (SLURM_RESTART_COUNT > 0) resumes from there.
#
#   x0 plan --run "$SCRATCH/x0/hopev2" --dataset "$SCRATCH/bop/hopev2" --task bop24
#   X0_RUN="$SCRATCH/x0/hopev2" sbatch --ntasks=8 --gpus-per-task=1 slurm/x0-run.sbatch
#
# or let `x0 slurm submit RUN --gpus 8` fill in the header. Environment: X0_RUN (required),
# X0_BIN (default: x0 on PATH), X0_CONTAINER (an Apptainer image to run x0 in), X0_DB (default: the run's queue under this node's $TMPDIR),
# X0_GRACE (seconds a worker's job may finish after USR1, default 90).
#SBATCH --job-name=x0-run
#SBATCH --ntasks=2
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=1
#SBATCH --time=04:00:00
#SBATCH --requeue
#SBATCH --signal=B:USR1@120
#SBATCH --output=x0-run-%j.out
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
# The queue database: X0_DB, else the run's default on this node's $TMPDIR (restored from
# RUN/snapshots/ when this node has none).
DB_ARGS=()
[ -n "${X0_DB:-}" ] && DB_ARGS=(--db "$X0_DB")
GRACE=${X0_GRACE:-90}
echo "x0-run: job ${SLURM_JOB_ID} restart ${SLURM_RESTART_COUNT:-0} on $(hostname), ${SLURM_NTASKS} workers, run ${RUN}"

# The coordinator (restores RUN/snapshots/ if this node has no database yet).
rm -f "$RUN/coordinator.json"
"${X0[@]}" coordinator --run "$RUN" "${DB_ARGS[@]}" --bind 0.0.0.0 --port 0 &
COORD=$!
for _ in $(seq 1 600); do
  [ -s "$RUN/coordinator.json" ] && break
  kill -0 "$COORD" 2>/dev/null || { echo "x0-run: the coordinator failed to start" >&2; exit 1; }
  sleep 0.1
done

drain() {
  echo "x0-run: USR1: draining workers, snapshotting, requeueing"
  kill -USR1 "$SRUN" 2>/dev/null
  wait "$SRUN"
  kill -TERM "$COORD" 2>/dev/null
  wait "$COORD"
  scontrol requeue "$SLURM_JOB_ID"
  exit 0
}
trap drain USR1

# Workers: one per task and GPU; run in the background so the trap fires at once.
srun --ntasks="$SLURM_NTASKS" --gpus-per-task=1 --kill-on-bad-exit=0 "${X0[@]}" worker --run "$RUN" --grace "$GRACE" &
SRUN=$!
wait "$SRUN"
STATUS=$?
# `wait` returns early when the trap runs; the trap exits the script itself.
kill -TERM "$COORD" 2>/dev/null
wait "$COORD"
"${X0[@]}" status "$RUN"
exit "$STATUS"
