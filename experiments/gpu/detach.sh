#!/usr/bin/env bash
# One long job across several device calls. A process that starts a new session (setsid)
# outlives the call that started it and runs until the machine goes back (the device's
# README), so a job can use a whole lease while each call only waits on it; calls must follow
# each other within the machine's idle limit (30 s).
#   bash experiments/gpu/detach.sh start NAME CMD [ARG ...]  # returns at once
#   bash experiments/gpu/detach.sh wait NAME SECONDS          # until the job ends or SECONDS pass
# The job's console goes to $UPQ_JAX_DETACH_DIR/NAME/console.log (default /tmp/detached); `wait`
# prints its last lines and exits 0 once the job has ended (its exit status is in NAME/status),
# 3 while it still runs. Example: start a table1.sh of 1500 s in the first call, then `wait
# t1 540; cp /tmp/t1out/* $OUT/` in each later one (table1.sh rewrites its files every 2 min).
set -u
root=${UPQ_JAX_DETACH_DIR:-/tmp/detached}
cmd=${1:?start|wait}; name=${2:?job name}; shift 2
dir="$root/$name"
case "$cmd" in
  start)
    [ $# -gt 0 ] || { echo "detach.sh start NAME CMD [ARG ...]" >&2; exit 2; }
    if [ -e "$dir/pid" ] && [ ! -e "$dir/status" ] && kill -0 "$(cat "$dir/pid")" 2>/dev/null; then
      echo "[detach] $name is already running (pid $(cat "$dir/pid"))" >&2; exit 2
    fi
    rm -rf "$dir"; mkdir -p "$dir"
    # the job writes its own exit status when it ends; stdin from /dev/null so nothing waits on it
    setsid nohup bash -c '"$@" > "$0/console.log" 2>&1; echo $? > "$0/status"' "$dir" "$@" \
      < /dev/null > /dev/null 2>&1 &
    echo $! > "$dir/pid"
    echo "[detach] $name started (pid $!), console $dir/console.log"
    ;;
  wait)
    secs=${1:?seconds}
    [ -e "$dir/pid" ] || { echo "[detach] no job $name in $root" >&2; exit 2; }
    end=$((SECONDS + secs))
    while [ ! -e "$dir/status" ] && [ $SECONDS -lt $end ]; do sleep 2; done
    tr '\r' '\n' < "$dir/console.log" | tail -n "${UPQ_JAX_DETACH_TAIL:-15}"
    if [ -e "$dir/status" ]; then
      echo "[detach] $name ended with status $(cat "$dir/status")"; exit 0
    fi
    echo "[detach] $name still running after ${secs} s"; exit 3
    ;;
  *) echo "detach.sh start|wait NAME ..." >&2; exit 2 ;;
esac
