#!/bin/sh
# Rebuild models/pilotnet.onnx from nothing but RollE's own simulator, then score it.
#
#   sh models/make_default.sh            # run from the repository root
#
# Steps: write random training tracks (seeded); let the simulator's expert drive every
# shipped track and every random one (`rolle collect`), each run in a randomised world
# and in conditions drawn from its seed (models/collect_runs.py: light, moving
# shadows, long exposures, camera pitch and height, extra latency, throttle), with
# steering noise injected; train PilotNet on all of it (`rolle train`); then score it
# with the robustness suite (`rolle eval --suite`) on the shipped tracks and on fresh
# tracks and world seeds no data came from, and find the highest throttle it holds.
# The scratch data (about 1.5 GB) goes to $WORK, by default build/default-model.
# Everything heavy runs under nice: the machine may be shared.
set -eu

WORK=${WORK:-build/default-model}
OUT=${OUT:-models/pilotnet.onnx}
NICE=${NICE:-nice -n 19}
TRAIN_SEEDS=$(seq 101 124)
UNSEEN_SEEDS="9001 9002 9003 9004 9005 9006 9007 9008 9009 9010"
NARROW_SEEDS="9101 9102 9103 9104 9105"

mkdir -p "$WORK"
python models/make_tracks.py --out "$WORK/tracks" $TRAIN_SEEDS

# Data: 6 runs on the shipped tracks (seeds 1-6), one on each random track (its own
# seed); every seed below 1000, so no evaluation world (9000 and up) is ever seen.
RUNS="oval:1 oval:2 paper:3 paper:4 sbend:5 sbend:6"
$NICE python models/collect_runs.py --work "$WORK" --seconds 90 $RUNS
RANDOM_RUNS=""
for seed in $TRAIN_SEEDS; do RANDOM_RUNS="$RANDOM_RUNS $WORK/tracks/random-$seed.json:$seed"; done
$NICE python models/collect_runs.py --work "$WORK" --seconds 75 $RANDOM_RUNS

DATA=""
for run in oval-1 oval-2 paper-3 paper-4 sbend-5 sbend-6; do DATA="$DATA $WORK/data/$run/runs"; done
for seed in $TRAIN_SEEDS; do DATA="$DATA $WORK/data/random-$seed-$seed/runs"; done

# The paper's recipe (80/20 split in blocks of time, Adam, lr 1e-4, augmented batches, with
# rolle train's default augmentation, the camera tilt included), longer for the wider data:
# 20 epochs of 25,000 samples.
$NICE rolle train $DATA --out "$OUT" --epochs 20 --samples-per-epoch 25000 --lr 1e-4 --batch 64 --val-split 0.2 --seed 0

# Evaluation, 1: the robustness suite on the shipped tracks (the table in docs/simulator.md).
REPORT=${OUT%.onnx}
$NICE rolle eval --suite --model "$OUT" --seconds 60 --json "$REPORT.suite.json" > "$REPORT.suite.txt"

# 2: the suite on tracks no data came from (random width, and 0.8 m wide), world seed 9000.
python models/make_tracks.py --out "$WORK/unseen" $UNSEEN_SEEDS
python models/make_tracks.py --out "$WORK/unseen" --width 0.8 $NARROW_SEEDS
$NICE rolle eval --suite --model "$OUT" --tracks "$WORK/unseen" --seconds 60 --json "$REPORT.suite-unseen.json" > "$REPORT.suite-unseen.txt"
python models/suite_table.py "$REPORT.suite-unseen.json"  # per condition, as in models/README.md

# 3: the highest throttle it holds on every shipped track, with the expert's laps beside it.
for throttle in 0.4 0.5 0.6 0.7 0.8 0.9 1.0; do
    $NICE python models/eval_tracks.py "$OUT" oval paper sbend --seconds 60 --throttle "$throttle" --json "$WORK/throttle-$throttle.json" || true
    $NICE python models/eval_tracks.py expert oval paper sbend --seconds 60 --throttle "$throttle" --json "$WORK/expert-throttle-$throttle.json" || true
done
python models/throttle_table.py "$WORK" > "$REPORT.throttle.md"
