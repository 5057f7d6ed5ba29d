#!/bin/bash
# One sweep worker over a queue file, for long re-runs on a small machine (issue 20's re-runs).
#
#   setsid nohup tools/queue.sh QUEUE WORKTREE NAME [RUNS_ROOT] > NAME.out 2>&1 &
#
# Pops the first line of QUEUE (under flock, so several workers can share a queue) and runs it
# from WORKTREE, a git worktree pinned at the commit the runs should be trained with:
#   "GRID TASK METHOD SEED"  ->  safer-lit sweep --budget small --grid GRID --tasks TASK
#                                --methods METHOD --seeds SEED --workers 1
#   "CMD shell words..."     ->  that shell command, run in WORKTREE
# with PYTHONPATH=WORKTREE/src, SAFER_LIT_RUNS=RUNS_ROOT (default /work/runs) and one BLAS/OMP
# thread, until QUEUE is empty. Each start and end (with its exit status) goes to
# $(dirname QUEUE)/queue.log. A killed worker loses only the line it was running; the sweep
# resumes that run from its checkpoint when the line is queued again. Keep finished runs with
# `.venv/bin/python tools/reruns.py keep RUNS_ROOT` and commit them.
set -u
Q=$1; WT=$2; NAME=$3; RUNS=${4:-/work/runs}
LOG=$(dirname "$Q")/queue.log
SAFER_LIT=$(cd "$(dirname "$0")/.." && pwd)/.venv/bin/safer-lit
export SAFER_LIT_RUNS=$RUNS OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
while true; do
  line=$(flock "$Q.lock" bash -c "head -n1 '$Q'; sed -i 1d '$Q'")
  [ -z "$line" ] && { echo "$(date -u +%FT%T) $NAME queue empty" >> "$LOG"; break; }
  echo "$(date -u +%FT%T) $NAME start $line" >> "$LOG"
  if [[ "$line" == CMD* ]]; then
    (cd "$WT" && PYTHONPATH=$WT/src bash -c "${line#CMD }"); rc=$?
  else
    read -r grid task method seed <<< "$line"
    (cd "$WT" && PYTHONPATH=$WT/src "$SAFER_LIT" sweep --budget small --grid "$grid" \
        --tasks "$task" --methods "$method" --seeds "$seed" --workers 1); rc=$?
  fi
  echo "$(date -u +%FT%T) $NAME end rc=$rc $line" >> "$LOG"
done
