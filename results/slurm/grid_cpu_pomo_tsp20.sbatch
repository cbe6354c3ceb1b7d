#!/bin/bash
#SBATCH --job-name=nco-grid
#SBATCH --array=0-0
#SBATCH --time=00:20:00
#SBATCH --cpus-per-task=1
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --signal=B:TERM@120
#SBATCH --output=/tmp/gs/slurm/%A_%a.out
# Written by: python -m benchmarks.grid --scale cpu --root /tmp/gs --only algo=pomo env=tsp20 seed=42 table=epoch-matched --slurm /tmp/gs.sbatch --slurm-gres '' --slurm-cpus 1 --slurm-time 00:20:00
# Task i trains run i of the grid's plan (python -m benchmarks.grid ... --index i). 120 s before the
# time limit Slurm sends SIGTERM to this shell, which passes it on: the run saves last.pt and exits;
# the task then requeues itself and, started again, resumes from last.pt. A finished run exits at once.
cd /work/main
/root/.pyenv/versions/3.11.7/bin/python -m benchmarks.grid --root /tmp/gs --scale cpu --only algo=pomo env=tsp20 seed=42 table=epoch-matched --index "$SLURM_ARRAY_TASK_ID" &
child=$!
requeue() {
  kill -TERM "$child" 2>/dev/null
  wait "$child"
  echo "SIGTERM: last.pt saved, requeueing ${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"
  scontrol requeue "${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"
  exit 0
}
trap requeue TERM
wait "$child"  # a SIGTERM interrupts this wait and runs requeue
