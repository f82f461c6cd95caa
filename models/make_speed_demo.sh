#!/bin/sh
# A small two-output PilotNet (steering and throttle), trained in minutes on the
# simulator expert's grip-aware throttle, and its lap ratio on tracks it never saw
# (issue 21). Not the shipped model: models/make_default.sh with --outputs is that.
#
#   sh models/make_speed_demo.sh          # from the repository root; WORK=build/speed-demo
set -eu
WORK=${WORK:-build/speed-demo}
NICE=${NICE:-nice -n 19}
SECONDS_PER_RUN=${SECONDS_PER_RUN:-60}
EPOCHS=${EPOCHS:-4}
SAMPLES=${SAMPLES:-5000}
mkdir -p "$WORK"
cat > "$WORK/fast.toml" <<TOML
[autopilot]
throttle = 1.0
[throttle]
max_forward = 1.0
[sim]
randomize = true
TOML
python models/make_tracks.py --out "$WORK/tracks" 101 102 103 104 >/dev/null
python models/make_tracks.py --out "$WORK/unseen" 9001 9002 9003 >/dev/null
i=0
for track in oval paper sbend "$WORK"/tracks/*.json; do
    i=$((i + 1))
    $NICE rolle collect --config "$WORK/fast.toml" --track "$track" --seconds "$SECONDS_PER_RUN" \
        --seed "$i" --throttle 1.0 --data-dir "$WORK/data" > /dev/null
done
$NICE rolle train "$WORK"/data/runs/* --out "$WORK/speed.onnx" --outputs steering,throttle \
    --epochs "$EPOCHS" --samples-per-epoch "$SAMPLES" --seed 0
for track in "$WORK"/unseen/*.json; do
    name=$(basename "$track" .json)
    $NICE rolle eval --config "$WORK/fast.toml" --track "$track" --model "$WORK/speed.onnx" --seed 9000 > "$WORK/$name.model.json"
    $NICE rolle eval --config "$WORK/fast.toml" --track "$track" --expert --seed 9000 > "$WORK/$name.expert.json"
done
python - "$WORK" <<'PY'
import json, sys, pathlib
work = pathlib.Path(sys.argv[1])
for m in sorted(work.glob("*.model.json")):
    model = json.loads(m.read_text().splitlines()[-1])
    expert = json.loads(m.with_name(m.name.replace(".model", ".expert")).read_text().splitlines()[-1])
    ratio = (model["best_lap_s"] / expert["best_lap_s"]) if model["best_lap_s"] and expert["best_lap_s"] else None
    print(f"{m.name.split('.')[0]}: autonomy {model['autonomy']}%, best lap {model['best_lap_s']} s vs expert {expert['best_lap_s']} s,"
          f" lap ratio {ratio if ratio is None else round(ratio, 3)}, mean speed {model['mean_speed_m_s']} vs {expert['mean_speed_m_s']} m/s")
PY
