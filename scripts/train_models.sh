#!/usr/bin/env bash
# Train the shipped checkpoints of models/ from scratch on this CPU: the doc 000 support-terrain
# models (chains rigid, flexible; this header's steps 1-2), doc 001 terrain (terrain), doc 002
# attitude (attitude), doc 003 cost of transport (cot) and doc 004 holds (holds): each chain's
# function below says what it simulates, trains and evaluates.
#
#   bash scripts/train_models.sh [WORK_DIR]      # default WORK_DIR: tmp/train_models (gitignored)
#
# 1. simulates training runs with `terrainstudio simulate` (tracked robot, 120 s each, no camera:
#    the keyframe maps and their visual features come from the lidar) at seeds 100-105 of
#    indoor_obstacles (rigid) and outdoor_flexible (flexible); the evaluation and sample seeds
#    (0-9) are refused;
# 2. trains two chains side by side, one CPU thread each (the machine has two cores), every step
#    under a wall-time cap (the trainer keeps the checkpoint that was best on validation), so the
#    script ends within 45 minutes whatever the load:
#      rigid:    WORK/rigid_r_stage1 (r, lr 1e-3) -> models/rigid_r (r, lr 1e-4)
#                -> models/rigid_r_kkt (r+kkt from rigid_r, doc 000: the same pre-training)
#                -> WORK/pose_regressor (g_omega on rigid_r's maps, eq. 5-6)
#                -> models/rigid_r_p (r+p from rigid_r with the frozen g_omega)
#      flexible: models/flexible_r (r with the visual features: Table II's r, trained on the same
#                runs) -> WORK/soft_r_kkt_stage1 (soft r+kkt,
#                lr 1e-3: its rigid sub-network h_r starts from flexible_r) -> models/soft_r_kkt
#                (the same at lr 1e-4); checkpoints picked on the validation loss
#    validation: the last simulated run of each world (whole-session split, learn.splits).
# Environment: BUDGET_SCALE (multiplies every cap, default 1.25: 31 min of caps per chain), DURATION, SEEDS_RIGID, SEEDS_FLEX,
# MODELS (output folder, default models), TS (the terrainstudio command), CHAINS (default all six;
# "rigid flexible": the doc 000 models alone, < 45 min; only the named chains' checkpoints are
# replaced), LANES (below), THREADS (per chain, default 1), REUSE=1 (keep
# the intermediate checkpoints of WORK that exist, e.g. flexible_r, to rerun a later stage).
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${1:-tmp/train_models}
SCALE=${BUDGET_SCALE:-1.25}
DURATION=${DURATION:-120}
SEEDS_RIGID=${SEEDS_RIGID:-"100 101 102 103 104 105"}
SEEDS_FLEX=${SEEDS_FLEX:-"100 101 102 103 104 105"}
TS=${TS:-.venv/bin/terrainstudio}
FINAL=${MODELS:-models}
MODELS="$WORK/models"   # written here, moved to $FINAL at the end (tests never see half a set)
DATA="$WORK/data"
rm -rf "$MODELS"
mkdir -p "$DATA/rigid" "$DATA/flexible" "$MODELS" "$WORK/logs" "$FINAL"
cap() { python3 -c "print(max(1, int($1 * $SCALE)))"; }
start=$(date +%s)
log() { echo "[$(( $(date +%s) - start )) s] $*"; }

simulate() {  # world folder seeds...
  local world=$1 dir=$2; shift 2
  for s in "$@"; do
    case " 0 1 2 3 4 5 6 7 8 9 " in *" $s "*) echo "seed $s is an evaluation seed" >&2; exit 2;; esac
    [ -f "$dir/${world}_s$s/manifest.json" ] || \
      OMP_NUM_THREADS=1 $TS simulate --world "$world" --seed "$s" --duration "$DURATION" --no-camera --out "$dir" >/dev/null
  done
}

THREADS=${THREADS:-1}
CHAINS=${CHAINS:-"rigid flexible terrain cot holds attitude"}
REUSE=${REUSE:-0}   # 1: keep intermediate checkpoints of WORK that exist (a rerun of one stage)
common=(--threads "$THREADS" --no-progress --crop 64 --val-crop 64 --batch 8 --width 12 --epochs 100000)
have() { [ "$REUSE" = 1 ] && [ -f "$1/card.json" ]; }

rigid_chain() {
  simulate indoor_obstacles "$DATA/rigid" $SEEDS_RIGID
  log "rigid: simulated"
  $TS train support --method r --data "$DATA/rigid" --out "$WORK/rigid_r_stage1" --lr 1e-3 --time-limit "$(cap 480)" "${common[@]}"
  $TS train support --method r --init "$WORK/rigid_r_stage1" --data "$DATA/rigid" --out "$MODELS/rigid_r" --lr 1e-4 \
    --time-limit "$(cap 240)" "${common[@]}"
  log "rigid: rigid_r"
  $TS train support --method r+kkt --init "$MODELS/rigid_r" --data "$DATA/rigid" --out "$MODELS/rigid_r_kkt" --lr 1e-4 \
    --w-kkt 3 --time-limit "$(cap 360)" "${common[@]}"
  log "rigid: rigid_r_kkt"
  $TS train pose-regressor --data "$DATA/rigid" --maps "$MODELS/rigid_r" --out "$WORK/pose_regressor" --threads 1 \
    --no-progress --epochs 100000 --time-limit "$(cap 120)"
  $TS train support --method r+p --regressor "$WORK/pose_regressor" --init "$MODELS/rigid_r" --data "$DATA/rigid" \
    --out "$MODELS/rigid_r_p" --lr 1e-4 --w-p 0.1 --time-limit "$(cap 300)" "${common[@]}"
  log "rigid: rigid_r_p"
}

flexible_chain() {
  simulate outdoor_flexible "$DATA/flexible" $SEEDS_FLEX
  log "flexible: simulated"
  have "$WORK/flexible_r" || $TS train support --method r --features --data "$DATA/flexible" --out "$WORK/flexible_r" \
    --lr 1e-3 --time-limit "$(cap 480)" "${common[@]}"
  rm -rf "$MODELS/flexible_r" && cp -r "$WORK/flexible_r" "$MODELS/flexible_r"  # Table II's r (same data)
  log "flexible: flexible_r"
  soft=(--method r+kkt --soft --data "$DATA/flexible" --w-kkt 10 --w-l2 0.1)
  $TS train support "${soft[@]}" --init "$WORK/flexible_r" --out "$WORK/soft_r_kkt_stage1" --lr 1e-3 \
    --time-limit "$(cap 780)" "${common[@]}"
  $TS train support "${soft[@]}" --init "$WORK/soft_r_kkt_stage1" --out "$MODELS/soft_r_kkt" --lr 1e-4 \
    --time-limit "$(cap 240)" "${common[@]}"
  log "flexible: soft_r_kkt"
}

holds_chain() {  # doc 004 (docs/HOLDS.md): the hold CNN and its Table II rows; Tables I / II on seeds 0 (held out)
  # HOLDS_SPREAD_SEEDS="1,2": also trains the four CNNs at those seeds (WORK/holds_spread, one process
  # per seed beside the shipped seed 0's) and prints the seed-to-seed spread and the margins of Table II
  # (6,000 steps per CNN, 10-15 min each on one core: about an hour with the spread seeds on 2 cores);
  # HOLDS_LR_DECAY: the learning-rate schedule of every CNN, cosine (the shipped models) or none (constant)
  local d="$DATA/holds" lite=(--no-features --lidar-beams 91 --lidar-line-rate 5) pids=() s w
  local spread=${HOLDS_SPREAD_SEEDS:-}
  local hold_train=(--threads 1 --no-progress --max-steps "${HOLDS_STEPS:-6000}" --epoch-size 32000 --batch 32 --lr 1e-3
                    --standardize --dropout 0.5 --val "$d/val" --lr-decay "${HOLDS_LR_DECAY:-cosine}")
  mkdir -p "$d/train" "$d/val" "$d/eval"
  times > "$WORK/logs/holds_times0"  # CPU time of the finished child processes (this shell's builtin)
  for w in holds_wall holds_floor holds_stairs; do
    # training runs (1 image / s, the tilt swept with a period drawn per seed), a validation run of its
    # own seed per terrain (checkpoint selection sees every terrain at every tilt), the held-out run
    for s in ${SEEDS_HOLDS:-100 101} val:${SEED_HOLDS_VAL:-102} eval:0; do
      local split=train seed=$s dur=${DURATION_HOLDS:-40}
      case $s in val:*) split=val seed=${s#val:} dur=${DURATION_HOLDS_VAL:-20};;
                 eval:*) split=eval seed=${s#eval:} dur=${DURATION_HOLDS_EVAL:-40};; esac
      case "$split: 0 1 2 3 4 5 6 7 8 9 " in train:*" $seed "*|val:*" $seed "*) echo "seed $seed is an evaluation seed" >&2; exit 2;; esac
      [ -f "$d/$split/${w}_s$seed/manifest.json" ] || OMP_NUM_THREADS=1 $TS simulate --world "$w" --seed "$seed" \
        --duration "$dur" "${lite[@]}" --out "$d/$split" >/dev/null &
      pids+=($!)
    done
    for p in "${pids[@]}"; do wait "$p"; done  # one terrain's four runs at a time
    pids=()
  done
  log "holds: simulated"
  rm -rf "$WORK/holds_spread" && mkdir -p "$WORK/holds_spread"
  for s in ${spread//,/ }; do  # one process per spread seed; the cores are shared with seed 0's
    OMP_NUM_THREADS=1 $TS train holds --data "$d/train" --out "$WORK/holds_spread/s$s" --method cnn,no_angle,i_only,d_only \
      --seeds "$s" "${hold_train[@]}" > "$WORK/logs/holds_spread_s$s.txt" &
    pids+=($!)
  done
  OMP_NUM_THREADS=1 $TS train holds --data "$d/train" --out "$MODELS" --method cnn,no_angle,i_only,d_only,svm "${hold_train[@]}"
  log "holds: trained"
  if [ -n "$spread" ]; then
    for p in "${pids[@]}"; do wait "$p"; done
    for s in ${spread//,/ }; do  # holds_<method> of seed s -> holds_spread/holds_<method>_s<s>
      for m in "$WORK/holds_spread/s$s"/holds_*; do mv "$m" "$WORK/holds_spread/$(basename "$m")_s$s"; done
      rmdir "$WORK/holds_spread/s$s"
    done
    log "holds: spread seeds $spread trained"
    OMP_NUM_THREADS=1 $TS evaluate holds "$MODELS"/holds_* "$WORK/holds_spread"/holds_* --data "$d/eval" --write-card --json \
      > "$WORK/logs/holds_eval.json"
    .venv/bin/python scripts/holds_spread.py "$WORK/logs/holds_eval.json" --write-card "$MODELS" | tee "$WORK/logs/holds_tables.txt"
  else
    OMP_NUM_THREADS=1 $TS evaluate holds "$MODELS"/holds_* --data "$d/eval" --write-card | tee "$WORK/logs/holds_tables.txt"
  fi
  times > "$WORK/logs/holds_times1"
  log "holds: evaluated; CPU $(cat "$WORK/logs/holds_times0" "$WORK/logs/holds_times1" | awk 'NR % 2 == 0 {
    split($1, u, "m"); split($2, s, "m"); c[NR] = u[1] * 60 + u[2] + s[1] * 60 + s[2] } END { printf "%.1f", (c[4] - c[2]) / 60 }') min"
}

terrain_chain() {  # doc 001 (docs/TERRAIN.md): ERFNet + skip + Mean Teacher from weak labels; held-out seeds 0-1
  local d="$DATA/terrain"
  local sim=(--world terrain_classes --duration 120 --rate 100 --camera-rate 2 --image-size 160x120 --no-features
             --keyframe-interval 60 --lidar-beams 91 --lidar-line-rate 10)
  mkdir -p "$d/train" "$d/val" "$d/eval"
  for s in ${SEEDS_TERRAIN:-100 101 102} val:103 eval:0 eval:1; do
    local split=train seed=$s
    case $s in val:*) split=val seed=${s#val:};; eval:*) split=eval seed=${s#eval:};; esac
    case "$split: 0 1 2 3 4 5 6 7 8 9 " in train:*" $seed "*|val:*" $seed "*) echo "seed $seed is an evaluation seed" >&2; exit 2;; esac
    [ -f "$d/$split/terrain_classes_s$seed/manifest.json" ] || OMP_NUM_THREADS=1 $TS simulate "${sim[@]}" \
      --seed "$seed" --out "$d/$split" >/dev/null
  done
  log "terrain: simulated"
  # weak labels: the simulator's true change times as transitions -> propagation (+ ground reaction score)
  OMP_NUM_THREADS=1 $TS train terrain --labels truth --data "$d/train" --val "$d/val" --out "$MODELS/terrain_erfnet" \
    --steps "${STEPS_TERRAIN:-300}" --time-limit "$(cap 3600)" --threads "$THREADS" --no-progress  # ~450 s CPU
  log "terrain: trained"
  OMP_NUM_THREADS=1 $TS evaluate terrain "$MODELS/terrain_erfnet" --data "$d/eval" --json > "$WORK/terrain_eval.json"
  OMP_NUM_THREADS=1 $TS evaluate terrain "$MODELS/terrain_erfnet" --data "$d/eval"
  log "terrain: evaluated on held-out seeds 0-1"
}

cot_chain() {  # doc 003 (docs/COT.md): every Table I learner, online, on terrain_patches; Table I on seeds 0-9
  local d="$DATA/cot" lite=(--rate 10 --keyframe-interval 100 --no-features --lidar-beams 91 --lidar-line-rate 10)
  mkdir -p "$d/train" "$d/eval"
  for s in ${SEEDS_COT:-100 101}; do  # training runs (robot RGB-D view)
    case " 0 1 2 3 4 5 6 7 8 9 " in *" $s "*) echo "seed $s is an evaluation seed" >&2; exit 2;; esac
    [ -f "$d/train/terrain_patches_s$s/manifest.json" ] || OMP_NUM_THREADS=1 $TS simulate --world terrain_patches \
      --seed "$s" --duration "${DURATION_COT:-300}" "${lite[@]}" --out "$d/train" >/dev/null
  done
  for s in 0 1 2 3 4 5 6 7 8 9; do  # held-out runs with their aerial scans (never trained on)
    [ -f "$d/eval/terrain_patches_s$s/manifest.json" ] || OMP_NUM_THREADS=1 $TS simulate --world terrain_patches \
      --seed "$s" --duration "${DURATION_COT:-300}" "${lite[@]}" --no-camera --aerial 0.1 --out "$d/eval" >/dev/null
  done
  log "cot: simulated"
  rm -f "$d/train/cot_features.sqlite"*
  OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 $TS train cot --data "$d/train" --out "$MODELS/cot"
  OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 $TS evaluate cot "$MODELS/cot" --data "$d/eval" --max-pairs 5 --write-card \
    | tee "$WORK/logs/cot_table1.txt"
  log "cot: cot"
}

attitude_chain() {  # doc 002 (docs/ATTITUDE.md): linear / PWC / GP of roll and pitch; Table 5.1 on seeds 0-9
  local d="$DATA/attitude" lite=(--no-camera --no-features --keyframe-interval 100)
  mkdir -p "$d/train" "$d/eval"
  for s in ${SEEDS_ATT:-100 101 102 103}; do  # training runs (the operator changes flipper modes before obstacles)
    case " 0 1 2 3 4 5 6 7 8 9 " in *" $s "*) echo "seed $s is an evaluation seed" >&2; exit 2;; esac
    [ -f "$d/train/indoor_obstacles_s$s/manifest.json" ] || OMP_NUM_THREADS=1 $TS simulate --world indoor_obstacles \
      --seed "$s" --duration "${DURATION_ATT:-120}" "${lite[@]}" --out "$d/train" >/dev/null
  done
  for s in 0 1 2 3 4 5 6 7 8 9; do  # held-out runs (never trained on)
    [ -f "$d/eval/indoor_obstacles_s$s/manifest.json" ] || OMP_NUM_THREADS=1 $TS simulate --world indoor_obstacles \
      --seed "$s" --duration "${DURATION_ATT_EVAL:-40}" "${lite[@]}" --out "$d/eval" >/dev/null
  done
  log "attitude: simulated"
  OMP_NUM_THREADS=1 $TS train attitude --data "$d/train" --out "$MODELS/attitude" --threads 1 --seed 0
  OMP_NUM_THREADS=1 $TS evaluate attitude "$MODELS/attitude" --data "$d/eval" --write-card | tee "$WORK/logs/attitude_table5_1.txt"
  OMP_NUM_THREADS=1 $TS evaluate attitude "$MODELS/attitude" --data "$d/eval" --common-frames --write-card \
    | tee "$WORK/logs/attitude_table5_1_common_frames.txt"  # the same frames at every distance
  log "attitude: attitude"
}

# The chains run in two lanes, one per core, each lane's chains one after the other: the support
# chains' steps are wall-time capped, so sharing a core with more than one other chain would cut
# their training short. LANES: the lanes (chain names joined by commas), CHAINS: which of them run.
LANES=${LANES:-"rigid,terrain,attitude flexible,holds,cot"}
lane() {  # chains of one lane, in order; the first failure ends the lane
  local c
  for c in ${1//,/ }; do
    case " $CHAINS " in *" $c "*)
      "${c}_chain" > "$WORK/logs/$c.log" 2>&1 &  # its own job: set -e stays in force inside the chain
      wait $! || return $?;;
    esac
  done
}
for c in $CHAINS; do
  case ",${LANES// /,}," in *",$c,"*) ;; *) echo "chain $c is in no lane of LANES ($LANES)" >&2; exit 2;; esac
done
pids=()
for l in $LANES; do
  lane "$l" &
  pids+=($!)
done
status=0
for p in "${pids[@]}"; do wait "$p" || status=$?; done
for c in $CHAINS; do grep -E '^\[|^wrote|error' "$WORK/logs/$c.log" || true; done
rm -rf "$MODELS"/*/last
if [ "$status" = 0 ]; then
  for m in "$MODELS"/*/; do
    n=$(basename "$m")
    rm -rf "${FINAL:?}/$n"
    mv "$m" "$FINAL/$n"
  done
  du -sh "$FINAL"/*
fi
log "done (status $status)"
exit $status
