#!/usr/bin/env bash
# The GPU measurement campaign, for a device machine (../shared/device/README.md). Here, once:
# `bash ops/pack_wheels.sh` (.carry/1..N; its last line says N) and
# `python -m ops.warp_aot --out .warpcache` (Warp CUDA kernels, built without a GPU). Then
# back to back: .carry/1 .. .carry/N-1 (cp to /tmp/carry), then carry [.carry/N, .gl, .warpcache]
# with `cp .carry/N/* /tmp/carry/ && bash ops/gpu_campaign.sh unpack render physics ...`;
# later calls on the warm machine name only the steps (no unpack). Writes under
# $OUT (or ./out): render.json physics.json train.json, and runs/<run>/ (config.json, metrics.csv)
# of each learning run.
# Usage: bash ops/gpu_campaign.sh [unpack] [render] [physics] [train] [learnab] [profile] [learn]
#          [learnbg] [follow] [stopbg] [pickdtype] [antbench] [antlearn] [ant] [analyse] [drift] [rerun] [ship]
#          [stow] [land] [savecache] [ceiling] [sweep]
#   unpack   /tmp/carry/piece.* (an xz tar of the unpacked wheels, sent in pieces) -> /tmp/site;
#            compile caches from .warpcache/ (carry it; made by ops.warp_aot on any machine,
#            or brought back from a GPU machine by savecache)
#   learn    $LEARN_TASK (default drawer-close; several: "drawer-close window-open" run side by
#            side on the GPU; "drawer-close.no-dyn" adds --no-dyn), fast preset, 2 seeds; at its
#            time limit ($T_LEARN) each gets SIGINT, so the run finishes its chunk and saves a
#            checkpoint and its metrics ($LEARN_GRACE s for that, default 90, then it is killed:
#            give the device call T_LEARN + LEARN_GRACE + ~30 s). LEARN_UNTIL=S instead sends SIGINT
#            S seconds after this script started (so earlier steps of the same call count).
#            LEARN_FLAGS: extra flags of a fresh run (a resumed run keeps its own config)
#   learnbg  learn's runs of $LEARN_TASK started in a process session of their own (setsid), so
#            they go on training after this call returns, for as long as the machine stays warm:
#            the device tool ends a call's other processes, and gives an idle machine back after
#            ~30 s. So follow with back-to-back `follow` calls. One process for the whole run: no
#            compile or checkpoint restore per call. At most $T_LEARN_BG s (1750), then SIGINT
#   follow   waits for learnbg's runs until they end or $FOLLOW_UNTIL s (540) after this script
#            started, copying their metrics into $OUT/runs/ every 15 s; then each one's log tail
#   stopbg   SIGINT to learnbg's runs (each finishes its chunk and checkpoints), then follow
#            them until they end
#   pickdtype  adds `--compute-dtype bfloat16` to LEARN_FLAGS if train_s2bf16.json's fused
#            iteration was >= 15% faster than train_s2.json's (both from `train` steps of this call);
#            also writes them to $LEARN_FLAGS_FILE (/tmp/learn_flags). PICK_F32_S=S stands in for a missing train_s2.json
#            (float32 seconds per iteration from an earlier machine, when the call has no time for both)
#            It picks by speed alone: bfloat16 also costs env steps to learn (RESULTS.md,
#            bfloat16 against float32)
#   savecache  Warp's kernel cache and JAX's compilation cache -> $OUT/gpucache.tgz.N (bring them
#            back into .warpcache/ and carry it: the first Warp CUDA compile of a fresh machine took
#            over a minute for the renderer alone, 2026-12-15, H100)
#   train    benchmarks.train of $TRAIN_PRESETS (fast,paper), extra args $TRAIN_SET, -> train$TRAIN_TAG.json
#   sweep    issue 67's speed ratios in one call (<= 8.2 min, after unpack): the conventional
#            baselines swept over N = $SWEEP_WORKERS (1,2,4,8,16) worker processes next to the MJX
#            side, every figure $SWEEP_REPEATS (5) timed repeats after warm-up, median and min-max:
#            benchmarks.train (paper preset: learn + fused + the conventional pipeline feeding the
#            same learner, $SWEEP_BASELINE_STEPS (20) vec-steps per repeat, largest N first)
#            -> train.json;
#            benchmarks.render (MJX 4096 worlds and mujoco.Renderer in N processes, 64² and 128²,
#            scripted and random rollout poses) -> render.json; benchmarks.physics
#            ($SWEEP_TASKS, drawer-close: MJX 4096 worlds random/contact, native one process and
#            the pool of N) -> physics.json; then benchmarks.sweep_tables -> sweep.md
#            (RESULTS.md's section and the README's ratios). Time limits $T_SWEEP_TRAIN (220),
#            $T_SWEEP_RENDER (130), $T_SWEEP_PHYSICS (140) s; SWEEP_{TRAIN,RENDER,PHYSICS}_ARGS add
#            arguments; $SWEEP_STEPS picks some of "train render physics"
#   ceiling  benchmarks.conv_ceiling: the view encoder's convs against a same-dtype matmul on this
#            GPU (encoder fwd+bwd / fwd and the bare convs, TFLOP/s, and the encoder's seconds per
#            iteration next to each preset's target budget) -> conv_ceiling.json; needs no wheels
#            (jax/flax/optax only: mfsc_jax.ppo imports no mujoco or warp), so no unpack;
#            $T_CEILING s (default 150), extra args $CEILING_ARGS (e.g. "--dtype float32")
#   learnab  the learner alone ($LEARNAB_PRESET, default paper; bfloat16) on toy/reach, which needs
#            no wheels, so no unpack: as it is, with --set flatten_optimizer=true, and with XLA's
#            command buffers off; $T_LEARNAB s each (default 100) -> learn_ab_<variant>.json
#            ($LEARNAB_VARIANTS picks some of "base flat nocb"; $TRAIN_SET adds arguments)
#   profile  one fused chunk of $PROFILE_PRESET (fast) under jax.profiler -> profile_<preset>.txt
#            (busy time per GPU stream and its top ops: benchmarks.profile_summary) and
#            profile_<preset>_ops.csv (every op with its call count)
#   ant      ant-nocolor (issue 6): antbench (fast-preset throughput with rendering; extra args
#            $ANT_BENCH_ARGS, e.g. "--pieces physics,render" for the env alone), then antlearn
#            (a fast 2-seed run)
#   analyse  for each run of $ANALYSE_RUNS (default $LEARN_TASK) left by `learn` on this machine:
#            `experiments.fused_spread` (where along the encoder the features draw together),
#            `experiments.eval_sweep` (every view condition, $EVAL_EPISODES episodes, default 10)
#            and `experiments.plot interpret` (attention, Grad-CAM, the policy's mean action)
#            -> $OUT/analysis_<run>.tgz, one small file per run (the checkpoints go with the machine
#            unless `ship` brings them back in pieces), rewritten after each of the
#            three, so a call cut off by its time limit keeps what had finished
#   drift    experiments.dtype_drift on $DRIFT_TASK (window-open) at the fast preset, 32 worlds,
#            $DRIFT_ITERS (6) iterations: bfloat16's gradient error against float32's -> $OUT/drift/
#   rerun    experiments.rerun_check ($RERUN_ARGS; default window-open's 4M --no-dyn program) for
#            $RERUN_ITERS (5) iterations, twice from one key, as it is and with
#            --xla_gpu_deterministic_ops ($RERUN_VARIANTS "plain det") -> $OUT/rerun_<variant>/
#   ship     a learning run to another machine (a 4-seed checkpoint is ~260 MiB; a call
#            brings back 8 files of at most 16 MiB, 64 MiB in all, and carries 64 MiB with the
#            working tree): the newest checkpoint of each run of $SHIP_RUNS (default $LEARN_TASK)
#            (runs/${SHIP_PREFIX}<run>, SHIP_PREFIX default gpu_ as `learn` names them; SHIP_PREFIX=
#            for ops/lease.sh's matrix runs) with its config.json and metrics.csv, as one tar in
#            pieces of $SHIP_SIZE (split -b;
#            default 15m). Call $SHIP_CALL (default 0) brings back pieces $SHIP_PER_CALL*k ..
#            (default 4 a call) into $OUT/ship/, with ship.sha256 (every piece's checksum);
#            SHIP_CALL=0 makes the tar from the checkpoints as they are then, and the calls after
#            it (back to back, on the warm machine) bring the rest: it prints how many calls.
#            It copies nothing and fails when $OUT's files and its own would pass what a call
#            brings back ($CALL_FILES 8 files, $CALL_OUT_MIB 64 MiB): e.g. after lease.sh stop.
#   stow     HERE, not on the device: the pieces those calls brought back (their ship/ folders,
#            $STOW_FROM) checked and regrouped into .ckpt/00, .ckpt/01 ... (ignored by git),
#            $STOW_PER_CALL pieces and ship.sha256 each (default: as many as fit one 63-MiB
#            call beside the working tree), so each fits one call's carry
#            (git ignores .ckpt/, like .carry/ .gl/ .warpcache/: a new checkout starts without
#            them)
#   land     on the next machine, after carrying each .ckpt/NN in a call of its own (`mkdir -p
#            /tmp/landing && cp .ckpt/NN/* /tmp/landing/`, like the wheels): checks the pieces
#            in /tmp/landing ($LAND_DIR) against ship.sha256 and unpacks the runs into runs/, so
#            `learn` of the same LEARN_TASK resumes them; a missing or damaged piece stops the call
# (a run named with characters outside [A-Za-z0-9._-] comes back with "-" for each)
# learn / antlearn continue a run of the same name left by an earlier call on the warm machine.
# RENDER_ARGS / PHYSICS_ARGS replace those benchmarks' arguments (sizes, batches, tasks); by
# default their baselines run 16 worker processes only (`sweep` runs N = 1..16).
# Each step has its own time limit (T_RENDER T_PHYSICS T_TRAIN T_LEARN seconds, overridable), so
# one slow compile cannot eat the whole call; the benchmarks write their JSON after every
# measurement, so a step cut short keeps what it measured.
set -u
out=${OUT:-out}
py=${PYTHON:-python3}   # the interpreter with jax and the wheels (tests point it at theirs)
steps=${*:-render physics train learn}
[ "$steps" = stow ] || mkdir -p "$out"   # stow runs here, in the checkout, and writes only .ckpt/
# drop Warp's module-load chatter and repeats (MJX-Warp prints an overflow warning per step)
quiet() { grep -v -e '^Module ' -e 'load on device' | awk '!seen[$0]++' ; }
# a learning run's config.json + metrics.csv into $out/runs/<run>/ (a run dir for
# `python -m experiments.plot curves`), now and every 15 s while it runs (so the curve so far
# comes back even if the whole device call is stopped)
# (named with only [A-Za-z0-9._-]: the device tool does not bring back a file whose path has
# other characters, e.g. the "=" of a run "window-open.lr=6e-4", which became "window-open.lr-6e-4")
safe_name() { echo "$1" | sed 's/[^A-Za-z0-9._-]/-/g'; }
copy_run() { local to; to="$out/runs/$(safe_name "$2")"; mkdir -p "$to"
             cp "runs/$1/metrics.csv" "runs/$1/config.json" "$to/" 2>/dev/null; true; }
keep_copying() { while sleep 15; do copy_run "$1" "$2"; done; }
# a run of that name from an earlier call on this warm machine continues from its checkpoint
# (a finished step directory, runs/<run>/checkpoints/<N>); one stopped before its first
# checkpoint starts again
has_checkpoint() { ls "runs/$1/checkpoints" 2>/dev/null | grep -qx '[0-9][0-9]*'; }
run_args() { if has_checkpoint "$1"; then echo "--resume runs/$1"
             else rm -rf "runs/$1"; echo "$2 --name $1"; fi; }
# the run's constraint-row high-water mark (metrics.csv env_max_nefc; compare with the task's njmax)
nefc_peak() { $py -c "import csv,sys; r=list(csv.DictReader(open(sys.argv[1]))); v=[(float(x['env_max_nefc']), x['iteration']) for x in r if x.get('env_max_nefc')]; print('env_max_nefc: peak %g at iteration %s of' % max(v), r[-1]['iteration']) if v else None" "runs/$1/metrics.csv" 2>/dev/null; true; }
# when each seed's success first reached 0.5 and 0.8 (+-100k env steps), and how many seeds had by
# 0.5M / 1M: the counts RESULTS' verdicts are stated in
first_at() { $py -m benchmarks.results_tables --first-at 0.5,0.8 "runs/$1" 2>/dev/null | grep '^|' | grep -v '^|---'; true; }
# fast-preset learning runs (2 seeds each) of the tasks in $1 side by side on the one GPU, each
# with 1/n of its memory; ant* tasks go to experiments.ppo_ant, the rest to ppo_metaworld. Each
# gets SIGINT at $T_LEARN (it checkpoints and writes its metrics before it stops, within
# $LEARN_GRACE s).
mem_fraction() { $py -c "print(round(0.8 / $1, 3))"; }   # each of $1 runs side by side on the GPU
learn_runs() {
  set -- $1; local pids="" run frac
  frac=$(mem_fraction $#)
  local t_learn=${T_LEARN:-420}; [ -n "${LEARN_UNTIL:-}" ] && t_learn=$(( LEARN_UNTIL - SECONDS ))
  [ "$t_learn" -lt 60 ] && { echo "learn: only ${t_learn} s left, not started"; return; }
  echo "learn: $* for $t_learn s (+ ${LEARN_GRACE:-90} s grace) ${LEARN_FLAGS:-}"
  for run in "$@"; do
    learn_cmd "$run"
    ( keep_copying "gpu_$run" "$run" & c=$!
      XLA_PYTHON_CLIENT_MEM_FRACTION=$frac timeout -s INT -k "${LEARN_GRACE:-90}" "$t_learn" $py -m $mod \
        $args > "/tmp/log_$run.txt" 2>&1
      kill $c; copy_run "gpu_$run" "$run"; report_run "$run" ) &
    pids="$pids $!"
  done
  wait $pids
}
# run $1's module and arguments -> $mod, $args: "task.flag1.flag2" runs task with --flag1
# --flag2 (e.g. drawer-close.no-dyn), named after the whole; a dot before a digit stays in its
# value (act-view-dropout=0.25); ant* tasks go to experiments.ppo_ant, the rest to ppo_metaworld
learn_cmd() {
  local task=${1%%.*} flags=""
  [ "$1" != "$task" ] && flags=$(printf '%s' "--${1#*.}" | sed 's/\.\([A-Za-z]\)/ --\1/g')
  case $task in ant*) mod=experiments.ppo_ant ;; *) mod=experiments.ppo_metaworld ;; esac
  args="$(run_args "gpu_$1" "--task $task --preset fast --seeds 2 $flags ${LEARN_FLAGS:-}") --no-progress"
}
report_run() { echo "== $1"; quiet < "/tmp/log_$1.txt" | tail -"${LOG_LINES:-12}"; nefc_peak "gpu_$1"
               first_at "gpu_$1"; }
# learn's runs, each in a process session of its own (setsid): the device tool ends a call's
# processes when it returns, except such ones, which run on while the machine stays warm. So one
# process trains across back-to-back calls (`follow`), with no compile or restore per call.
bg_pid() { cat "/tmp/learnbg_$1.pid" 2>/dev/null; }
bg_alive() {   # running, not a zombie (where no init reaps the orphaned learner): the state
  local p st    # field of /proc/<pid>/stat, read after "(comm) ", as comm may hold spaces
  p=$(bg_pid "$1"); [ -n "$p" ] || return 1
  st=$(sed 's/.*) //' "/proc/$p/stat" 2>/dev/null | cut -d' ' -f1)
  [ -n "$st" ] && [ "$st" != Z ] && [ "$st" != X ]; }
learn_bg() {
  set -- $1; local run frac
  frac=$(mem_fraction $#)
  for run in "$@"; do
    if bg_alive "$run"; then echo "learnbg: $run is already running (pid $(bg_pid "$run"))"; continue; fi
    learn_cmd "$run"; rm -f "/tmp/learnbg_$run.pid"
    # the pid written is timeout's, which passes a SIGINT on to the learner (`stopbg`);
    # --foreground: to the learner only, not again to the process group, so it gets one, not
    # two ("Ctrl-C again" aborts without saving)
    XLA_PYTHON_CLIENT_MEM_FRACTION=$frac setsid bash -c 'echo $$ > "$1"; shift; exec "$@"' _ \
      "/tmp/learnbg_$run.pid" timeout --foreground -s INT -k "${LEARN_GRACE:-90}" "${T_LEARN_BG:-1750}" \
      $py -m $mod $args > "/tmp/log_$run.txt" 2>&1 < /dev/null &
    for _ in $(seq 50); do [ -s "/tmp/learnbg_$run.pid" ] && break; sleep 0.1; done
    echo "learnbg: $run started (pid $(bg_pid "$run"), at most ${T_LEARN_BG:-1750} s) ${LEARN_FLAGS:-}"
  done
}
# waits for learnbg's runs of $1 until all have ended or $2 s after this script started, copying
# their metrics into $out every 15 s (each call's $out starts empty); then each one's report
follow_runs() {
  local until=${2:-540} run alive started=""
  for run in $1; do
    if bg_pid "$run" > /dev/null; then started="$started $run"
    else echo "follow: $run was not started by learnbg here"; fi   # e.g. a fresh machine
  done
  set -- $started
  while [ $# -gt 0 ]; do
    alive=0
    for run in "$@"; do copy_run "gpu_$run" "$run"; bg_alive "$run" && alive=1; done
    [ $alive = 0 ] || [ "$SECONDS" -ge "$until" ] && break
    sleep "${FOLLOW_EVERY:-15}"
  done
  for run in "$@"; do
    if bg_alive "$run"; then echo "follow: $run still running at ${SECONDS} s"; else echo "follow: $run has ended"; fi
    report_run "$run"
  done
}
# SIGINT to each of learnbg's runs of $1 (it finishes its chunk and checkpoints), then follow
# them until they end (LEARN_GRACE + 30 s at most)
stop_bg() {
  local run; for run in $1; do bg_alive "$run" && kill -INT "$(bg_pid "$run")" && echo "stopbg: $run: SIGINT"; done
  follow_runs "$1" $(( SECONDS + ${LEARN_GRACE:-90} + 30 ))
}
# fused_spread, the view-condition eval and the interpretation PNGs of each learning run in $1
# (names as learn's), cheapest first; the run's tgz in $out is rewritten after each step, so a call
# that reaches its time limit mid-analysis still brings back the steps that finished
analyse_runs() {
  local run d tgz
  for run in $1; do
    if ! has_checkpoint "gpu_$run"; then
      echo "analyse: $run: no checkpoint in runs/gpu_$run (run learn first, on this machine)"; continue
    fi
    d=/tmp/analysis_$run; rm -rf "$d"; mkdir -p "$d"
    tgz="$out/analysis_$(safe_name "$run").tgz"
    echo "== analyse $run"
    timeout "${T_ANALYSE:-240}" $py -m experiments.fused_spread "runs/gpu_$run" --worlds "${SPREAD_WORLDS:-16}" \
      --steps "${SPREAD_STEPS:-50}" --out "$d" 2>&1 | quiet | grep -e '^|' -e 'fused_spread:'
    pack_analysis "$run" "$tgz"
    timeout "${T_ANALYSE:-240}" $py -m experiments.eval_sweep "runs/gpu_$run" --episodes "${EVAL_EPISODES:-10}" \
      --conditions all --out "$d" 2>&1 | quiet | tail -"${LOG_LINES:-12}"
    pack_analysis "$run" "$tgz"
    timeout "${T_ANALYSE:-240}" $py -m experiments.plot interpret "runs/gpu_$run" --out "$d" 2>&1 | quiet | tail -5
    pack_analysis "$run" "$tgz"
    echo "analyse: $run: $(ls "$d" | wc -l) files -> $tgz"
  done
}
# the newest checkpoint (+ config.json, metrics.csv) of each run in $1 as pieces of one tar in
# $SHIP_DIR (/tmp/ship; SHIP_CALL=0 makes them), and call $SHIP_CALL's share of them with ship.sha256 -> $out/ship/
ship_runs() {
  local dir=${SHIP_DIR:-/tmp/ship} call=${SHIP_CALL:-0} per=${SHIP_PER_CALL:-4} run ck step files=() n i
  if [ "$call" = 0 ]; then
    for run in $1; do
      ck="runs/${SHIP_PREFIX-gpu_}$run/checkpoints"
      step=$(ls "$ck" 2>/dev/null | grep -x '[0-9][0-9]*' | sort -n | tail -1)
      if [ -z "$step" ]; then echo "ship: $run: no checkpoint in $ck"; continue; fi
      files+=("${ck%/checkpoints}/config.json" "${ck%/checkpoints}/metrics.csv" "$ck/$step")
      [ -f "$ck/host_$step.json" ] && files+=("$ck/host_$step.json")
      echo "ship: $run: checkpoint $step, $(du -sh "$ck/$step" | cut -f1)"
    done
    [ ${#files[@]} -gt 0 ] || { echo "ship: no checkpoint to ship"; return 1; }
    rm -rf "$dir"; mkdir -p "$dir"
    tar -cf - "${files[@]}" | split -b "${SHIP_SIZE:-15m}" -d -a 2 - "$dir/ship.tar." || return 1
    (cd "$dir" && sha256sum ship.tar.* > ship.sha256)
  fi
  [ -f "$dir/ship.sha256" ] || { echo "ship: nothing packed in $dir (SHIP_CALL=0 first, on this machine)"; return 1; }
  n=$(wc -l < "$dir/ship.sha256")
  [ $((call * per)) -lt "$n" ] || { echo "ship: call $call: no pieces left ($n pieces)"; return 1; }
  local mine=("$dir/ship.sha256") have_n have_b add_b=0 f
  for ((i = call * per; i < (call + 1) * per && i < n; i++)); do
    mine+=("$(printf "%s/ship.tar.%02d" "$dir" "$i")"); done
  for f in "${mine[@]}"; do add_b=$((add_b + $(stat -c %s "$f"))); done
  # a call brings back $CALL_FILES files and $CALL_OUT_MIB MiB of $out in all: pieces past that
  # would stay behind unnoticed, so nothing is copied and the call is to be made on its own
  have_n=$(find "$out" -type f 2>/dev/null | wc -l)
  have_b=$(find "$out" -type f -printf '%s\n' 2>/dev/null | awk '{s += $1} END {print s + 0}')
  if [ $((have_n + ${#mine[@]})) -gt "${CALL_FILES:-8}" ] ||
     [ $(( (have_b + add_b) / 1048576 )) -ge "${CALL_OUT_MIB:-64}" ]; then
    echo "ship: error: $out already holds $have_n files ($((have_b / 1048576)) MiB) and call $call's ${#mine[@]} would pass what a call brings back (${CALL_FILES:-8} files, ${CALL_OUT_MIB:-64} MiB): nothing copied; run this ship in a call of its own (SHIP_CALL=$call)"
    return 1
  fi
  mkdir -p "$out/ship" && cp "${mine[@]}" "$out/ship/"
  echo "ship: call $call of $(( (n + per - 1) / per )) (SHIP_CALL 0..$(( (n + per - 1) / per - 1 ))): pieces $((call * per))-$((i - 1)) of $n -> $out/ship/"
}
# how many pieces of $1 bytes one call carries beside the working tree ($CALL_MIB, default 63,
# as pack_wheels.sh sizes them; the tree is what git tracks plus what it does not ignore)
stow_per_call() {
  local tree
  tree=$( (git ls-files -z; git ls-files -z --others --exclude-standard) 2>/dev/null \
    | xargs -0 -r du -cb 2>/dev/null | awk '$2 == "total" {s += $1} END {printf "%d", s}')
  awk -v t="${tree:-0}" -v p="$1" -v c="${CALL_MIB:-63}" \
    'BEGIN { n = int((c * 1048576 - t) / p); print (n < 1 ? 1 : n) }'
}
# here: the ship/ folders in $1 -> .ckpt/NN/ of $STOW_PER_CALL pieces each, every piece checked
stow_pieces() {
  local per=${STOW_PER_CALL:-} sha="" d f src i=0
  for d in $1; do [ -f "$d/ship.sha256" ] && sha="$d/ship.sha256"; done
  [ -n "$sha" ] || { echo "stow: no ship.sha256 in $1"; return 1; }
  rm -rf .ckpt/[0-9][0-9]
  for f in $(awk '{print $2}' "$sha"); do
    src=""; for d in $1; do [ -f "$d/$f" ] && src="$d/$f"; done
    [ -n "$src" ] || { echo "stow: $f is in none of $1 (a ship call missed?)"; return 1; }
    [ -n "$per" ] || per=$(stow_per_call "$(stat -c %s "$src")")
    [ "$(sha256sum < "$src" | cut -d' ' -f1)" = "$(awk -v f="$f" '$2 == f {print $1}' "$sha")" ] \
      || { echo "stow: $src is damaged"; return 1; }
    d=$(printf ".ckpt/%02d" $((i / per))); mkdir -p "$d"; cp "$src" "$sha" "$d/"; i=$((i + 1))
  done
  echo "stow: $i pieces -> $(ls -d .ckpt/[0-9][0-9] | tr '\n' ' ')(carry one per call, then land)"
}
# the pieces in $LAND_DIR, checked against its ship.sha256, unpacked into runs/
land_runs() {
  local dir=${LAND_DIR:-/tmp/landing}
  [ -f "$dir/ship.sha256" ] || { echo "land: no ship.sha256 in $dir"; return 1; }
  (cd "$dir" && sha256sum -c --quiet ship.sha256) || { echo "land: pieces missing or damaged; nothing unpacked"; return 1; }
  local names   # tar's status is the pipeline's; -v lists what it unpacked, so one read of the pieces
  names=$( (cd "$dir" && cat $(awk '{print $2}' ship.sha256)) | tar -xv) || return 1
  echo "land: $(echo "$names" | cut -d/ -f1-2 | sort -u | tr '\n' ' ')"
}
# issue 67's sweep: each benchmark under its own time limit (its JSON is rewritten after every
# measurement, so one cut short keeps what it measured), then the tables from whatever came out
sweep_all() {
  local w=${SWEEP_WORKERS:-1,2,4,8,16} r=${SWEEP_REPEATS:-5} s
  for s in ${SWEEP_STEPS:-train render physics}; do
    echo "== sweep $s (workers $w, $r repeats)"
    case $s in
      # the conventional pipeline's largest N first: a time limit then cuts the slow small ones
      train)   timeout "${T_SWEEP_TRAIN:-220}" $py -m benchmarks.train --env metaworld/drawer-close \
                 --presets paper --pieces learn,fused,baseline --repeats "$r" \
                 --baseline-workers "$(echo "$w" | tr , '\n' | sort -rn | paste -sd, -)" \
                 --baseline-steps "${SWEEP_BASELINE_STEPS:-20}" ${SWEEP_TRAIN_ARGS:-} \
                 --out "$out/train.json" 2>&1 | quiet | tail -12 ;;
      render)  timeout "${T_SWEEP_RENDER:-130}" $py -m benchmarks.render --batch 4096 --size 64 128 \
                 --workers "$w" --repeats "$r" --actions scripted,random ${SWEEP_RENDER_ARGS:-} \
                 --out "$out/render.json" 2>&1 | quiet | grep -v '^  N=' | tail -16 ;;
      physics) timeout "${T_SWEEP_PHYSICS:-140}" $py -m benchmarks.physics --tasks ${SWEEP_TASKS:-drawer-close} \
                 --num-envs 4096 --steps 50 --workers "$w" --envs-per-worker 4 --repeats "$r" \
                 --native-steps 300 --pool-steps 50 \
                 ${SWEEP_PHYSICS_ARGS:-} --out "$out/physics.json" 2>&1 | quiet | grep -v '^  N=' | tail -8 ;;
      *) echo "sweep: unknown step $s (train render physics)"; return 2 ;;
    esac
  done
  $py -m benchmarks.sweep_tables "$out" > "$out/sweep.md" 2>&1   # = results_tables --sweep
  sed -n '/^README ratios/,$p' "$out/sweep.md"
}
# /tmp/analysis_$1 -> $2, written beside and renamed, so a kill mid-write leaves the last whole one
pack_analysis() { tar -czf "$2.part" -C /tmp "analysis_$1" && mv -f "$2.part" "$2"; }
# ant-nocolor's fast-preset throughput with rendering (the physics / render / learner split)
ant_bench() { timeout "${T_TRAIN:-200}" $py -m benchmarks.train --env ant-nocolor --presets fast \
                --set frame_stack=2 --repeats 2 ${ANT_BENCH_ARGS:-} --out "$out/train_ant.json" 2>&1 | quiet | tail -20; }
export PYTHONPATH=/tmp/site:$PWD MUJOCO_GL=egl PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
for s in $steps; do
  case $s in
    unpack)  t_unpack=$SECONDS
             mkdir -p /tmp/site && cat /tmp/carry/piece.* | $py -c "import lzma,shutil,sys; shutil.copyfileobj(lzma.open(sys.stdin.buffer), sys.stdout.buffer)" | tar -x -C /tmp/site || exit 3
             # compile caches from an earlier machine (carry .warpcache): Warp's CUDA kernels and
             # XLA executables, which otherwise take minutes on a fresh machine
             # (.warpcache/<name>.tgz.N: pieces of one archive, cache.tgz.N from ops.warp_aot,
             # gpucache.tgz.N from savecache; .warpcache/*.tgz: whole archives)
             mkdir -p /root/.cache "$JAX_COMPILATION_CACHE_DIR"
             for f in .warpcache/*.tgz; do [ -f "$f" ] && tar -xzf "$f" -C /; done
             for g in $(ls .warpcache/*.tgz.[0-9] 2>/dev/null | sed 's/\.[0-9]$//' | sort -u); do
               cat "$g".[0-9] | tar -xz -C /; done
             echo "compile caches: $(ls /root/.cache/warp/*/ 2>/dev/null | wc -l) warp entries, $(du -sh "$JAX_COMPILATION_CACHE_DIR" | cut -f1) jax"
             for f in .gl/*.deb; do dpkg -x "$f" /; done; ldconfig
             nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/device.txt"
             echo "unpack: $((SECONDS - t_unpack)) s (wheels, compile caches, EGL)" ;;
    render)  timeout "${T_RENDER:-150}" $py -m benchmarks.render ${RENDER_ARGS:---batch 1024 4096 --size 64 128 --workers 16} \
               --out "$out/render.json" 2>&1 | quiet | tail -20 ;;
    physics) timeout "${T_PHYSICS:-200}" $py -m benchmarks.physics ${PHYSICS_ARGS:---num-envs 4096 --native-steps 500 --workers 16 --pool-steps 50} \
               --out "$out/physics.json" 2>&1 | quiet | tail -20 ;;
    train)   timeout "${T_TRAIN:-200}" $py -m benchmarks.train --presets ${TRAIN_PRESETS:-fast,paper} \
               --repeats 2 ${TRAIN_SET:-} --out "$out/train${TRAIN_TAG:-}.json" 2>&1 | quiet | tail -20 ;;
    sweep)   sweep_all ;;
    ceiling) # the encoder's conv rate against the chip's matmul rate (benchmarks.conv_ceiling)
             timeout "${T_CEILING:-150}" $py -m benchmarks.conv_ceiling ${CEILING_ARGS:-} \
               --out "$out/conv_ceiling.json" 2>&1 | tail -${CEILING_LINES:-40} ;;
    learn)   learn_runs "${LEARN_TASK:-drawer-close}" ;;
    learnbg) learn_bg "${LEARN_TASK:-drawer-close}" ;;
    follow)  follow_runs "${LEARN_TASK:-drawer-close}" "${FOLLOW_UNTIL:-540}" ;;
    stopbg)  stop_bg "${LEARN_TASK:-drawer-close}" ;;
    drift)   # experiments.dtype_drift at the fast preset: bfloat16's gradients against float32's
             timeout "${T_DRIFT:-300}" $py -m experiments.dtype_drift --task "${DRIFT_TASK:-window-open}" \
               --num-envs 32 --no-dyn --standardize-fused true --iterations "${DRIFT_ITERS:-6}" \
               --out "$out/drift" 2>&1 | quiet | grep -E '^iteration|\| all \||wrote' ;;
    rerun)   # experiments.rerun_check: one program (default: window-open's 4M one) run twice from
             # one key in one process, as it is and with XLA's deterministic GPU ops
             for v in ${RERUN_VARIANTS:-plain det}; do
               xla=""
               case $v in plain) ;; det) xla="--xla_gpu_deterministic_ops=true" ;;
                 *) echo "rerun: unknown variant $v (plain det)"; exit 2 ;; esac
               echo "== rerun $v"
               XLA_FLAGS="$xla" timeout "${T_RERUN:-180}" $py -m experiments.rerun_check \
                 ${RERUN_ARGS:---task window-open --preset fast --seeds 2 --num-envs 128 --no-dyn --standardize-fused true --compute-dtype bfloat16} \
                 --iterations "${RERUN_ITERS:-5}" --out "$out/rerun_$v" 2>&1 | quiet | grep -E '^\||identical|difference|seed'
             done ;;
    learnab) for v in ${LEARNAB_VARIANTS:-base flat nocb}; do
               set_v="" xla=""
               case $v in base) ;; flat) set_v="--set flatten_optimizer=true" ;;
                 nocb) xla="--xla_gpu_enable_command_buffer=" ;;
                 *) echo "learnab: unknown variant $v (base flat nocb)"; exit 2 ;; esac
               echo "== learnab $v"
               XLA_FLAGS="$xla" timeout "${T_LEARNAB:-100}" $py -m benchmarks.train --env toy/reach \
                 --presets "${LEARNAB_PRESET:-paper}" --pieces learn --repeats 2 --set compute_dtype=bfloat16 \
                 $set_v ${TRAIN_SET:-} --out "$out/learn_ab_$v.json" 2>&1 | quiet | tail -3
             done ;;
    pickdtype) LEARN_FLAGS="${LEARN_FLAGS:-} $($py - "$out/train_s2.json" "$out/train_s2bf16.json" <<'EOF'
import json, os, sys
fused_s = lambda p: json.load(open(p))["presets"][0]["fused_s"]
f32_json, bf16_json = sys.argv[1:]
try:
  stand_in = "PICK_F32_S" in os.environ and not os.path.exists(f32_json)
  f32 = float(os.environ["PICK_F32_S"]) if stand_in else fused_s(f32_json)
  bf16 = fused_s(bf16_json)
except (OSError, KeyError, IndexError, ValueError) as e:   # a bench that did not finish
  sys.exit(print(f"pickdtype: float32 ({e!r})", file=sys.stderr))
print(f"pickdtype: float32 {f32:.2f} s, bfloat16 {bf16:.2f} s per iteration", file=sys.stderr)
if bf16 < 0.85 * f32:
  print("--compute-dtype bfloat16")
EOF
)"; echo "$LEARN_FLAGS" > "${LEARN_FLAGS_FILE:-/tmp/learn_flags}" ;;   # for later calls on this machine
    profile) # one fused chunk of the fast preset under jax.profiler; its busiest ops come back as text
             timeout "${T_TRAIN:-200}" $py -m benchmarks.train --presets ${PROFILE_PRESET:-fast} \
               --pieces fused --repeats 2 --profile /tmp/profile ${TRAIN_SET:-} --out "$out/profile.json" 2>&1 \
               | quiet | grep -v '^ *[0-9.]* ms  *0\.[0-9]%' | head -${PROFILE_LINES:-150}
             for d in /tmp/profile/*/; do n=$(basename "$d")
               cp "$d/summary.txt" "$out/profile_$n.txt" 2>/dev/null; cp "$d/ops.csv" "$out/profile_${n}_ops.csv" 2>/dev/null
             done ;;
    analyse) analyse_runs "${ANALYSE_RUNS:-${LEARN_TASK:-drawer-close}}" ;;
    ship)    ship_runs "${SHIP_RUNS:-${LEARN_TASK:-drawer-close}}" || exit 4 ;;
    land)    land_runs || exit 4 ;;
    stow)    stow_pieces "${STOW_FROM:?STOW_FROM: the ship/ folders the ship calls brought back}" || exit 4 ;;
    antbench) ant_bench ;;
    antlearn) learn_runs ant-nocolor ;;
    ant)     ant_bench; learn_runs ant-nocolor ;;
    savecache) # Warp kernel + XLA caches into $OUT as <=15 MB pieces (gpucache.tgz.N): put them in
             # .warpcache/ here and carry it next time (unpack restores them)
             tar -czf - /root/.cache/warp "$JAX_COMPILATION_CACHE_DIR" 2>/dev/null \
               | split -b 15m -d -a 1 - "$out/gpucache.tgz."; ls -la "$out"/gpucache.tgz.* ;;
    *) echo "unknown step $s (unpack render physics train learnab profile learn learnbg follow stopbg drift rerun pickdtype antbench antlearn ant analyse ship stow land savecache ceiling sweep)"; exit 2 ;;
  esac
done
