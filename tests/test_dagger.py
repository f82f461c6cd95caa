"""`rolle dagger`: the model drives, the expert labels and takes over, the model learns.

One small DAgger run (an untrained PilotNet, 2 rounds of 6 s on the oval, one short
epoch each) is shared by the tests that read its output; it takes well under a minute
on a quiet machine.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from rolle.cli import main  # noqa: E402
from rolle.config import Config  # noqa: E402
from rolle.hardware import started_actuators  # noqa: E402
from rolle.pipeline.runreader import CSV_HEADER, open_run  # noqa: E402
from rolle.sim.evaluate import autonomy, evaluate  # noqa: E402
from rolle.sim.simulator import Simulator  # noqa: E402
from rolle.train.dagger import Supervisor, TakeoverRule, _concat  # noqa: E402
from rolle.train.data import Dataset  # noqa: E402
from rolle.train.export import export_onnx  # noqa: E402
from rolle.train.model import PilotNet  # noqa: E402

HELD_OUT = "paper"  # never driven by the run below (it trains on the oval)
HELD_OUT_S = 20.0
ROUND_S = 6.0


def untrained_model(path) -> str:
    """A clearly weak start: PilotNet with its first random weights, answering about the
    same steering whatever it sees."""
    torch.manual_seed(0)
    meta = {"rolle.preprocess.crop_top": "0.2", "rolle.preprocess.crop_bottom": "0.0"}
    export_onnx(PilotNet().eval(), path, meta)
    return str(path)


@pytest.fixture(scope="module")
def start_model(tmp_path_factory):
    return untrained_model(tmp_path_factory.mktemp("start") / "start.onnx")


@pytest.fixture(scope="module")
def run(tmp_path_factory, start_model):
    tmp = tmp_path_factory.mktemp("dagger")
    start = start_model
    out = tmp / "out.onnx"
    argv = ["dagger", "--track", "oval", "--model", start, "--rounds", "2", "--out", str(out)]
    argv += ["--seconds", f"{ROUND_S:g}", "--seed", "0", "--work", str(tmp / "work")]
    argv += ["--epochs", "1", "--samples-per-epoch", "1000", "--lr", "1e-3"]
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(argv)
    assert code == 0
    lines = [json.loads(line) for line in stdout.getvalue().splitlines()]
    return {"start": start, "out": out, "lines": lines, "work": tmp / "work"}


def test_two_rounds_raise_a_weak_models_autonomy_on_a_track_it_never_drove(run):
    cfg = Config()
    before = evaluate(cfg, HELD_OUT, HELD_OUT_S, 0, run["start"])
    after = evaluate(cfg, HELD_OUT, HELD_OUT_S, 0, str(run["out"]))
    assert before.interventions >= 6  # the start cannot drive
    assert after.interventions <= before.interventions // 2
    assert after.autonomy > before.autonomy


def test_each_round_prints_one_json_line_with_the_drive_and_the_training(run):
    lines = run["lines"]
    assert [line["round"] for line in lines] == [1, 2]
    frames = round(ROUND_S * 32)
    for line in lines:
        assert line["frames"] == frames
        assert line["autonomy"] == pytest.approx(autonomy(line["interventions"], ROUND_S), abs=0.01)
        assert 0 <= line["mean_abs_cte_m"] < 0.5
        assert 0 <= line["takeover_frames"] <= frames
        assert math.isfinite(line["best_val_mse"])
        assert line["drive_s"] > 0 and line["train_s"] > 0
    assert lines[0]["interventions"] >= 1  # the untrained model needed the expert
    assert [line["aggregate_frames"] for line in lines] == [frames, 2 * frames]
    assert lines[0]["driver"] == "start.onnx" and lines[1]["driver"] == "round-1.onnx"
    summary = json.loads(run["out"].with_name("out.dagger.json").read_text())
    assert [r["round"] for r in summary["rounds"]] == [1, 2]


def test_the_final_model_is_the_last_rounds_with_its_training_crop(run):
    from rolle.pipeline.model import SteeringModel

    last = run["work"] / "round-2.onnx"
    assert run["out"].read_bytes() == last.read_bytes()
    model = SteeringModel(run["out"])
    assert model.metadata["rolle.preprocess.crop_top"] == "0.2"
    assert model.metadata["rolle.dagger.round"] == "2"


def test_each_round_is_a_takeover_run_in_the_run_format(run):
    for line in run["lines"]:
        (path,) = line["runs"]
        header = (Path(path) / "driving_log.csv").read_text().splitlines()[0]
        assert header == ",".join(CSV_HEADER)  # with `predicted`
        with open_run(path) as r:
            modes = [s.mode for s in r.samples]
            assert set(modes) <= {"autonomous", "takeover"}
            assert modes.count("takeover") == line["takeover_frames"]
            assert all(s.predicted is not None and -1 <= s.predicted <= 1 for s in r.samples)
            assert {s.throttle for s in r.samples} == {0.3}
            assert r.meta["source"] == "dagger" and r.meta["sim"]["labels"] == "expert"
            assert r.meta["sim"]["interventions"] == line["interventions"]
    with open_run(run["lines"][0]["runs"][0]) as first:
        takeover = [s for s in first.samples if s.mode == "takeover"]
        assert takeover  # the untrained model was corrected
        # The expert's label, not the model's guess: they differ where it took over.
        assert np.mean([abs(s.steering - s.predicted) for s in takeover]) > 0.05


def test_only_takeovers_learns_from_the_expert_frames_alone_and_still_records_the_rest(tmp_path):
    from rolle.train.dagger import TrainSettings, run_dagger

    start = untrained_model(tmp_path / "start.onnx")
    settings = TrainSettings(epochs=1, samples_per_epoch=200, only_takeovers=True)
    (line,) = run_dagger(
        Config(), ["oval"], start, 1, tmp_path / "out.onnx", seconds=ROUND_S, settings=settings
    )
    assert line["takeover_frames"] > 0  # the untrained model was corrected
    assert line["aggregate_frames"] == line["takeover_frames"] < line["frames"]
    with open_run(line["runs"][0]) as r:
        assert len(r.samples) == line["frames"]
        assert {s.mode for s in r.samples} == {"autonomous", "takeover"}


def _sim(track="oval"):
    cfg = Config()
    bus, _, _ = started_actuators(cfg)
    return Simulator(cfg, bus, track, realtime=False, reset_off_path=True)


def test_the_expert_takes_over_when_the_car_heads_off_the_path_and_hands_back_on_the_line():
    sim = _sim()
    rule = TakeoverRule()
    watch = Supervisor(sim, rule)
    x, y, yaw = sim.track.pose(0)
    half = sim.track.width / 2
    sim.car.place(x, y, yaw, speed=0.9)
    assert not watch.expert_drives()  # on the line, heading along it
    # Halfway to the edge, heading 30 degrees out at 0.9 m/s: off the path within 0.5 s.
    nx, ny = sim.track.normal[0]
    sim.car.place(x + nx * half * 0.5, y + ny * half * 0.5, yaw + math.radians(30), speed=0.9)
    sim.step(0.001)
    assert watch.expert_drives() and watch.takeovers == 1
    sim.car.place(x, y, yaw, speed=0.9)
    sim.step(0.001)
    assert watch.expert_drives()  # back on the line, but not yet min_s later
    sim.step(rule.min_s)
    sim.car.place(*sim.track.pose(sim.track.nearest(*sim.car.centre)), speed=0.9)
    sim.step(0.001)
    assert not watch.expert_drives() and watch.takeovers == 1


def test_a_car_that_leaves_the_path_with_no_takeover_counts_as_an_intervention():
    sim = _sim()
    watch = Supervisor(sim, TakeoverRule())
    x, y, yaw = sim.track.pose(0)
    nx, ny = sim.track.normal[0]
    sim.car.place(x + nx * sim.track.width, y + ny * sim.track.width, yaw)
    sim.step(0.01)  # off the path: put back
    assert sim.interventions == 1
    assert not watch.expert_drives()
    assert watch.takeovers == 1 and watch.put_backs == 1


def test_every_rounds_takeover_frames_keep_their_loss_weight_in_the_aggregate():
    def frames(n, weight):
        return Dataset(
            images=np.zeros((n, 3, 66, 200), np.uint8),
            steering=np.zeros(n, np.float32),
            run=np.zeros(n, np.int32),
            timestamps=np.arange(n) / 32.0,
            sources=[{"path": "run"}],
            weights=np.full(n, weight, np.float32),
        )

    both = _concat(_concat(None, frames(3, 1.0)), frames(2, 4.0))
    assert both.weights.tolist() == [1.0, 1.0, 1.0, 4.0, 4.0]
    assert both.run.tolist() == [0, 0, 0, 1, 1]


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--track", "no-such-track.json", "no-such-track.json: no such track file"),
        ("--rounds", "0", "--rounds must be at least 1, got 0"),
        ("--model", "{tmp}/bad.onnx", "bad.onnx is not a valid ONNX file"),
        ("--model", "{tmp}/missing.onnx", "missing.onnx does not exist"),
        ("--out", "{tmp}/model.txt", "must end in .onnx"),
        ("--data", "{tmp}/no-run", "no-run: no such"),
    ],
)
def test_bad_input_is_one_line_and_exit_2_with_nothing_written(
    tmp_path, capsys, start_model, option, value, message
):
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    args = {"--track": "oval", "--model": start_model, "--rounds": "1"}
    args |= {"--out": str(tmp_path / "out.onnx"), "--work": str(tmp_path / "work")}
    args[option] = value.format(tmp=tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(["dagger", *[word for pair in args.items() for word in pair]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rolle dagger: error: "), err
    assert message in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_two_output_start_model_trains_two_output_rounds_on_the_experts_throttle(tmp_path):
    from rolle.pipeline.model import validate_model
    from rolle.train.dagger import TrainSettings, run_dagger

    torch.manual_seed(0)
    start = tmp_path / "both.onnx"
    fast = PilotNet(outputs=2).eval()
    with torch.no_grad():  # an untrained model that asks for full throttle: the car moves
        fast.head[7].bias[1] = 2.0
    export_onnx(fast, start, {"rolle.preprocess.crop_top": "0.2"})
    cfg = Config().replace(autopilot={"throttle": 1.0}, throttle={"max_forward": 1.0})
    settings = TrainSettings(epochs=1, samples_per_epoch=200, outputs=2)
    out = tmp_path / "out.onnx"
    (line,) = run_dagger(cfg, ["sbend"], str(start), 1, out, seconds=ROUND_S, settings=settings)
    assert validate_model(out).outputs == ("steering", "throttle")
    with open_run(line["runs"][0]) as r:
        throttle = np.array([s.throttle for s in r.samples])
    # the grip-aware expert's throttle labels every row, and it varies with the road
    assert throttle.min() >= 0.0 and throttle.max() <= 1.0 and throttle.std() > 0.02
