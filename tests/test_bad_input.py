"""Bad input on every subcommand: one line on stderr naming the place, exit code 2, and no
output folder left looking complete; interrupted runs keep the previous outputs."""

from __future__ import annotations

import errno
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from cmlkernel import cli
from cmlkernel.cli import main
from cmlkernel.outputs import MANIFEST, safe_name, staged_outputs
from tests.test_cli import SMALL

FIXTURES = Path(__file__).parent / "fixtures" / "logs"
CARMEN = FIXTURES / "carmen" / "small.log"
URG = FIXTURES / "urg" / "small.dat"


LAB = Path(__file__).parents[1] / "benchmarks" / "scenarios" / "lab_quasi_static_fast.yaml"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    """A small scenario, its run record, a scenario folder and a file of random bytes."""
    d = tmp_path_factory.mktemp("inputs")
    sc = d / "small.yaml"
    sc.write_text(yaml.safe_dump(SMALL))
    suite = d / "suite"
    suite.mkdir()
    shutil.copy(sc, suite / "small.yaml")
    run = d / "run"
    assert main(["simulate", str(sc), "--out", str(run), "--no-plot"]) == 0
    garbage = d / "garbage.bin"
    garbage.write_bytes(bytes(range(256)) * 3 + b"\x00\xff\xfe" * 50)
    from cmlkernel.config import to_mapping
    from tests.test_explore import room

    explore = d / "room.yaml"
    explore.write_text(yaml.safe_dump(to_mapping(room(1, loops=0.3))))
    return {"scenario": sc, "suite": suite, "record": run / "record.jsonl",
            "garbage": garbage, "lab": LAB, "explore": explore}


def command(name: str, inputs: dict[str, Path], out: Path, source: str = "ok") -> list[str]:
    """The command line of subcommand ``name`` writing into ``out``; ``source="garbage"``
    gives it a file of random bytes as its input."""
    g = str(inputs["garbage"])
    bad = source == "garbage"
    if name == "demo":
        return ["demo", "--out", str(out), "--no-plot"]
    if name == "simulate":
        return ["simulate", g if bad else str(inputs["scenario"]), "--out", str(out),
                "--no-plot"]
    if name == "cross-check":
        return ["cross-check", g if bad else str(inputs["record"]), "--out", str(out),
                "--no-plot", "--no-isam2"]
    if name == "nees":
        return ["nees", g if bad else str(inputs["scenario"]), "--runs", "2", "--variants",
                "standard", "--out", str(out), "--no-progress", "--max-steps", "30"]
    if name == "bench":
        suite = out.parent / "garbage_suite"
        if bad:
            suite.mkdir(exist_ok=True)
            shutil.copy(g, suite / "garbage.yaml")
        return ["bench", "--scenarios", str(suite if bad else inputs["suite"]), "--runs", "1",
                "--max-steps", "20", "--out", str(out), "--no-progress"]
    if name == "run":
        return ["run", "--dataset", "carmen", g if bad else str(CARMEN), "--out", str(out),
                "--no-plot", "--no-progress"]
    if name == "scanmatch":
        return ["scanmatch", g if bad else str(URG), "--out", str(out), "--no-plot"]
    if name == "regions":
        return ["regions", g if bad else str(inputs["lab"]), "--out", str(out), "--no-plot"]
    if name == "explore":
        return ["explore", g if bad else str(inputs["explore"]), "--out", str(out), "--no-plot"]
    raise AssertionError(name)


def one_error_line(capsys, name: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    err = [line for line in err if not line.startswith(("log time", "\r"))]
    assert len(err) == 1, err
    assert err[0].startswith(f"cml {name}: error: "), err
    assert "Traceback" not in err[0]
    return err[0]


def test_every_subcommand_is_driven():
    assert set(cli.COMMANDS) == {"demo", "simulate", "cross-check", "nees", "bench", "run",
                                 "scanmatch", "regions", "explore"}


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_out_that_is_a_file_or_under_a_file(name, inputs, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder\n")
    for out in (blocker, blocker / "sub" / "dir"):
        assert main(command(name, inputs, out)) == 2
        line = one_error_line(capsys, name)
        assert str(blocker) in line and "not a folder" in line
    assert blocker.read_text() == "not a folder\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_out_not_writable(name, inputs, tmp_path, capsys, monkeypatch):
    """A folder the process may not write to (simulated: tests may run as root)."""
    parent = tmp_path / "locked"
    parent.mkdir()
    real_mkdir = Path.mkdir

    def mkdir(self, *a, **kw):
        if Path(self).parent == parent or Path(self) == parent / "out":
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real_mkdir(self, *a, **kw)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    assert main(command(name, inputs, parent / "out")) == 2
    line = one_error_line(capsys, name)
    assert str(parent) in line and "Permission denied" in line
    assert list(parent.iterdir()) == []


@pytest.mark.parametrize("name", sorted(set(cli.COMMANDS) - {"demo"}))
def test_binary_garbage_as_input(name, inputs, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(command(name, inputs, out, source="garbage")) == 2
    line = one_error_line(capsys, name)
    assert "garbage" in line, line
    assert not (out / "summary.json").exists()


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
@pytest.mark.parametrize("error,expect", [
    (MemoryError(), "out of memory"),
    (UnicodeDecodeError("utf-8", b"\xff", 0, 1, "invalid start byte"), "not UTF-8 text"),
    (OSError(errno.ENOSPC, "No space left on device", "/some/out/summary.json"),
     "/some/out/summary.json: No space left on device"),
    (IsADirectoryError(errno.EISDIR, "Is a directory", "/x/y"), "/x/y: Is a directory"),
])
def test_error_classes_become_one_line(name, error, expect, inputs, tmp_path, capsys,
                                       monkeypatch):
    """Each class of error, raised from inside any subcommand, is one line and exit 2."""
    mod = cli._load(name)
    attr = f"run_{name.replace('-', '_')}" if hasattr(mod, f"run_{name.replace('-', '_')}") \
        else "run"

    def boom(args):
        raise error

    monkeypatch.setattr(mod, attr, boom)
    assert main(command(name, inputs, tmp_path / "out")) == 2
    assert expect in one_error_line(capsys, name)


@pytest.mark.parametrize("name", ["simulate", "run"])
def test_broken_pipe_exits_quietly(name, inputs, tmp_path):
    """``cml run ... | head -3``: the reader of stdout is gone; no traceback, exit 0, and
    the outputs are complete."""
    out = tmp_path / "out"
    args = command(name, inputs, out)
    proc = subprocess.Popen([sys.executable, "-m", "cmlkernel.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader exits before the command prints
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == 0, err
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert (out / "summary.json").is_file()


def test_broken_pipe_in_process(inputs, tmp_path, monkeypatch):
    class Closed:
        def write(self, text):
            raise BrokenPipeError(errno.EPIPE, "Broken pipe")

        def flush(self):
            raise BrokenPipeError(errno.EPIPE, "Broken pipe")

        def fileno(self):
            raise OSError("no descriptor")

    monkeypatch.setattr(sys, "stdout", Closed())
    out = tmp_path / "out"
    assert main(command("simulate", inputs, out)) == 0
    assert (out / "summary.json").is_file()


# ----------------------------------------------------------------------------- outputs


@pytest.mark.parametrize("text,expect", [
    ("../../x", "x"), ("..", "run"), ("/etc/passwd", "etc_passwd"), ("a b/c", "a_b_c"),
    ("Café..\u00e9/../..", "Cafe.e"), ("\u202e..\u0000", "run"), ("ok-name_1.2", "ok-name_1.2"),
    ("x" * 500, "x" * 80),
])
def test_safe_name(text, expect):
    name = safe_name(text)
    assert name == expect
    assert "/" not in name and not name.startswith(".") and name not in ("", ".", "..")


def test_scenario_name_cannot_escape_out(inputs, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sc = tmp_path / "s.yaml"
    sc.write_text(yaml.safe_dump({**SMALL, "name": "../../Ü..x/../.."}))
    assert main(["simulate", str(sc), "--no-plot"]) == 0
    written = [p for p in tmp_path.rglob("summary.json")]
    assert len(written) == 1
    assert written[0].parent.parent == tmp_path / "out"


def test_staged_outputs_replace_the_previous_run_only_when_complete(tmp_path):
    out = tmp_path / "out"
    with staged_outputs(out, "simulate") as f:
        (f.path / "a.txt").write_text("1")
        (f.path / "summary.json").write_text("{}")
    (out / "foreign.txt").write_text("user file")
    with pytest.raises(KeyboardInterrupt), staged_outputs(out, "simulate") as f:
        (f.path / "a.txt").write_text("2")
        (f.path / "b.txt").write_text("2")
        raise KeyboardInterrupt
    assert (out / "a.txt").read_text() == "1" and not (out / "b.txt").exists()
    assert (out / "summary.json").exists()
    with staged_outputs(out, "simulate") as f:  # a run that no longer writes a.txt
        (f.path / "b.txt").write_text("3")
        (f.path / "summary.json").write_text("{}")
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [MANIFEST, "b.txt", "foreign.txt", "summary.json"])
    assert [p for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_killed_run_keeps_previous_outputs(inputs, tmp_path):
    """A run killed half-way leaves the previous complete run untouched, and its staging
    folder is removed by the next run."""
    out = tmp_path / "out"
    assert main(["simulate", str(inputs["scenario"]), "--out", str(out), "--no-plot"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    big = {**SMALL, "trajectory": {**SMALL["trajectory"], "loops": 200}}
    sc = tmp_path / "long.yaml"
    sc.write_text(yaml.safe_dump(big))
    proc = subprocess.Popen([sys.executable, "-m", "cmlkernel.cli", "simulate", str(sc),
                             "--out", str(out), "--no-plot"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    import time

    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".out.staging-*/scenario.yaml")):
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert after == before
    assert json.loads(after["summary.json"])["steps"] > 0
    assert main(["simulate", str(inputs["scenario"]), "--out", str(out), "--no-plot"]) == 0
    assert list(tmp_path.glob(".out.staging-*")) == []


def test_failed_run_leaves_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", "--dataset", "carmen", str(tmp_path / "missing.log"), "--out",
                 str(out), "--no-plot", "--no-progress"]) == 2
    one_error_line(capsys, "run")
    assert not out.exists() or list(out.iterdir()) == []
    assert [p for p in tmp_path.iterdir() if p.name.startswith(".")] == []


# ----------------------------------------------------------------------------- validation


def _patched(path: str, value) -> dict:
    import copy

    data = copy.deepcopy(SMALL)
    d = data
    keys = path.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if k.isdigit() else d[k]
    d[keys[-1]] = value
    return data


INF = float("inf")


@pytest.mark.parametrize("path,value,key,message", [
    ("trajectory.speed", INF, "trajectory.speed", "must be finite"),
    ("trajectory.speed", 1.0e9, "trajectory", "a run of 0 steps"),
    ("trajectory.circle", {"radius": 1e-9}, "trajectory", "a run of 0 steps"),
    ("trajectory.dt", 1.0e-9, "trajectory", "above the limit of 1,000,000"),
    ("trajectory.loops", 1.0e12, "trajectory", "above the limit of 1,000,000"),
    ("world.landmarks", {"random": {"count": 10_000_000, "region": [0, 0, 9, 9]}},
     "world.landmarks", "10,000,000 landmarks, above the limit of 5,000"),
    ("world.landmarks", {"random": {"count": 100_000, "region": [0, 0, 9, 9]}},
     "world.landmarks", "above the limit"),
    ("world.landmarks", {"random": {"density": 100.0, "region": [0, 0, 1000, 1000]}},
     "world.landmarks", "100,000,000 landmarks, above the limit"),
    ("world.landmarks", {"clusters": {"count": 100_000, "size": [2, 3]}},
     "world.landmarks", "300,000 landmarks, above the limit"),
    ("sensors.0.clutter", 1.0e7, "sensors[0]", "detections per scan"),
    ("seed", -1, "seed", "must be >= 0"),
    ("world.landmarks", [[INF, 5.0]], "world.landmarks[0][0]", "must be finite"),
    ("world.landmarks", [[float("nan"), 5.0]], "world.landmarks[0][0]", "NaN"),
    ("sensors.0.sigma_range", INF, "sensors[0].sigma_range", "must be finite"),
    ("robot", {"sigma_v": -INF}, "robot.sigma_v", "must be finite"),
    ("world.landmarks", {"grid": 3}, "world.landmarks.grid",
     "a list or a mapping {random, clusters}"),
    ("world.landmarks", 5, "world.landmarks", "expected a list or a mapping {random, clusters}"),
    ("world.changes", [{"step": 3, "action": "remove", "id": "nope"}], "world.changes[0].id",
     "no polygon 'nope' at step 3"),
    ("world.changes", [{"step": 3, "action": "move", "id": "P", "by": [1, 0]}],
     "world.changes[0].id", "no polygon 'P'"),
])
def test_impossible_scenarios_refused_before_running(path, value, key, message, tmp_path,
                                                     capsys):
    data = _patched(path, value)
    if path == "trajectory.circle":
        data["trajectory"].pop("waypoints")
        data["trajectory"]["speed"] = 1.0
    sc = tmp_path / "bad.yaml"
    sc.write_text(yaml.safe_dump(data))
    out = tmp_path / "out"
    assert main(["simulate", str(sc), "--out", str(out), "--no-plot"]) == 2
    line = one_error_line(capsys, "simulate")
    assert f"{sc}: {key}" in line and message in line, line
    assert not out.exists()


def test_limits_give_way_to_force(tmp_path, capsys):
    data = _patched("sensors.0.clutter", 2500.0)
    data["trajectory"]["max_steps"] = 3
    sc = tmp_path / "clutter.yaml"
    sc.write_text(yaml.safe_dump(data))
    assert main(["simulate", str(sc), "--out", str(tmp_path / "a"), "--no-plot"]) == 2
    assert "--force" in one_error_line(capsys, "simulate")
    assert main(["simulate", str(sc), "--out", str(tmp_path / "b"), "--no-plot",
                 "--force"]) == 0
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["steps"] >= 1


def test_yaml_numbers_and_duplicated_keys(tmp_path, capsys):
    text = yaml.safe_dump(SMALL).replace("speed: 2.0", "speed: 2.0e0")
    sc = tmp_path / "exp.yaml"
    sc.write_text(text.replace("dt: 0.1", "dt: 1.0e-1"))
    from sensors.sim.scenario import load_scenario

    s = load_scenario(sc)
    assert s.trajectory.speed == 2.0 and s.trajectory.dt == 0.1
    sc.write_text(text + "seed: 4\n")
    assert main(["simulate", str(sc), "--no-plot", "--out", str(tmp_path / "o")]) == 2
    line = one_error_line(capsys, "simulate")
    assert "duplicated key 'seed'" in line and str(sc) in line


@pytest.mark.parametrize("argv,flag", [
    (["simulate", "{sc}", "--seed", "-1"], "--seed"),
    (["nees", "{sc}", "--seed", "-3", "--runs", "2"], "--seed"),
    (["nees", "{sc}", "--runs", "1000000000"], "--runs"),
    (["run", "--dataset", "carmen", str(CARMEN), "--max-time", "nan"], "--max-time"),
    (["run", "--dataset", "carmen", str(CARMEN), "--max-time", "-1"], "--max-time"),
    (["run", "--dataset", "carmen", str(CARMEN), "--smoothing-check", "--robust", "huber",
      "--robust-threshold", "inf"], "--robust-threshold"),
    (["simulate", "{sc}", "--smoothing-check", "--robust", "huber", "--robust-threshold",
      "-1"], "--robust-threshold"),
    (["cross-check", "{rec}", "--robust", "huber", "--robust-threshold", "nan"],
     "--robust-threshold"),
    (["bench", "--scenarios", "{suite}", "--runs", "100000"], "--runs"),
])
def test_impossible_options_refused_up_front(argv, flag, inputs, tmp_path, capsys,
                                             monkeypatch):
    import sensors.sim.run as sim_run

    def no_run(*a, **kw):
        raise AssertionError("ran")

    monkeypatch.setattr(sim_run, "simulate", no_run)
    subs = {"{sc}": str(inputs["scenario"]), "{rec}": str(inputs["record"]),
            "{suite}": str(inputs["suite"])}
    out = tmp_path / "out"
    argv = [subs.get(a, a) for a in argv] + ["--out", str(out)]
    assert main(argv) == 2
    line = one_error_line(capsys, argv[0])
    assert flag in line, line
    assert not out.exists()


def test_wrong_format_and_empty_logs_name_file_and_format(tmp_path, capsys):
    empty = tmp_path / "empty.log"
    empty.write_text("")
    assert main(["run", "--dataset", "carmen", str(empty), "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 2
    line = one_error_line(capsys, "run")
    assert str(empty) in line and "CARMEN log" in line
    assert main(["run", "--dataset", "carmen", str(URG), "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 2
    line = one_error_line(capsys, "run")
    assert str(URG) in line and "not a CARMEN message type" in line


# ----------------------------------------------------------------------------- readers


def test_truncated_gzip_names_the_last_line(tmp_path, capsys, caplog):
    import gzip

    text = CARMEN.read_text() * 40
    data = gzip.compress(text.encode())
    cut = tmp_path / "cut.log.gz"
    cut.write_bytes(data[: len(data) // 2])
    assert main(["run", "--dataset", "carmen", str(cut), "--out", str(tmp_path / "o"),
                 "--no-progress", "--no-plot"]) == 2
    line = one_error_line(capsys, "run")
    assert f"{cut}:" in line and "truncated" in line
    last = int(line.split(f"{cut}:")[1].split(":")[0])
    assert 0 < last < text.count("\n")
    out = tmp_path / "skip"
    assert main(["run", "--dataset", "carmen", str(cut), "--out", str(out), "--no-progress",
                 "--no-plot", "--skip-bad-lines"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reader"]["counts"]["truncated"] == 1
    assert any("the log ends there" in r.getMessage() for r in caplog.records)


def test_line_of_random_bytes_is_a_bad_line(tmp_path, capsys):
    lines = CARMEN.read_bytes().splitlines(keepends=True)
    junk = bytes([0xC3, 0x28, 0x9F, 0x80, 0x41, 0x01, 0xFE]) + b" 1 2\n"
    bad = tmp_path / "junk.log"
    bad.write_bytes(b"".join(lines[:3]) + junk + b"".join(lines[3:]))
    assert main(["run", "--dataset", "carmen", str(bad), "--out", str(tmp_path / "o"),
                 "--no-progress", "--no-plot"]) == 2
    line = one_error_line(capsys, "run")
    assert f"{bad}:4:" in line and "not a line of text" in line
    out = tmp_path / "skip"
    assert main(["run", "--dataset", "carmen", str(bad), "--out", str(out), "--no-progress",
                 "--no-plot", "--skip-bad-lines"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    counts = summary["reader"]["counts"]
    assert counts["bad_line"] == 1
    assert all(k.isascii() and k.isprintable() for k in counts), counts


# ----------------------------------------------------------------------------- long runs


def test_check_health_passes_a_good_run_and_names_the_step_of_a_bad_one(tmp_path, capsys,
                                                                        monkeypatch):
    import numpy as np

    from cmlkernel.errors import HealthError
    from cmlkernel.health import check_health
    from cmlkernel.pipeline import Cml

    data = {**SMALL, "filter": {"check_health": True}}
    sc = tmp_path / "healthy.yaml"
    sc.write_text(yaml.safe_dump(data))
    assert main(["simulate", str(sc), "--out", str(tmp_path / "ok"), "--no-plot"]) == 0
    capsys.readouterr()

    real_step = Cml.step

    def corrupting_step(self, *a, **kw):  # a covariance update gone wrong at step 7
        if self.step_index == 6:
            self.state.cov[0, 0] = -1.0
        return real_step(self, *a, **kw)

    monkeypatch.setattr(Cml, "step", corrupting_step)
    out = tmp_path / "bad"
    assert main(["simulate", str(sc), "--out", str(out), "--no-plot"]) == 2
    line = one_error_line(capsys, "simulate")
    assert "step 7: state covariance is not positive definite" in line, line
    assert not out.exists()

    from cmlkernel.state import State

    s = State(np.zeros(3), np.eye(3) * 0.01)
    check_health(s, 1)
    s.cov[0, 1] = 1e-3  # asymmetric
    with pytest.raises(HealthError, match="step 2: .* not symmetric"):
        check_health(s, 2)
    s.cov[0, 1] = 0.0
    s.mean[1] = np.nan
    with pytest.raises(HealthError, match="step 3: .* non-finite"):
        check_health(s, 3)


#: summary keys that differ between any two runs (timings) or say how the run went
NOT_RESULTS = {"processing_s", "processing_cpu_s", "realtime_factor", "realtime_factor_cpu",
               "checkpoints_written", "resumed_from_step"}


def _comparable(summary: dict) -> dict:
    assert {"n_features_mapped", "n_pairings", "reader", "odometry_counts"} <= set(summary)
    return {k: v for k, v in summary.items() if k not in NOT_RESULTS}


def _synthetic_urg_log(path: Path, n: int = 80) -> Path:
    """A URG rover log of ``n`` scans: the fixture's scans in turn, 10 Hz, the wheels
    turning at slightly different rates."""
    rows = [line.split() for line in URG.read_text().splitlines() if line.strip()]
    left = right = 100
    out = []
    for i in range(n):
        row = list(rows[i % len(rows)])
        left += 100 + i % 7
        right += 100 + i % 5
        row[0], row[2], row[3] = str(1_000_000 + 100_000 * i), str(left), str(right)
        out.append(" ".join(row))
    path.write_text("\n".join(out) + "\n")
    return path


def test_interrupted_run_resumes_to_identical_results(tmp_path, capsys, monkeypatch):
    """cml run checkpoints every N steps; a run interrupted after its third checkpoint and
    resumed with --resume gives the same trajectory, map figures, reader and odometry
    counts as an uninterrupted run. A checkpoint of another run is refused."""
    from cmlkernel.pipeline import Cml

    log = _synthetic_urg_log(tmp_path / "rover.dat")
    base = ["run", "--dataset", "urg", str(log), "--no-plot", "--no-progress",
            "--checkpoint-every", "12"]
    full = tmp_path / "full"
    assert main([*base, "--out", str(full)]) == 0
    real_step = Cml.step

    def interrupted(self, *a, **kw):
        if self.step_index == 40:
            raise KeyboardInterrupt
        return real_step(self, *a, **kw)

    out = tmp_path / "resumed"
    monkeypatch.setattr(Cml, "step", interrupted)
    assert main([*base, "--out", str(out)]) == 130
    assert (out / "checkpoint.pkl").is_file() and not (out / "summary.json").exists()
    monkeypatch.setattr(Cml, "step", real_step)
    capsys.readouterr()
    # a checkpoint of another configuration is refused; no checkpoint at all too
    assert main([*base, "--max-time", "5", "--out", str(out), "--resume"]) == 2
    assert "other inputs or configuration" in one_error_line(capsys, "run")
    assert main([*base, "--out", str(tmp_path / "none"), "--resume"]) == 2
    assert "no checkpoint" in one_error_line(capsys, "run")
    assert main([*base, "--out", str(out), "--resume"]) == 0
    assert not (out / "checkpoint.pkl").exists()
    a = json.loads((full / "summary.json").read_text())
    b = json.loads((out / "summary.json").read_text())
    assert a["steps"] >= 70 and b["resumed_from_step"] == 36
    assert _comparable(a) == _comparable(b)
    assert (out / "trajectory.tum").read_bytes() == (full / "trajectory.tum").read_bytes()
