#!/usr/bin/env bash
# Table 1 / Figure 2 runs on the GPU machine: one `run` process per task, side by side, each
# stopped after SECONDS (Ctrl-C semantics) and resumable: the same command again continues
# every task where it stopped (finished stages are skipped). Then tabulates what exists.
#   source experiments/gpu/setup.sh
#   bash experiments/gpu/table1.sh OUT SECONDS TASK [TASK ...] -- [run options, e.g. --finetune.seeds 2]
# Results folders: $UPQ_JAX_RUNS (default /tmp/runs)/<task>/paper. OUT gets few files, as the
# device returns at most 8 (16 MiB each): logs.tgz (each task's log and the tables
# table1-paper.md/.csv, figure2-paper.png), runs.tgz (every folder, checkpoints excluded;
# finished pretraining stages keep their ensemble.msgpack) and ckpt-<task>.tgz (below).
# A carried runs.tgz may leave out ensembles that the checkout holds as records (see below).
# Across leases (the machine's files go with it): an unfinished pretraining stage also leaves
# OUT/ckpt-<task>.tgz (its latest checkpoint, ~13 MB for 4 agents of 2 x 256). Put the
# returned runs.tgz / ckpt-*.tgz into the checkout's git-ignored folder $UPQ_JAX_CARRY
# (default .runs/), carry it, and the next lease unpacks them before it starts (files already
# on the machine are kept), so pretraining resumes from its checkpoint. Fine-tuning
# checkpoints hold the replay buffers (hundreds of MB) and do not travel: a fine-tuning stage
# restarts in a new lease, from the carried pretrained ensemble. UPQ_JAX_COMMAND=pretrain
# stops each task after pretraining (a call that could not finish a fine-tuning sweep wastes
# nothing on one); the default, run, goes on to fine-tuning and the report.
# OUT's files are rewritten every UPQ_JAX_PACK_EVERY seconds (default 120) while the tasks run,
# each through a temporary file and a rename, so a call cut short by the lease (which kills
# this script before its end) still returns the latest complete logs, folders and checkpoints.
# Each task's log ends with its exit status and the script's elapsed seconds then (timing.txt
# in logs.tgz: when the tasks ended and the tables were made): what a call needs beyond SECONDS.
out=${1:?out dir}; secs=${2:?seconds}; shift 2
tasks=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do tasks+=("$1"); shift; done
[ "${1:-}" = "--" ] && shift
[ ${#tasks[@]} -gt 0 ] || { echo "usage: table1.sh OUT SECONDS TASK [TASK ...] -- [run options]" >&2; exit 2; }
runs=${UPQ_JAX_RUNS:-/tmp/runs}; carry=${UPQ_JAX_CARRY:-.runs}
logs=$(mktemp -d)
mkdir -p "$out" "$runs"
for f in "$carry"/runs.tgz "$carry"/ckpt-*.tgz; do
  [ -e "$f" ] && tar -C "$runs" --skip-old-files -xzf "$f" && echo "[table1] unpacked $f"
done
# A task with no folder at all (a fresh clone has no .runs/) but a record of its finished
# pretraining (experiments/results/<lease>/<task>/: config.json, dataset.json, pretrain_done.json,
# ensemble.msgpack) gets that stage's folder rebuilt from the record: stage.json carries done.json's
# fingerprint, so the run skips the stage when this machine's regenerated dataset matches the
# record's (same file statistics) and stops with a one-line error otherwise.
record() {  # the last record folder of task $1, in listing order, holding every file named after it
  local t=$1 r f ok last=; shift
  for r in experiments/results/*/"$t"; do
    ok=1; for f in "$@"; do [ -e "$r/$f" ] || ok=; done
    [ -n "$ok" ] && last=$r
  done
  echo "$last"
}
for t in "${tasks[@]}"; do
  f="$runs/$t/paper"; rec=$(record "$t" pretrain_done.json ensemble.msgpack)
  [ ! -e "$f" ] && [ -n "$rec" ] || continue
  mkdir -p "$f/pretrain" && cp "$rec/config.json" "$rec/dataset.json" "$f/" \
    && cp "$rec/pretrain_done.json" "$f/pretrain/done.json" \
    && { [ ! -e "$rec/pretrain_devices.json" ] || cp "$rec/pretrain_devices.json" "$f/pretrain/devices.json"; } \
    && grep -o -m 1 '"fingerprint": *"[0-9a-f]*"' "$f/pretrain/done.json" | sed 's/.*/{&}/' > "$f/pretrain/stage.json" \
    && echo "[table1] $t: finished pretraining rebuilt from $rec"
done
# A finished pretraining stage may travel without its ensemble (3.5-5.8 MB) when the checkout holds
# it as a record (experiments/results/<lease>/<task>/ensemble.msgpack): it goes back where the
# run looks for it, its mtime set to done.json's, so the fine-tuning stage's fingerprint (which
# includes the file's size and mtime) is the same in every lease that restores it.
for t in "${tasks[@]}"; do
  p="$runs/$t/paper/pretrain"
  [ -e "$p/done.json" ] && [ ! -e "$p/ensemble.msgpack" ] || continue
  e=$(record "$t" ensemble.msgpack)
  if [ -n "$e" ]; then
    e="$e/ensemble.msgpack"; cp "$e" "$p/ensemble.msgpack" && touch -r "$p/done.json" "$p/ensemble.msgpack" && echo "[table1] $t: ensemble from $e"
  else
    echo "[table1] $t: pretraining is done but its ensemble.msgpack is missing and no record holds one" >&2
  fi
done
lock=$(mktemp)
pack() { (flock 9; pack_now) 9> "$lock"; }  # the periodic and the final pack never overlap
pack_now() {  # logs.tgz, runs.tgz, ckpt-<task>.tgz: each written whole, then renamed into place
  local t p s
  tar -C "$logs" -czf "$out/logs.tgz.part" . && mv -f "$out/logs.tgz.part" "$out/logs.tgz"
  tar -C "$runs" --exclude=ckpt -czf "$out/runs.tgz.part" . && mv -f "$out/runs.tgz.part" "$out/runs.tgz"
  for t in "${tasks[@]}"; do
    p="$t/paper/pretrain"
    if [ -e "$runs/$p/done.json" ]; then rm -f "$out/ckpt-$t.tgz"; continue; fi
    s=$(ls "$runs/$p/ckpt" 2>/dev/null | grep -E '^[0-9]+$' | sort -n | tail -n 1)
    [ -n "$s" ] && tar -C "$runs" -czf "$out/ckpt-$t.tgz.part" "$p/ckpt/$s" 2>/dev/null \
      && mv -f "$out/ckpt-$t.tgz.part" "$out/ckpt-$t.tgz" && echo "$t: pretraining checkpoint $s -> $out/ckpt-$t.tgz"
  done
  rm -f "$out"/*.part
}
pids=()
for t in "${tasks[@]}"; do
  # SIGINT after SECONDS (the run checkpoints and exits); SIGKILL if it is still there 45 s later
  (timeout -s INT -k 45 "$secs" python3 -m upq_jax "${UPQ_JAX_COMMAND:-run}" --task "$t" --out "$runs/$t/paper" "$@"
   echo "[table1] $t: exit status $? at ${SECONDS} s") >> "$logs/$t.log" 2>&1 &
  pids+=($!)
done
# The saver's output goes to /dev/null: its sleep would otherwise hold the script's stdout open
# after the end (a `| tail` would then wait up to UPQ_JAX_PACK_EVERY seconds for it); it and
# its sleep are stopped once the tasks end.
(while sleep "${UPQ_JAX_PACK_EVERY:-120}"; do pack; done) > /dev/null 2>&1 &
packer=$!
wait "${pids[@]}"
pkill -P "$packer" 2>/dev/null; kill "$packer" 2>/dev/null
for t in "${tasks[@]}"; do echo "=== $t"; tr '\r' '\n' < "$logs/$t.log" | grep -v -i "warning\|settotalmass" | tail -n 4; done
echo "[table1] tasks ended at ${SECONDS} s" | tee -a "$logs/timing.txt"
python3 experiments/table1.py --collect-only --results "$runs" --tasks "${tasks[@]}" --out "$logs/tables" | tail -n 12
echo "[table1] tables made at ${SECONDS} s" | tee -a "$logs/timing.txt"
pack | sed 's/^/[table1] /'
echo "[table1] packed at ${SECONDS} s"
