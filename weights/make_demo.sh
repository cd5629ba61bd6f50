#!/usr/bin/env bash
# The embedded default `weights/demo` in one resumable command: `bash weights/make_demo.sh [RUNS]`.
#
# At most 3 hours on a 2-core CPU: the stages' budgets and measured costs add up to about 2 h 55 min there (each
# stage's wall time goes to RUNS/timings.txt). Every stage that finished is skipped on a rerun (RUNS/done/<stage>),
# and an interrupted one resumes from what it wrote: the VAE and each data part are skipped once written, and a
# training stage starts again from its --init. Every mosaic goes through the service's image path (the rig's
# 1920x1080 JPEGs, the service's decode, resize and crop: `--image-path service`, the default). Model choices use
# the validation split only; the test split runs once, at the end, on the chosen checkpoint.
#
#   p1       the demo VAE as an autoencoder (15 min), the expert's data (160 episodes, half disturbed, about
#            9 min with 2 jobs), 40 min of training
#   p2       a DAgger round of p1 (40 rollouts, about 16 min), braking samples drawn 4x as often, 25 min from p1
#   export   p1 and p2 in bf16 with both branches (the form that is committed: the loader strips the video branch
#            at start-up; at most 16 MB)
#   choose   validation evals of both (60 scenes, 24 episodes, the joint-vs-cached check; about 13 min each);
#            the better by the closed-loop score, proposed only if it beats the current default's validation
#            score (benchmarks/results/demo-eval-cpu-avx2-demo-float32-validation.json)
#   test     the chosen one on the test split, once: 200 scenes and 100 closed-loop episodes of 20 s (about
#            45 min with 2 jobs), the report for benchmarks/results/
set -euo pipefail
R=${1:-runs}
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

V="--vae $R/p1/vae.pt --state-dropout 0.25 --draws 8 --steps 100000 --jobs 2 --no-progress"
D1="$R/p1/data/part-0 $R/p1/data/part-1"
EVAL="--threads 1 --jobs 2 --steps 2"
CURRENT=benchmarks/results/demo-eval-cpu-avx2-demo-float32-validation.json

stage p1 $PS train-demo "$R/p1" --vae-minutes 15 --vae-episodes 60 --episodes 160 --perturbed-share 0.5 \
    --state-dropout 0.35 --lr 4e-4 --draws 8 --steps 100000 --time-budget-s 2400 --jobs 2 --no-progress
stage p2 $PS train-demo "$R/p2" $V --data $D1 --init "$R/p1/latest" --dagger "$R/p1/latest" --dagger-episodes 40 \
    --brake-weight 3 --lr 2e-4 --time-budget-s 1500
for p in p1 p2; do
    stage "export-$p" $PY -c "from planner_service.demo.export import export_checkpoint as e; e('$R/$p/latest', '$R/export-$p')"
    stage "val-$p" $PS eval-demo "$R/export-$p" --split validation --scenes 60 --episodes 24 --joint-scenes 8 $EVAL \
        --out "$R/val-export-$p"
done
stage choose $PY - "$R" "$CURRENT" <<'CHOOSE'
import json
import sys
from pathlib import Path

runs, current = Path(sys.argv[1]), json.loads(Path(sys.argv[2]).read_text())
score = {c: json.loads((runs / f"val-{c}.json").read_text())["closed_loop"]["model"]["score"]
         for c in ("export-p1", "export-p2")}
best = max(score, key=score.get)
size = sum(f.stat().st_size for f in (runs / best).iterdir()) / 2**20
base = current["closed_loop"]["model"]["score"]
print(f"validation scores {score}, current default {base:.3f}; best candidate {best}, {size:.1f} MB")
if size > 16:
    sys.exit(f"{best} is {size:.1f} MB, over the 16 MB budget")
(runs / "chosen").write_text(best + ("\n" if score[best] > base else "\nNOT better than the current default\n"))
CHOOSE
C=$(head -1 "$R/chosen")
stage test $PS eval-demo "$R/$C" --split test --scenes 200 --episodes 100 --joint-scenes 8 $EVAL --out "$R/test-$C"
cat "$R/chosen"
echo "to ship (only where $R/chosen does not say NOT better): rm -r weights/demo && cp -r $R/$C weights/demo;" \
    "cp $R/test-$C.json benchmarks/results/demo-eval-cpu-avx2-demo-float32-test.json (and .md)"
