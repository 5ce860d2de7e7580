#!/usr/bin/env bash
# One device lease of the reproduction campaign (docs/REPRODUCTION.md): the calibration's state-PPO
# runs on the host's CPU cores and the next matrix program on its GPU, side by side. Each runs in a
# process session of its own (setsid), so it trains on between back-to-back device calls while the
# machine stays warm. Run after the wheels are unpacked (gpu_campaign.sh unpack), in the repo root.
# Usage: bash ops/lease.sh STEP...
#   cal      `experiments.calibration run runs/calibration` (seeded with ops/inflight/calibration/'s
#            unfinished runs) for each queue of $CAL_QUEUES
#            (space-separated "shapes/tasks/jobs[/seeds]", e.g. "e128/all/12 paper/hammer/4/0,1";
#            all = every task; seeds default to the calibration's first two), each in the
#            background, skipping a queue that is still running
#   matrix   the $MATRIX_PROGRAMS (1) programs `experiments.matrix next --count` names (distinct
#            seed keys, at most $MATRIX_SEEDS each when set, a cell's keys split into programs of
#            $MATRIX_PER_PROGRAM (default: `matrix next`'s, amendment 6's outcome); or the one program $MATRIX_ARGS),
#            side by side on the one GPU (each with 0.8/N of its memory for XLA when N > 1), into
#            runs/, each resumed if runs/<its name> has a checkpoint; SIGINT after $MATRIX_T s
#            (1500), then $GRACE s (90). Programs side by side time-slice the GPU: on an H200 three
#            gave 0.93x the env-steps/s of one alone (docs/NOTEBOOK.md), so $MATRIX_QUEUE is the
#            way to fill a lease:
#            with $MATRIX_QUEUE=K, the K programs `matrix next --count K` names run one after
#            another (the next starts as one ends), all within $MATRIX_T s of the start; one is
#            not started with less than $MATRIX_MIN_T s (240) left
#   follow   until $FOLLOW_UNTIL s after this script started (540) or until everything has ended
#            (FOLLOW_WHAT=matrix: until the matrix runs have):
#            every 15 s each matrix run's config.json + metrics.csv into $OUT/runs/<name>/; at the
#            end `experiments.matrix check` of each matrix run (its worlds within njmax, which keep
#            requires) and the calibration's status table into $OUT/calibration.txt. Every 60 s
#            a running matrix run that check finds not keepable gets SIGINT, once
#            (FOLLOW_STOP_DROPPED=0: not)
#   stop     SIGINT to the matrix runs and the calibration queues (each run finishes its iteration
#            and writes its checkpoint; a queue starts no further program), then waits for them
#            ($GRACE + 30 s at most)
#   eval     the missing-view study's evaluation of the ended matrix runs (one still training is
#            skipped, and the eval then takes 0.15 of the GPU's memory): experiments.eval_sweep,
#            $EVAL_EPISODES (50) deterministic episodes per seed and condition, every condition;
#            eval_sweep.csv (and one CSV per run) into $OUT/eval/ (at most $T_EVAL s, 300)
#   cut      amendment 6's measurement, before `matrix` (the GPU to itself): benchmarks.train's
#            fused loop of the reproduction preset on drawer-close at 2 and at 4 seeds ($OUT/
#            cut_s2.json, cut_s4.json, at most $T_CUT s each, 270), then `experiments.matrix cut`:
#            the ratio and per_program=N into $OUT/cut.txt (N is MATRIX_PER_PROGRAM from then on)
#   collect  runs/calibration (config, metrics, log, checkpoint of every run) as one tar.gz in
#            pieces of 15 MB: $OUT/cal/cal.tgz.N (cat them | tar -xz here)
set -u
out=${OUT:-out}; mkdir -p "$out"
py=${PYTHON:-python3}
export PYTHONPATH=/tmp/site:$PWD MUJOCO_GL=egl PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
cal_root=runs/calibration
lt=${LEASE_TMP:-/tmp}   # where the background runs' pid files and logs go
alive() {   # pid file $1 names a process that runs (a zombie, unreaped where no init is, does not)
  local p st; p=$(cat "$1" 2>/dev/null) || return 1; [ -n "$p" ] || return 1
  st=$(awk '{print $3}' "/proc/$p/stat" 2>/dev/null); [ -n "$st" ] && [ "$st" != Z ]; }
# $1: pid file; the rest: the command, started in a session of its own with its output in $1.log
start_bg() {
  local pidf=$1; shift
  setsid bash -c 'echo $$ > "$1"; shift; exec "$@"' _ "$pidf" "$@" > "$pidf.log" 2>&1 < /dev/null &
  for _ in $(seq 50); do [ -s "$pidf" ] && break; sleep 0.1; done
}
matrix_names() { cat $lt/lease_matrix.names 2>/dev/null; }   # slot i's run is line i
matrix_pids() { local i=0 n; for n in $(matrix_names); do i=$((i + 1)); echo $lt/lease_matrix$i.pid; done; }
queue_pid=$lt/lease_matrix.queue.pid   # the $MATRIX_QUEUE loop, which starts slot i's run in turn
matrix_alive() { local f; for f in $queue_pid $(matrix_pids); do alive "$f" && return 0; done; return 1; }
was_dropped() { grep -qx "$1" $lt/lease_dropped 2>/dev/null; }   # follow stopped run $1 (stop_dropped)
cal_start() {
  local q shapes tasks jobs seeds i=0 d
  # runs a session could not finish travel with the working tree (ops/inflight/calibration/<run>/,
  # committed with their checkpoints); a run not yet here starts from there. Finished runs are
  # kept without checkpoints (docs/reproduction/calibration/): --seed-from copies them in as done
  mkdir -p "$cal_root"
  for d in ops/inflight/calibration/*/; do
    [ -d "$d" ] && [ ! -e "$cal_root/$(basename "$d")" ] && cp -r "$d" "$cal_root/"
  done
  for q in ${CAL_QUEUES:-e128/all/12}; do
    i=$((i + 1)); seeds=; IFS=/ read -r shapes tasks jobs seeds <<< "$q"
    [ "$tasks" = all ] && tasks=box-close,drawer-close,hammer,peg-unplug-side,push-wall,window-open
    if alive "$lt/lease_cal$i.pid"; then echo "cal: queue $i ($q) is still running"; continue; fi
    start_bg "$lt/lease_cal$i.pid" $py -m experiments.calibration run "$cal_root" --shapes "$shapes" \
      --tasks "$tasks" ${seeds:+--seeds "$seeds"} --seed-from docs/reproduction/calibration \
      --jobs "$jobs" --report-every 120
    echo "cal: queue $i ($q) started, pid $(cat $lt/lease_cal$i.pid)"
  done
}
warp_quiet() { grep -v -e '^Module ' -e 'load on device'; }   # drop Warp's per-module load lines
run_names() { sed -n 's/.*--name \([^ ]*\).*/\1/p'; }   # stdin: programs' arguments, one a line
# $1: a program's arguments; with --resume runs/<name> in place of its own when that run has a
# checkpoint (its folder is removed otherwise, so a stale one cannot mix in)
resume_args() {
  local name; name=$(echo "$1" | run_names)
  if ls "runs/$name/checkpoints" 2>/dev/null | grep -qx '[0-9][0-9]*'; then
    echo "$(echo "$1" | awk '{print $1}') --resume runs/$name"
  else rm -rf "runs/$name"; echo "$1"; fi
}
matrix_start() {
  local progs args i=0 n frac= count=${MATRIX_PROGRAMS:-1}
  if matrix_alive; then echo "matrix: $(matrix_names | tr '\n' ' ')still running"; return; fi
  if [ -n "${MATRIX_QUEUE:-}" ]; then
    [ "$count" = 1 ] || { echo "matrix: MATRIX_QUEUE runs one program at a time: unset MATRIX_PROGRAMS"; return 2; }
    count=$MATRIX_QUEUE
  fi
  if [ -n "${MATRIX_ARGS:-}" ]; then progs=$MATRIX_ARGS
  else progs=$($py -m experiments.matrix next ${MATRIX_SEEDS:+--seeds $MATRIX_SEEDS} \
    ${MATRIX_PER_PROGRAM:+--per-program $MATRIX_PER_PROGRAM} --count "$count" \
    | sed -n 's/^python -m //p'); fi
  [ -n "$progs" ] || { echo "matrix: no program to run"; return 1; }
  # a run follow stopped for dropped rows would drop them again: its buffers need changing first
  for n in $(echo "$progs" | run_names); do
    was_dropped "$n" || continue
    echo "matrix: $n dropped constraint rows or contacts (follow stopped it): raise its task's buffers and remove runs/$n first"
    return 1
  done
  rm -f $lt/lease_matrix[0-9]*.pid   # an earlier start's slots: a slot without one has not started
  echo "$progs" | run_names > $lt/lease_matrix.names
  if [ -n "${MATRIX_QUEUE:-}" ]; then
    echo "$progs" > $lt/lease_matrix.progs
    export MATRIX_DEADLINE=$(( $(date +%s) + ${MATRIX_T:-1500} ))
    start_bg $queue_pid bash "${BASH_SOURCE[0]}" _queue
    echo "matrix: a queue of $(echo "$progs" | wc -l) programs, one at a time, within ${MATRIX_T:-1500} s (pid $(cat $queue_pid)):"
    echo "$progs" | sed 's/^/  /'
    return
  fi
  n=$(echo "$progs" | wc -l)
  [ "$n" -gt 1 ] && frac=$(awk -v n="$n" 'BEGIN { printf "%.2f", 0.8 / n }')
  while read -r args; do
    i=$((i + 1)); args=$(resume_args "$args")
    # --foreground: the SIGINT goes to the learner once (a second one aborts without saving)
    start_bg $lt/lease_matrix$i.pid ${frac:+env XLA_PYTHON_CLIENT_MEM_FRACTION=$frac} \
      timeout --foreground -s INT -k "${GRACE:-90}" "${MATRIX_T:-1500}" $py -m $args --no-progress
    echo "matrix: $args (pid $(cat $lt/lease_matrix$i.pid), at most ${MATRIX_T:-1500} s${frac:+, memory fraction $frac})"
  done <<< "$progs"
}
# the $MATRIX_QUEUE loop (its own session, from matrix_start): slot i's run under the time left
# before $MATRIX_DEADLINE. SIGTERM ends it after the run in progress (SIGINT cannot: a background
# job starts with SIGINT ignored, and bash cannot trap a signal ignored on entry)
queue_run() {
  local i=0 args left stop=
  trap 'stop=1' TERM
  while read -r args; do
    i=$((i + 1))
    [ -z "$stop" ] || { echo "queue: stopped; slot $i not started"; break; }
    left=$(( MATRIX_DEADLINE - $(date +%s) ))
    if [ "$left" -lt "${MATRIX_MIN_T:-240}" ]; then echo "queue: $left s left; slot $i not started"; break; fi
    args=$(resume_args "$args")
    echo "queue: slot $i: $args (at most $left s)"
    bash -c 'echo $$ > "$1"; shift; exec "$@"' _ $lt/lease_matrix$i.pid \
      timeout --foreground -s INT -k "${GRACE:-90}" "$left" $py -m $args --no-progress \
      > $lt/lease_matrix$i.pid.log 2>&1 < /dev/null
  done < $lt/lease_matrix.progs
}
snapshot() {
  local name
  for name in $(matrix_names); do mkdir -p "$out/runs/$name"
    cp "runs/$name/config.json" "runs/$name/metrics.csv" "$out/runs/$name/" 2>/dev/null; done
}
any_alive() { local f; for f in $queue_pid $(matrix_pids) $lt/lease_cal*.pid; do alive "$f" && return 0; done; return 1; }
followed_alive() { if [ "${FOLLOW_WHAT:-all}" = matrix ]; then matrix_alive; else any_alive; fi; }
# SIGINT, once ($lt/lease_dropped keeps their names across calls: a second SIGINT would abort the
# save), to each running matrix run that `experiments.matrix check` finds not keepable (its worlds
# dropped constraint rows or contacts): it checkpoints and ends, and a queue starts its next one
stop_dropped() {
  local i=0 n line
  for n in $(matrix_names); do i=$((i + 1))
    alive $lt/lease_matrix$i.pid && [ -f "runs/$n/metrics.csv" ] || continue
    was_dropped "$n" && continue
    line=$($py -m experiments.matrix check "runs/$n" 2>/dev/null)
    case $line in *"not keepable"*)
      echo "$n" >> $lt/lease_dropped; kill -INT "$(cat $lt/lease_matrix$i.pid)"
      echo "follow: $line; SIGINT to it (it checkpoints and ends; a queue goes on)" ;;
    esac
  done
}
follow() {   # FOLLOW_WHAT=matrix: until the matrix runs end (the calibration may run on)
  local f n k=0
  while followed_alive && [ "$SECONDS" -lt "${FOLLOW_UNTIL:-540}" ]; do
    snapshot
    [ "${FOLLOW_STOP_DROPPED:-1}" = 1 ] && [ $((k++ % 4)) = 0 ] && stop_dropped
    sleep 15
  done
  snapshot
  for f in $queue_pid $(matrix_pids) $lt/lease_cal*.pid; do
    [ -f "$f" ] || continue
    if alive "$f"; then echo "== $f: running at ${SECONDS} s"; else echo "== $f: ended"; fi
    warp_quiet < "$f.log" | awk '!seen[$0]++' | tail -"${LOG_LINES:-6}"
  done
  # a run whose worlds pass njmax is not keepable: say so while it trains
  for n in $(matrix_names); do
    [ -f "runs/$n/metrics.csv" ] && { $py -m experiments.matrix check "runs/$n" || true; }
  done
  $py -m experiments.calibration status "$cal_root" | tee "$out/calibration.txt"
}
stop_all() {
  local f p sent=' ' until=$(( SECONDS + ${GRACE:-90} + 30 ))
  alive $queue_pid && kill -TERM "$(cat $queue_pid)"
  # each run gets one SIGINT (a second aborts it unsaved), also one the queue started meanwhile
  while any_alive && [ "$SECONDS" -lt "$until" ]; do
    for f in $(matrix_pids) $lt/lease_cal*.pid; do
      alive "$f" || continue; p=$(cat "$f")
      case $sent in *" $p "*) ;; *) kill -INT "$p"; sent="$sent$p " ;; esac
    done
    sleep 2
  done
  FOLLOW_UNTIL=0 follow
}
eval_run() {
  local name i=0 ended=() frac=
  for name in $(matrix_names); do i=$((i + 1))
    if alive $lt/lease_matrix$i.pid; then echo "eval: $name is still training"; frac=0.15
    elif [ -f $lt/lease_matrix$i.pid ]; then ended+=("runs/$name")
    else echo "eval: $name has not started"; fi
  done
  [ ${#ended[@]} -gt 0 ] || { echo "eval: no ended matrix run to evaluate"; return 1; }
  ${frac:+env XLA_PYTHON_CLIENT_MEM_FRACTION=$frac} timeout "${T_EVAL:-300}" $py -m experiments.eval_sweep "${ended[@]}" \
    --episodes "${EVAL_EPISODES:-50}" --conditions all --out "$out/eval" 2>&1 \
    | warp_quiet | tail -20
}
cut() {
  local n
  for n in 2 4; do
    timeout "${T_CUT:-270}" $py -m benchmarks.train --env metaworld/drawer-close \
      --presets reproduction --pieces fused --set dyn=False --no-baseline --repeats 5 --seeds $n \
      --out "$out/cut_s$n.json" 2>&1 | warp_quiet | tail -2
  done
  $py -m experiments.matrix cut "$out/cut_s2.json" "$out/cut_s4.json" | tee "$out/cut.txt"
}
collect() {
  local d gpu; gpu=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1)
  for d in "$cal_root"/*/; do   # where each run trained, for the kept data's run.json
    [ -f "$d/device.txt" ] || echo "CPU: $(nproc)-core host of an ${gpu:-unknown GPU} device machine ($(date -u +%F))" > "$d/device.txt"
  done
  mkdir -p "$out/cal"
  tar -czf - "$cal_root" | split -b 15m -d -a 1 - "$out/cal/cal.tgz."
  ls -la "$out/cal"
}
for s in "$@"; do
  case $s in
    cal) cal_start ;;
    matrix) matrix_start ;;
    _queue) queue_run ;;
    follow) follow ;;
    stop) stop_all ;;
    eval) eval_run ;;
    cut) cut ;;
    collect) collect ;;
    *) echo "unknown step $s (cal matrix follow stop eval cut collect)"; exit 2 ;;
  esac
done
