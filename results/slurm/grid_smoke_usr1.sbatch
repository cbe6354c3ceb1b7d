#!/bin/bash
#SBATCH --job-name=nco-grid
#SBATCH --array=0-0
#SBATCH --time=00:20:00
#SBATCH --cpus-per-task=1
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --signal=B:USR1@120
#SBATCH --output=/tmp/gs3/slurm/%A_%a.out
# Written by: python -m benchmarks.grid --scale smoke --root /tmp/gs3 --only algo=pomo env=tsp10 seed=42 table=epoch-matched '--flags=--train-size 25600' --slurm /tmp/gs3.sbatch --slurm-gres '' --slurm-cpus 1 --slurm-time 00:20:00
# Task i trains run i of the grid's plan (python -m benchmarks.grid ... --index i). 120 s before the
# time limit Slurm sends SIGUSR1 to this shell, which sends SIGTERM to the run: it saves last.pt and
# exits, and the task requeues itself; started again, it resumes from last.pt (a finished run exits at
# once). scancel's SIGTERM is passed on the same way, without a requeue: the task stops for good.
cd /work/main
/root/.pyenv/versions/3.11.7/bin/python -m benchmarks.grid --root /tmp/gs3 --scale smoke --only algo=pomo env=tsp10 seed=42 table=epoch-matched '--flags=--train-size 25600' --index "$SLURM_ARRAY_TASK_ID" &
child=$!
stop_run() {
  kill -TERM "$child" 2>/dev/null
  wait "$child"
}
requeue() {
  stop_run
  echo "time limit near: last.pt saved, requeueing ${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"
  scontrol requeue "${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"
  exit 0
}
trap requeue USR1
trap 'stop_run; exit 143' TERM
wait "$child"  # a signal interrupts this wait and runs its trap
exit $?
