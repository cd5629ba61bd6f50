#!/usr/bin/env bash
# The embedded default `weights/demo`, run by run: `bash weights/make_demo.sh [RUNS]` (about 6 hours on a 2-core
# CPU). Each run stops on a time budget, so its step count depends on the machine (this CPU's are in
# benchmarks/results/); each run starts from an earlier one and trains on the data gathered so far; a run with
# --dagger first adds that checkpoint's own closed-loop rollouts, labelled by the expert, under RUNS/NAME/dagger.
set -euo pipefail
R=${1:-runs}
T=".venv/bin/planner-service train-demo"
V="--vae $R/p1/vae.pt --state-dropout 0.25 --draws 8 --steps 100000 --jobs 2 --no-progress"
D="$R/p1/data/part-0 $R/p1/data/part-1"
add() { D="$D $R/$1/dagger/part-0 $R/$1/dagger/part-1"; }

# the demo VAE trained as an autoencoder (22 min), the expert's data (200 episodes, half disturbed), 2400 s
$T $R/p1 --vae-minutes 22 --episodes 200 --perturbed-share 0.5 --state-dropout 0.35 --lr 4e-4 --draws 8 \
    --steps 100000 --time-budget-s 2400 --jobs 2 --no-progress
# DAgger rounds 1-3 (round 3's model is not kept: its data is)
$T $R/p2 $V --data $D --init $R/p1/latest --dagger $R/p1/latest --dagger-episodes 80 --lr 3e-4 --time-budget-s 1080; add p2
$T $R/p3 $V --data $D --init $R/p2/latest --dagger $R/p2/latest --dagger-episodes 80 --lr 2e-4 --time-budget-s 900; add p3
$T $R/p4 $V --data $D --init $R/p3/latest --dagger $R/p3/latest --dagger-episodes 60 --lr 1.5e-4 --time-budget-s 480; add p4
# braking samples drawn 4x as often, from p3; round 4; more steps; round 5 (its model is not kept: its data is)
$T $R/p6 $V --data $D --init $R/p3/latest --brake-weight 3 --lr 5e-5 --time-budget-s 600
$T $R/p8 $V --data $D --init $R/p6/latest --dagger $R/p6/latest --dagger-episodes 60 --brake-weight 3 --lr 5e-5 \
    --time-budget-s 900; add p8
$T $R/p9b $V --data $D --init $R/p8/latest --brake-weight 3 --lr 5e-5 --time-budget-s 900 --threads 1
$T $R/p10 $V --data $D --init $R/p9b/latest --dagger $R/p9b/latest --dagger-episodes 60 --brake-weight 3 --lr 5e-5 \
    --time-budget-s 720; add p10
# the long run, from p9b; round 6 on roads no round drove
$T $R/p11 $V --data $D --init $R/p9b/latest --brake-weight 3 --lr 1e-4 --time-budget-s 5100
$T $R/p12 $V --data $D --init $R/p11/latest --dagger $R/p11/latest --dagger-episodes 60 --dagger-skip 60 \
    --brake-weight 3 --lr 5e-5 --time-budget-s 900

# both branches (the joint-vs-cached check runs on it), then the deploy form that is committed (strip
# refuses to overwrite a checkpoint)
.venv/bin/python -c "from planner_service.demo.export import export_checkpoint as e; e('$R/p12/latest', '$R/export12')"
.venv/bin/planner-service eval-demo $R/export12 --jobs 2 --out $R/eval-export12
.venv/bin/planner-service strip $R/export12 $R/demo --dtype bf16   # then: rm -r weights/demo && mv $R/demo weights/demo
