#!/bin/sh
# Rebuild models/pilotnet.onnx from nothing but RollE's own simulator, then score it.
#
#   sh models/make_default.sh            # run from the repository root
#
# Steps: write random training tracks (seeded); let the simulator's expert drive every
# shipped track and every random one (`rolle collect`), each run in a randomised world
# and in conditions drawn from its seed (models/collect_runs.py: light, moving
# shadows, long exposures, camera pitch and height, extra latency), at its grip-aware
# speed with full throttle allowed, with steering noise injected; train PilotNet to
# predict steering and throttle on all of it (`rolle train --outputs steering,throttle`);
# then score it with the robustness suite (`rolle eval --suite`) on the shipped tracks
# and on fresh tracks and world seeds no data came from, its lap ratio against the
# expert on all of them (uncapped and at the default cap), and a cap sweep.
# The scratch data (about 2 GB) goes to $WORK, by default build/default-model.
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
# seed); every seed below 1000, so no evaluation world (9000 and up) is ever seen. The
# expert may reach full throttle (its speed profile slows it for every bend), so the
# recorded throttle is what the model learns; its weave is 0.1, as 0.2 at that speed
# leaves the path every few seconds.
COLLECT="--top-throttle 1.0 --noise 0.1"
RUNS="oval:1 oval:2 paper:3 paper:4 sbend:5 sbend:6"
$NICE python models/collect_runs.py --work "$WORK" --seconds 90 $COLLECT $RUNS
RANDOM_RUNS=""
for seed in $TRAIN_SEEDS; do RANDOM_RUNS="$RANDOM_RUNS $WORK/tracks/random-$seed.json:$seed"; done
$NICE python models/collect_runs.py --work "$WORK" --seconds 75 $COLLECT $RANDOM_RUNS

DATA=""
for run in oval-1 oval-2 paper-3 paper-4 sbend-5 sbend-6; do DATA="$DATA $WORK/data/$run/runs"; done
for seed in $TRAIN_SEEDS; do DATA="$DATA $WORK/data/random-$seed-$seed/runs"; done

# The paper's recipe (80/20 split in blocks of time, Adam, lr 1e-4, augmented batches, with
# rolle train's default augmentation, the camera tilt included), longer for the wider data:
# 20 epochs of 25,000 samples; two outputs, the throttle at rolle train's default weight.
$NICE rolle train $DATA --out "$OUT" --outputs steering,throttle --epochs 20 --samples-per-epoch 25000 --lr 1e-4 --batch 64 --val-split 0.2 --seed 0

# Evaluation, 1: the robustness suite on the shipped tracks (the table in docs/simulator.md).
REPORT=${OUT%.onnx}
$NICE rolle eval --suite --model "$OUT" --seconds 60 --json "$REPORT.suite.json" > "$REPORT.suite.txt"

# 2: the suite on tracks no data came from (random width, and 0.8 m wide), world seed 9000.
python models/make_tracks.py --out "$WORK/unseen" $UNSEEN_SEEDS
python models/make_tracks.py --out "$WORK/unseen" --width 0.8 $NARROW_SEEDS
$NICE rolle eval --suite --model "$OUT" --tracks "$WORK/unseen" --seconds 60 --json "$REPORT.suite-unseen.json" > "$REPORT.suite-unseen.txt"
python models/suite_table.py "$REPORT.suite-unseen.json"  # per condition, as in models/README.md

# 3: the lap ratio (its best lap over the expert's, same settings), on every shipped and
# unseen track in randomised worlds: uncapped (cap 1.0, max_forward 1.0), and at the
# default cap (the built-in [autopilot] throttle 0.3 and max_forward 0.5).
LAP_TRACKS="oval paper sbend $(ls "$WORK"/unseen/*.json)"
$NICE python models/lap_ratios.py "$OUT" $LAP_TRACKS --cap 1.0 --max-forward 1.0 --randomize --json "$REPORT.laps.json" > "$REPORT.laps.md" || true
$NICE python models/lap_ratios.py "$OUT" $LAP_TRACKS --cap 0.3 --max-forward 0.5 --randomize --json "$REPORT.laps-default.json" > "$REPORT.laps-default.md" || true

# 4: the cap sweep on the shipped tracks ([autopilot] throttle as the model's cap, max_forward 1.0).
: > "$REPORT.caps.md"
for cap in 0.3 0.4 0.5 0.6 0.7 0.8 0.9 1.0; do
    $NICE python models/lap_ratios.py "$OUT" oval paper sbend --cap "$cap" --max-forward 1.0 --randomize >> "$REPORT.caps.md" || true
    echo >> "$REPORT.caps.md"
done
