#!/usr/bin/env bash
# The next embedded default `weights/demo` in one resumable command: `bash weights/make_demo.sh [RUNS [START]]`,
# START the default it continues and is compared with (default: weights/demo).
#
# It continues the current default through the service's image path (every mosaic is the rig's 1920x1080 JPEGs
# through the service's decode, resize and crop: `--image-path service`, the default), because 3 hours of a 2-core
# CPU do not train one from scratch that drives: the from-scratch recipe this replaced (a VAE, 40 min of training,
# a DAgger round of 25 min: `git log -p weights/make_demo.sh`) failed 100% and 96% of its validation episodes
# (benchmarks/results/experiments/demo-eval-cpu-avx512-demo-bfloat16-validation-scratch-p1.md and -p2.md), and the
# current default's own line took about 6 hours (docs/demo.md#how-the-runs-got-here). Measured on a 2-core AVX-512
# CPU (the run that made today's default): next 34 min, next2 26 min, val and val2 5 min each, closed-* 12-16 min
# each, test 13 min: 2 h 2 min in all; AVX2 hosts not timed (a plan takes 2.4x as long there). Every stage
# that finished is skipped on a rerun (RUNS/done/<stage>; wall times in RUNS/timings.txt); an interrupted training
# stage starts again from the start. Model choices use the validation split only; the test split runs once, on a
# candidate that beats the current default on validation.
#
#   start    the current default as a training start (`export.training_start`): its action branch in float32 with
#            a seeded video head, and its VAE with the latent statistics it was trained on (the served encoder)
#   next     120 new expert episodes (half disturbed) and a DAgger round of the default on 40 roads no earlier
#            round drove, all through the service's image path; braking samples drawn 4x as often; 25 min at
#            lr 5e-5 with its EMA, no video loss (the video head is a seeded one, so the action blocks train alone)
#   export   the two-branch form in bf16, for the joint-vs-cached check
#   val      its validation report (60 scenes, 24 closed-loop episodes of 20 s, the joint-vs-cached check)
#   next2    a second DAgger round: next's own rollouts on 40 further roads, with next's data; 20 min more
#   export2  next2's two-branch form; val2 its validation report as val's
#   closed-* the choice's evals, of next, next2 and the current default on this machine: 100 closed-loop
#            validation episodes past the first 50, which every earlier default was chosen on (a 95% interval of
#            about +-9 points, against +-19 at 24 episodes)
#   choose   the best closed-loop score there, next or next2, only if it beats the current default's
#   deploy   its deploy form (the action branch, what is committed: 12.3 MB, inside the binary budget)
#   test     the deploy form on the test split, once: 200 scenes and 100 closed-loop episodes of 20 s
set -euo pipefail
R=${1:-runs}
START=${2:-weights/demo}
PS=".venv/bin/planner-service"
PY=".venv/bin/python"
mkdir -p "$R/done"
export OMP_NUM_THREADS=1

stage() {  # stage NAME COMMAND...: run COMMAND unless NAME finished before; record its wall time
    local name=$1
    shift
    if [[ -e "$R/done/$name" ]]; then
        echo "skip $name (done)"
        return
    fi
    local t0=$SECONDS
    "$@"
    echo "$name $((SECONDS - t0)) s" >>"$R/timings.txt"
    touch "$R/done/$name"
}

EVAL="--split validation --threads 1 --jobs 2 --steps 2"
CLOSED="$EVAL --scenes 8 --episodes 100 --episode-skip 50 --joint-scenes 0 --state-only-steps 0"
# both rounds: the served encoder, 40 DAgger roads, braking samples 4x, no video loss; each its own time budget
TRAIN=(--vae "$R/start/vae.pt" --dagger-episodes 40 --state-dropout 0.25 --brake-weight 3 --lr 5e-5 --draws 8
    --steps 100000 --video-every 0 --jobs 2 --no-progress)

stage start $PY -c "from planner_service.demo.export import training_start as t; t('$START', '$R/start')"
stage next $PS train-demo "$R/next" "${TRAIN[@]}" --init "$R/start/init" --dagger "$R/start/init" \
    --dagger-skip 120 --episodes 120 --perturbed-share 0.5 --time-budget-s 1500
stage export $PY -c "from planner_service.demo.export import export_checkpoint as e; e('$R/next/latest', '$R/export')"
stage val $PS eval-demo "$R/export" $EVAL --scenes 60 --episodes 24 --joint-scenes 8 --out "$R/val"
stage next2 $PS train-demo "$R/next2" "${TRAIN[@]}" --init "$R/next/latest" --dagger "$R/next/latest" \
    --data "$R/next/data/part-0" "$R/next/data/part-1" "$R/next/dagger/part-0" "$R/next/dagger/part-1" \
    --dagger-skip 160 --time-budget-s 1200
stage export2 $PY -c "from planner_service.demo.export import export_checkpoint as e; e('$R/next2/latest', '$R/export2')"
stage val2 $PS eval-demo "$R/export2" $EVAL --scenes 60 --episodes 24 --joint-scenes 8 --out "$R/val2"
stage closed-next $PS eval-demo "$R/export" $CLOSED --out "$R/closed-next"
stage closed-next2 $PS eval-demo "$R/export2" $CLOSED --out "$R/closed-next2"
stage closed-default $PS eval-demo "$START" $CLOSED --out "$R/closed-default"
stage choose $PY - "$R" <<'CHOOSE'
import json
import sys
from pathlib import Path

runs = Path(sys.argv[1])
score = {c: json.loads((runs / f"closed-{c}.json").read_text())["closed_loop"]["model"]["score"]
         for c in ("next", "next2", "default")}
best = max(("next", "next2"), key=score.get)
better = score[best] > score["default"]
print(f"validation closed-loop scores {score}: " + (f"{best} is better" if better else "NOT better"))
(runs / "chosen").write_text(f"{best}\n" if better else "NOT better than the current default\n")
CHOOSE
if grep -q "NOT better" "$R/chosen"; then
    echo "no candidate beats the current default on validation: nothing to ship, the test split unseen"
    exit 0
fi
EXPORT="$R/export"
[[ $(cat "$R/chosen") == next2 ]] && EXPORT="$R/export2"
stage deploy $PS strip "$EXPORT" "$R/deploy"
stage test $PS eval-demo "$R/deploy" --split test --scenes 200 --episodes 100 --threads 1 --jobs 2 --steps 2 \
    --out "$R/test"
echo "to ship: rm -r weights/demo && cp -r $R/deploy weights/demo;" \
    "cp $R/test.{json,md} to benchmarks/results/demo-eval-<machine>-demo-<dtype>-test.{json,md}"
