"""Run format v2: the `predicted` column and the `takeover` mode; v1 runs (six columns) still read."""

from __future__ import annotations

import csv
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from rolle.config import Config
from rolle.pipeline import runstore
from rolle.pipeline.importers import detect_format, open_source
from rolle.pipeline.replay import ReplayCamera
from rolle.pipeline.runreader import CSV_HEADER, CSV_HEADER_V1, MODES, RunError, open_run
from rolle.pipeline.runwriter import RunWriter, run_meta

V3 = "frame,timestamp,image,steering,throttle,mode,predicted,predicted_throttle"
V2 = "frame,timestamp,image,steering,throttle,mode,predicted"
V1 = "frame,timestamp,image,steering,throttle,mode"


def _write(tmp_path: Path, rows) -> Path:
    """rows: (steering, mode, predicted) per frame."""
    w = RunWriter.create(tmp_path, run_meta(Config(), "test"), fsync=False, run_id="r")
    img = np.full((24, 32, 3), 90, np.uint8)
    for i, (steering, mode, predicted) in enumerate(rows):
        w.write(1000.0 + i / 20, img, steering, 0.2, mode, predicted=predicted)
    w.close()
    return w.path


def to_v1(run_dir: Path, columns: int = 6) -> Path:
    """Rewrite a run's log the way RollE wrote it before the `predicted` column existed
    (with `columns` 7: before `predicted_throttle`)."""
    log = run_dir / "driving_log.csv"
    with open(log, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == CSV_HEADER
    with open(log, "w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(r[:columns] for r in rows)
    return run_dir


def to_v2(run_dir: Path) -> Path:
    return to_v1(run_dir, columns=7)


def test_writer_writes_the_predicted_column_with_six_decimals_or_empty(tmp_path):
    # Since issue 21 the header ends in predicted_throttle (empty here: no throttle model).
    run_dir = _write(tmp_path, [(0.1, "manual", None), (0.2, "autonomous", 0.123456789)])
    lines = (run_dir / "driving_log.csv").read_text().splitlines()
    assert lines[0] == V3
    assert lines[1].endswith(",manual,,")
    assert lines[2].endswith(",autonomous,0.123457,")


def test_writer_appends_the_models_throttle_after_predicted(tmp_path):
    w = RunWriter.create(tmp_path, run_meta(Config(), "test"), fsync=False, run_id="r")
    img = np.full((24, 32, 3), 90, np.uint8)
    w.write(1000.0, img, 0.1, 0.25, "autonomous", predicted=0.1, predicted_throttle=0.7654321)
    w.write(1000.05, img, 0.1, 0.25, "autonomous", predicted=0.1, predicted_throttle=float("nan"))
    w.close()
    lines = (w.path / "driving_log.csv").read_text().splitlines()
    assert lines[1].endswith(",autonomous,0.100000,0.765432")
    assert lines[2].endswith(",autonomous,0.100000,")  # not finite: empty, the run stays readable
    with open_run(w.path) as run:
        assert [s.predicted_throttle for s in run.samples] == [0.765432, None]


def test_a_seven_column_run_from_before_reads_with_no_predicted_throttle(tmp_path):
    run_dir = to_v2(_write(tmp_path, [(0.1, "autonomous", 0.2), (0.4, "manual", None)]))
    assert (run_dir / "driving_log.csv").read_text().splitlines()[0] == V2
    with open_run(run_dir) as run:
        assert [s.predicted for s in run.samples] == [0.2, None]
        assert all(s.predicted_throttle is None for s in run.samples)
    assert detect_format(run_dir) == "rolle"
    info = runstore.details(tmp_path, run_dir.name)
    assert info["predicted_frames"] == 1


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("0,1.0,images/000000.jpg,0.1,0,autonomous,0.1,abc", "non-numeric field"),
        ("0,1.0,images/000000.jpg,0.1,0,autonomous,0.1,nan", "predicted_throttle is nan"),
        ("0,1.0,images/000000.jpg,0.1,0,autonomous,0.1", "has 7 fields, expected 8"),
    ],
)
def test_a_bad_predicted_throttle_field_names_the_line(tmp_path, row, message):
    (tmp_path / "driving_log.csv").write_text(f"{V3}\n{row}\n")
    with pytest.raises(RunError, match=f"line 2.*{message}|line 2 {message}"):
        open_run(tmp_path, check_images=False)


def test_takeover_rows_and_predictions_read_back_as_samples(tmp_path):
    rows = [(0.0, "autonomous", 0.05), (-0.6, "takeover", 0.04), (0.3, "manual", None)]
    with open_run(_write(tmp_path, rows)) as run:
        assert [s.mode for s in run.samples] == ["autonomous", "takeover", "manual"]
        assert [s.predicted for s in run.samples] == [0.05, 0.04, None]
        assert [s.steering for s in run.samples] == [0.0, -0.6, 0.3]
    assert set(MODES) == {"manual", "autonomous", "takeover"}


def test_a_prediction_that_is_not_finite_is_written_empty_so_the_run_stays_readable(tmp_path):
    with open_run(_write(tmp_path, [(0.0, "autonomous", float("nan"))])) as run:
        assert run.samples[0].predicted is None


def test_a_six_column_run_from_before_reads_with_no_predictions(tmp_path):
    run_dir = to_v1(_write(tmp_path, [(0.1, "manual", 0.2), (0.4, "manual", 0.3)]))
    assert (run_dir / "driving_log.csv").read_text().splitlines()[0] == V1
    with open_run(run_dir) as run:
        assert [s.steering for s in run.samples] == [0.1, 0.4]
        assert all(s.predicted is None for s in run.samples)
    assert V1.split(",") == CSV_HEADER_V1


def test_a_six_column_run_reads_from_a_zip_and_through_the_importers(tmp_path):
    run_dir = to_v1(_write(tmp_path, [(0.1, "manual", None)] * 3))
    zpath = tmp_path / "r.zip"
    with zipfile.ZipFile(zpath, "w") as zf:
        for f in run_dir.rglob("*"):
            zf.write(f, f"r/{f.relative_to(run_dir).as_posix()}")
    for path in (run_dir, zpath):
        assert detect_format(path) == "rolle"
        with open_source(path) as run:
            assert len(run.samples) == 3 and run.samples[0].predicted is None


def test_both_headers_are_rolle_runs_not_udacity_logs_though_v2_has_seven_columns(tmp_path):
    v2 = _write(tmp_path / "a", [(0.1, "manual", 0.1)])
    v1 = to_v1(shutil.copytree(v2, tmp_path / "b"))
    assert detect_format(v2) == detect_format(v1) == "rolle"
    with open_source(v2) as run:
        assert run.samples[0].predicted == 0.1


def test_replay_plays_a_six_column_run(tmp_path):
    run_dir = to_v1(_write(tmp_path, [(0.1, "manual", None), (0.5, "manual", None)]))
    cam = ReplayCamera(str(run_dir), loop=False, paced=False)
    cam.open()
    try:
        assert cam.read()[2]["replay"]["steering"] == 0.1
        assert cam.read()[2]["replay"]["steering"] == 0.5
    finally:
        cam.close()


def test_runs_details_of_a_six_column_run_count_every_frame_as_kept(tmp_path):
    run_dir = to_v1(_write(tmp_path, [(0.1, "manual", None)] * 4))
    info = runstore.details(tmp_path, run_dir.name)
    assert info["kept_frames"] == 4 and info["predicted_frames"] == 0
    assert info["modes"] == {"manual": 4, "autonomous": 0, "takeover": 0}


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("0,1.0,images/000000.jpg,0.1,0,takeover,abc", "non-numeric field"),
        ("0,1.0,images/000000.jpg,0.1,0,takeover,inf", "predicted is inf"),
        ("0,1.0,images/000000.jpg,0.1,0,takeover,0.1,9", "has 8 fields, expected 7"),
    ],
)
def test_a_bad_predicted_field_names_the_line(tmp_path, row, message):
    (tmp_path / "driving_log.csv").write_text(f"{V2}\n{row}\n")
    with pytest.raises(RunError, match=f"line 2.*{message}|line 2 {message}"):
        open_run(tmp_path, check_images=False)


def test_a_wrong_header_error_names_both_accepted_headers(tmp_path):
    (tmp_path / "driving_log.csv").write_text("frame,t,image\n")
    with pytest.raises(
        RunError, match="expected 'frame,.*,predicted_throttle'.*older runs.*,predicted' or .*mode'"
    ):
        open_run(tmp_path)


def test_quoted_fields_crlf_and_blank_lines_read_like_the_plain_log(tmp_path):
    from rolle.pipeline.runreader import parse_log

    plain = f"{V2}\n0,1.0,images/000000.jpg,0.1,0.2,manual,\n1,1.1,images/000001.jpg,-0.1,0.2,takeover,0.3\n"
    edited = (
        f'{V2}\r\n0,1.0,"images/000000.jpg",0.1,0.2,manual,\r\n\r\n'
        '1,1.1,images/000001.jpg,-0.1,0.2,"takeover",0.3\r\n'
    )
    assert parse_log(edited, "e") == parse_log(plain, "p")
    assert parse_log(plain.replace("\n", "\r\n"), "c") == parse_log(plain, "p")
    assert [s.predicted for s in parse_log(plain, "p")] == [None, 0.3]


def test_a_bad_row_deep_in_a_long_log_is_named_by_its_line(tmp_path):
    from rolle.pipeline.runreader import parse_log

    rows = [f"{i},{i / 10},images/{i:06d}.jpg,0.0,0.0,manual," for i in range(5000)]
    rows[4321] = "4321,432.1,images/004321.jpg,1.5,0.0,manual,"
    with pytest.raises(RunError, match="line 4323: steering and throttle must lie in"):
        parse_log(V2 + "\n" + "\n".join(rows) + "\n", "long")
    rows[4321] = "4321,432.1,images/004321.jpg,0.0,0.0"
    with pytest.raises(RunError, match="line 4323 has 5 fields, expected 7"):
        parse_log(V2 + "\n" + "\n".join(rows) + "\n", "long")


def test_the_steering_histogram_bins_values_as_numpy_does():
    import numpy as np

    from rolle.pipeline.runreader import steering_histogram

    rng = np.random.default_rng(0)
    for bins in (1, 7, 21):
        edges = np.linspace(-1.0, 1.0, bins + 1)
        # values on every edge, and a hair either side of it, and beyond the range
        values = [
            *rng.uniform(-1.1, 1.1, 400),
            *edges,
            *np.nextafter(edges, 2),
            *np.nextafter(edges, -2),
        ]
        counts, want_edges = np.histogram(np.asarray(values), bins=bins, range=(-1.0, 1.0))
        got = steering_histogram(values, bins)
        assert got["counts"] == counts.tolist()
        assert got["edges"] == [round(float(e), 4) for e in want_edges]
