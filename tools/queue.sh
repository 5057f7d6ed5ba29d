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
#
#   tools/queue.sh --killed [LOG]
#
# prints the lines whose last event in LOG (default /work/scratch/queue.log) is a start: the
# jobs a killed worker was running (a worker dies with the session that started it; its run's
# checkpoint stays). Put them back at the head of a queue to resume those runs. It refuses
# while any worker runs, since a running job's line also ends in a start.
set -u
if [ "${1:-}" = "--killed" ]; then
  LOG=${2:-/work/scratch/queue.log}
  if pgrep -f "tools/queue.sh /" > /dev/null; then
    echo "queue.sh --killed: a worker is still running (pgrep -fa tools/queue.sh)" >&2; exit 1
  fi
  # "<time> <name> start <line>" / "<time> <name> end rc=<n> <line>"; other lines are notes.
  awk '$3 == "start" { l = $0; sub(/^[^ ]+ [^ ]+ start /, "", l); last[l] = "start"; order[l] = NR }
       $3 == "end"   { l = $0; sub(/^[^ ]+ [^ ]+ end rc=[^ ]+ /, "", l); last[l] = "end" }
       END { for (l in last) if (last[l] == "start") print order[l] "\t" l }' "$LOG" \
    | sort -n | cut -f2-
  exit 0
fi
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
