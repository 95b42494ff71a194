"""Fault injection: a killed or failing run never hangs the next, never costs the others, loses nothing.

Each case runs the real ``momp`` command in a subprocess (a kill must hit the real process tree),
interrupts or breaks it, then reruns the same command: the rerun must finish (a timeout here is the
hang users saw), store every mission exactly once, and give the summaries of an uninterrupted run.

- kill -9 / SIGTERM of the main process at start-up, mid-run and near the end, for ``momp sweep``
  and ``momp mc --db``: its workers die with it (none may outlive it: they held the writer lock);
- kill -9 of one worker: the lost units are re-flown, the run finishes;
- a strategy that kills its own worker: only its missions become error rows, a rerun retries them;
- Ctrl-C while importing, SIGTERM: one line, no traceback;
- a full disk at several free sizes (tmpfs; skipped where this process may not mount);
- a strategy whose missions all raise: rows with their error, tables, exports and the report go on.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import PAPER_SIM

from momp_opt.cli import main
from momp_opt.study import ResultStore, cell_summaries, load_sweep, run_sweep

PLUGINS = Path(__file__).parent / "plugins"
SEEDS = 10
STRATEGIES = ("naive", "momp")
TOTAL = SEEDS * len(STRATEGIES)


def _sweep_text(name: str = "faults") -> str:
    # one mission per unit, 30-s missions on a coarse grid: ~0.1-0.3 s each, many kill points
    return (f'[sweep]\nname = "{name}"\nscenario = "{PAPER_SIM}"\nstrategies = {list(STRATEGIES)!r}\n'
            f'seeds = {{start = 0, count = {SEEDS}}}\nbatch_size = 1\n[sweep.vary]\n"scenario.timeout" = [30.0]\n'
            '"planner.n_accel" = [5]\n"planner.n_heading" = [16]\n').replace("'", '"')


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory) -> Path:
    f = tmp_path_factory.mktemp("faults") / "faults.toml"
    f.write_text(_sweep_text())
    return f


@pytest.fixture(scope="module")
def reference(sweep_file) -> str:
    """The summaries of an uninterrupted run of the sweep (in-process, one worker)."""
    db = sweep_file.with_name("reference.sqlite")
    run_sweep(load_sweep(sweep_file), store=db, jobs=1, progress=False)
    return _summaries(db)


def _summaries(db: Path) -> str:
    with ResultStore(db, create=False) as st:
        return json.dumps([r.summary for r in cell_summaries(st)], sort_keys=True, default=str)


def _counts(db: Path) -> tuple[int, int]:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)
    try:
        return con.execute("SELECT COUNT(*), COUNT(DISTINCT key) FROM missions").fetchone()
    finally:
        con.close()


def _stored(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        return _counts(db)[0]
    except sqlite3.Error:  # not created yet, or being created
        return 0


def _momp(*args: str) -> list[str]:
    return [sys.executable, "-m", "momp_opt.cli", *args]


@dataclass(frozen=True)
class _Proc:
    """One process: its PID and start time (clock ticks after boot), which name it even once the PID is reused."""

    pid: int
    start: int


def _stat(pid: int | str) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (the state first), None if there is no such process."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _workers(pid: int) -> list[_Proc]:
    """The worker processes of ``pid``, from one pass over /proc: its live (not zombie) children that run its
    own executable (forked pool workers), not the programs it runs meanwhile (``git`` for the code version at a
    sweep's start, ``gcc``), which come and go before any worker exists."""
    try:
        exe = os.readlink(f"/proc/{pid}/exe")
    except OSError:  # ended
        return []
    out = []
    for entry in Path("/proc").glob("[0-9]*"):
        fields = _stat(entry.name)
        if fields is None or int(fields[1]) != pid or fields[0] == "Z":
            continue
        try:
            if os.readlink(entry / "exe") != exe:
                continue
        except OSError:  # ended meanwhile
            continue
        out.append(_Proc(int(entry.name), int(fields[19])))
    return out


def _running(proc: _Proc) -> bool:
    """Whether ``proc`` exists and is not a zombie (a dead process its new parent has not reaped)."""
    fields = _stat(proc.pid)
    return fields is not None and int(fields[19]) == proc.start and fields[0] != "Z"


def _default_sigint() -> None:
    # pytest started from a background job of a non-interactive shell inherits SIGINT ignored, and an
    # ignored SIGINT stays ignored across exec: the command must see Ctrl-C as a terminal sends it
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(cmd: list[str], cwd: Path, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env=env, preexec_fn=_default_sigint)


def _wait_until(predicate, timeout: float = 120.0, step: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return False


def _error_lines(stderr: str) -> list[str]:
    assert "Traceback" not in stderr, stderr
    return [line for line in stderr.splitlines() if line.startswith("momp:")]


@contextlib.contextmanager
def _stopped_when(proc: subprocess.Popen, ready: Callable[[list[_Proc]], bool],
                  timeout: float = 120.0) -> Iterator[list[_Proc] | None]:
    """Wait until ``ready(workers)`` holds for the workers of ``proc`` (:func:`_workers`), then yield those
    workers with ``proc`` stopped (SIGSTOP), so that what was decided on is what the caller acts on: a
    stopped process forks, reaps, stores and shuts down nothing, and its workers stay its children (their
    PIDs cannot be reused). Yields None if ``proc`` ended first. ``proc`` is resumed (SIGCONT) on leaving,
    killed if anything here fails."""
    deadline = time.monotonic() + timeout
    try:
        while True:
            assert _wait_until(lambda: proc.poll() is not None or ready(_workers(proc.pid)),
                               max(deadline - time.monotonic(), 0.0)), "the condition to stop on never came"
            if proc.poll() is not None:
                yield None
                return
            os.kill(proc.pid, signal.SIGSTOP)
            # until every thread of it has stopped (or it ended); WNOWAIT leaves its exit for proc to reap
            os.waitid(os.P_PID, proc.pid, os.WSTOPPED | os.WEXITED | os.WNOWAIT)
            workers = _workers(proc.pid)  # decided on and acted on: the same reading of a frozen process
            if proc.poll() is None and ready(workers):
                break
            os.kill(proc.pid, signal.SIGCONT)  # it moved on between the two readings (e.g. a worker ended)
        try:
            yield workers
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGCONT)
    except BaseException:
        if proc.poll() is None:
            proc.kill()
        raise


def _signal_when(proc: subprocess.Popen, ready: Callable[[list[_Proc]], bool], signum: int, group: bool = False,
                 timeout: float = 60.0) -> tuple[list[_Proc], str]:
    """Once ``ready(workers)`` holds (:func:`_stopped_when`), send ``signum`` to ``proc`` (its process group
    if ``group``, as a terminal's Ctrl-C does) and collect its stderr; returns the workers it had when it
    was signalled ([] if it ended first). The process is killed if anything here fails."""
    with _stopped_when(proc, ready) as workers:
        if workers is not None:
            (os.killpg if group else os.kill)(proc.pid, signum)
    try:
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    return workers or [], err


def _rerun_equals_reference(cmd: list[str], cwd: Path, db: Path, reference: str) -> subprocess.CompletedProcess:
    rerun = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)  # a hang fails here
    assert rerun.returncode == 0, rerun.stderr
    assert "waiting" not in rerun.stderr, rerun.stderr  # nobody held the lock
    assert _counts(db) == (TOTAL, TOTAL)
    assert _summaries(db) == reference
    return rerun


# ---------------------------------------------------------------------- the main process killed


KILL_POINTS = {"start-up": 0, "mid-run": 4, "near the end": TOTAL - 4}


@pytest.mark.parametrize(("point", "signum"), [
    pytest.param(point, signum, id=f"{point}-{signal.Signals(signum).name}")
    for point, signum in [("start-up", signal.SIGKILL), ("mid-run", signal.SIGKILL), ("mid-run", signal.SIGTERM),
                          ("near the end", signal.SIGTERM)]])
def test_killed_sweep_leaves_no_worker_and_the_rerun_finishes(sweep_file, reference, tmp_path, signum, point):
    db = tmp_path / "x.sqlite"
    cmd = _momp("sweep", str(sweep_file), "--db", str(db), "--jobs", "2", "--no-progress")
    proc = _start(cmd, tmp_path)
    # at start-up: as soon as it has a worker; else once that many missions are stored, while it has workers
    workers, err = _signal_when(proc, lambda w: bool(w) and _stored(db) >= KILL_POINTS[point], signum)
    if proc.returncode == 0:
        pytest.skip("the sweep finished before it could be killed (a very fast machine)")
    assert workers, f"the sweep had no worker process to check: {err}"
    assert _wait_until(lambda: not any(map(_running, workers)), 60), f"workers {workers} outlived their parent"
    if signum == signal.SIGTERM:
        assert proc.returncode == 143
        lines = _error_lines(err)
        assert len(lines) == 1 and "stopped by SIGTERM" in lines[0] and "rerun the same command" in lines[0], err
    else:
        assert proc.returncode == -signal.SIGKILL
    kept = _stored(db)
    rerun = _rerun_equals_reference(cmd, tmp_path, db, reference)
    assert f"{kept} missions already stored, {TOTAL - kept} run now" in rerun.stderr


#: The Monte Carlo's missions: its work units are stored only as each ends, and the balanced units of two
#: workers end together, just before the pool shuts down, so the test signals it while its workers run,
#: before anything need be stored; 80 missions of 60 s keep them running for about a second.
MC_SEEDS = 40
MC_TOTAL = MC_SEEDS * len(STRATEGIES)


@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM], ids=["kill-9", "SIGTERM"])
def test_killed_monte_carlo_with_db_leaves_no_worker_and_the_rerun_finishes(tmp_path, signum):
    db = tmp_path / "mc.sqlite"

    def cmd(out: str) -> list[str]:
        return _momp("mc", str(PAPER_SIM), "--runs", str(MC_SEEDS), "--strategies", ",".join(STRATEGIES), "--jobs", "2",
                     "--set", "scenario.timeout=60", "--set", "planner.n_accel=5", "--set", "planner.n_heading=16",
                     "--db", str(db), "--out", out, "--no-progress")

    proc = _start(cmd("first"), tmp_path)
    workers, err = _signal_when(proc, lambda w: len(w) == 2, signum)
    assert proc.returncode != 0 and workers, f"the Monte Carlo ended before its two workers were seen: {err}"
    assert _wait_until(lambda: not any(map(_running, workers)), 60), f"workers {workers} outlived their parent"
    if signum == signal.SIGTERM:
        assert proc.returncode == 143
        lines = _error_lines(err)
        assert len(lines) == 1 and "stopped by SIGTERM" in lines[0], err
    else:
        assert proc.returncode == -signal.SIGKILL
    kept = _stored(db)
    rerun = subprocess.run(cmd("second"), cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert _counts(db) == (MC_TOTAL, MC_TOTAL)
    if kept:
        assert f"{kept} missions already stored, {MC_TOTAL - kept} run now" in rerun.stderr
    # from the complete database: the same missions, read back (in this process: nothing is killed or
    # flown here, so a separate interpreter would only add its start-up)
    assert main([*cmd(str(tmp_path / "reference"))[3:], "--jobs", "1"]) == 0
    first = json.loads((tmp_path / "second" / "summary.json").read_text())
    again = json.loads((tmp_path / "reference" / "summary.json").read_text())
    first.pop("wall_time_s"), again.pop("wall_time_s")
    assert first == again


# ---------------------------------------------------------------------- a worker killed


def test_a_killed_worker_costs_only_a_rerun_of_its_units(sweep_file, reference, tmp_path):
    db = tmp_path / "x.sqlite"
    cmd = _momp("sweep", str(sweep_file), "--db", str(db), "--jobs", "2", "--no-progress")
    proc = _start(cmd, tmp_path)
    try:
        # the sweep stopped meanwhile: the worker killed is one of its pool's, alive when killed
        with _stopped_when(proc, lambda w: bool(w) and _stored(db) >= 4) as workers:
            if workers is not None:
                os.kill(workers[0].pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    if workers is None:
        assert proc.returncode == 0, err
        pytest.skip("the sweep finished before its worker could be killed")
    if "worker process died" not in err:
        pytest.skip("the sweep finished before its worker could be killed")
    assert proc.returncode == 0, err
    lines = _error_lines(err)
    assert len(lines) == 1 and "SIGKILL" in lines[0] and "re-flying" in lines[0], err
    assert f"0 missions already stored, {TOTAL} run now (0 raised)" in err
    assert _counts(db) == (TOTAL, TOTAL)
    assert _summaries(db) == reference


def test_a_mission_that_kills_its_worker_alone_is_an_error_row_and_costs_nobody_else(tmp_path):
    db = tmp_path / "x.sqlite"
    f = tmp_path / "killer.toml"
    f.write_text(_sweep_text("killer").replace('["naive", "momp"]', '["naive", "kills-its-worker"]')
                 .replace("count = 10", "count = 3"))
    cmd = _momp("sweep", str(f), "--db", str(db), "--jobs", "2", "--no-progress", "--plugin",
                str(PLUGINS / "kills_its_worker.py"))
    first = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    assert "Traceback" not in first.stderr
    assert "6 run now (3 raised)" in first.stderr
    with ResultStore(db, create=False) as st:
        rows = st.missions()
    assert len(rows) == 6
    killed = [r for r in rows if r["strategy"] == "kills-its-worker"]
    assert all(r["status"] == "error" and r["error"].startswith("worker process died (SIGKILL") for r in killed), \
        [r["error"] for r in killed]
    assert all(r["status"] != "error" for r in rows if r["strategy"] == "naive")
    # a worker's death is not the mission's result: a rerun flies them again (and replaces the rows)
    second = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr
    assert "3 missions already stored, 3 run now (3 raised)" in second.stderr
    assert _counts(db) == (6, 6)


# ---------------------------------------------------------------------- interrupted before any work


def test_ctrl_c_while_importing_prints_one_line(tmp_path):
    marker = tmp_path / "importing"
    env = dict(os.environ, MOMP_TEST_IMPORT_MARKER=str(marker), MOMP_TEST_IMPORT_SLEEP="30")
    proc = _start(_momp("mc", str(PAPER_SIM), "--runs", "1", "--out", "o", "--plugin",
                        str(PLUGINS / "slow_import.py")), tmp_path, env=env)
    _, err = _signal_when(proc, lambda _: marker.exists(), signal.SIGINT, group=True)  # a terminal's Ctrl-C
    assert proc.returncode == 130
    assert err.strip() == "momp: stopped by Ctrl-C"


def test_ctrl_c_without_db_does_not_claim_anything_is_stored(tmp_path):
    proc = _start(_momp("mc", str(PAPER_SIM), "--runs", "6", "--jobs", "2", "--out", "o", "--no-progress"), tmp_path)
    _, err = _signal_when(proc, bool, signal.SIGINT, group=True)  # once it has workers
    assert proc.returncode == 130, err
    lines = _error_lines(err)
    assert len(lines) == 1 and "nothing is stored" in lines[0] and "rerun" not in lines[0], err
    assert not (tmp_path / "o" / "summary.json").exists()


# ---------------------------------------------------------------------- a full disk


def _fill(path: Path) -> None:
    """Write ``path`` until its disk is full."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT)
    try:
        while True:
            os.write(fd, b"\0" * 1024)
    except OSError:
        pass
    finally:
        os.close(fd)


def _mount_small_disk(where: Path, size: str) -> None:
    where.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({done.stderr.strip() or 'mount failed'})")


@pytest.mark.parametrize("size", ["16k", "64k", "256k"])
def test_a_full_disk_gives_one_line_and_keeps_what_is_stored(sweep_file, reference, tmp_path, size, capsys):
    disk = tmp_path / "disk"
    _mount_small_disk(disk, size)
    try:
        db = disk / "x.sqlite"
        run = subprocess.run(_momp("sweep", str(sweep_file), "--db", str(db), "--jobs", "2", "--no-progress"),
                             cwd=tmp_path, capture_output=True, text=True, timeout=300)
        lines = _error_lines(run.stderr)
        if run.returncode == 0:
            assert not lines, run.stderr  # it fitted
        else:
            assert run.returncode == 2 and len(lines) == 1, run.stderr
            assert "x.sqlite" in lines[0] and ("full" in lines[0] or "disk I/O" in lines[0]), run.stderr
        kept = _stored(db)
        if kept:  # what is stored can be read on the full disk (a reader: in this process)
            assert main(["results", str(db), "--json"]) == 0, capsys.readouterr().err
            assert json.loads(capsys.readouterr().out)
        moved = tmp_path / "moved.sqlite"
        if db.exists() and db.stat().st_size:
            shutil.copy(db, moved)
            if db.with_name("x.sqlite-wal").exists():  # committed missions the full disk kept from a checkpoint
                shutil.copy(db.with_name("x.sqlite-wal"), tmp_path / "moved.sqlite-wal")
    finally:
        subprocess.run(["umount", str(disk)], check=False)
    # the run on the full disk ended on its own (no process was killed, no lock is left): the rerun on the
    # copy runs in this process, and must complete the stored missions to the uninterrupted run's summaries
    capsys.readouterr()
    assert main(["sweep", str(sweep_file), "--db", str(moved), "--jobs", "2", "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "waiting" not in err, err
    assert _counts(moved) == (TOTAL, TOTAL)
    assert _summaries(moved) == reference
    assert f"{kept} missions already stored, {TOTAL - kept} run now" in err, err


def test_monte_carlo_final_write_on_a_full_disk_leaves_no_partial_results(tmp_path, capsys):
    disk = tmp_path / "disk"
    _mount_small_disk(disk, "8k")
    try:
        code = main(["mc", str(PAPER_SIM), "--runs", "2", "--set", "scenario.timeout=3", "--jobs", "1",
                     "--out", str(disk / "o"), "--no-progress"])
        err = capsys.readouterr().err
        lines = _error_lines(err)
        assert code == 1 and len(lines) == 1 and "saved to" in lines[0], err
        assert list(disk.iterdir()) == []  # nothing half-written beside the rescue, not even the directory
        rescue = Path(lines[0].split("saved to ")[1].split(" instead")[0])
        assert sorted(p.name for p in rescue.iterdir()) == ["consistency.npz", "runs.csv", "summary.json"]
        shutil.rmtree(rescue)
    finally:
        subprocess.run(["umount", str(disk)], check=False)


# ---------------------------------------------------------------------- missions that all raise


def test_a_strategy_whose_missions_all_raise_is_summarised_and_exported(tmp_path, capsys):
    plugin = str(PLUGINS / "always_raises.py")
    db = tmp_path / "raise.sqlite"
    args = ["mc", str(PAPER_SIM), "--runs", "2", "--set", "scenario.timeout=3", "--jobs", "1", "--no-progress",
            "--plugin", plugin, "--strategies", "always-raises,naive"]
    assert main([*args, "--out", str(tmp_path / "plain")]) == 0
    out = capsys.readouterr().out
    assert "always-raises 2 of 2" in out and "PluginFault" in out
    summary = json.loads((tmp_path / "plain" / "summary.json").read_text())
    assert summary["strategies"]["always-raises"]["errors"] == 2
    assert summary["strategies"]["naive"]["errors"] == 0 and summary["strategies"]["naive"]["runs"] == 2
    assert summary["paired"]["always-raises_vs_naive"]["both"] + summary["paired"]["always-raises_vs_naive"][
        "neither"] == 0  # a mission that raised pairs with nothing
    runs = (tmp_path / "plain" / "runs.csv").read_text()
    assert runs.count(",always-raises,") == 2 and "nan" not in runs

    assert main([*args, "--out", str(tmp_path / "stored"), "--db", str(db)]) == 0
    capsys.readouterr()
    assert main(["results", str(db)]) == 0
    assert "always-raises 2 of 2" in capsys.readouterr().out
    assert main(["results", str(db), "--json", "--csv", str(tmp_path / "all.csv"), "--export",
                 str(tmp_path / "cells")]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc[0]["strategies"]["always-raises"]["errors"] == 2
    assert (tmp_path / "all.csv").read_text().count("PluginFault") >= 2
    assert main(["report", str(db), "--out", str(tmp_path / "report.html")]) == 0
    page = (tmp_path / "report.html").read_text()
    assert "always-raises: 2 of 2 missions raised" in page and "PluginFault" in page


# ---------------------------------------------------------------------- read-only and unwritable places


@pytest.fixture(scope="module")
def small_db(tmp_path_factory) -> Path:
    """A results database of 4 short missions."""
    db = tmp_path_factory.mktemp("small") / "small.sqlite"
    assert main(["mc", str(PAPER_SIM), "--runs", "2", "--strategies", "naive,adaptive", "--set", "scenario.timeout=3",
                 "--jobs", "1", "--no-progress", "--db", str(db), "--out", str(db.with_name("out"))]) == 0
    return db


def _read_only_copy(small_db: Path, tmp_path: Path) -> tuple[Path, Path]:
    src, mnt = tmp_path / "src", tmp_path / "ro"
    src.mkdir()
    mnt.mkdir()
    shutil.copy(small_db, src / "small.sqlite")
    done = subprocess.run(["mount", "--bind", str(src), str(mnt)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot bind-mount here ({done.stderr.strip() or 'mount failed'})")
    subprocess.run(["mount", "-o", "remount,ro,bind", str(mnt)], check=True)
    return src, mnt


def test_a_database_on_a_read_only_filesystem_is_read(small_db, tmp_path, capsys):
    _, mnt = _read_only_copy(small_db, tmp_path)
    try:
        assert main(["results", str(mnt / "small.sqlite"), "--json"]) == 0
        read_only = capsys.readouterr().out
        assert main(["results", str(small_db), "--json"]) == 0
        assert read_only == capsys.readouterr().out
        assert main(["report", str(mnt / "small.sqlite"), "--out", str(tmp_path / "r.html")]) == 0
        assert sorted(p.name for p in mnt.iterdir()) == ["small.sqlite"]  # a reader created nothing
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


@pytest.mark.parametrize("option", ["--csv", "--parquet", "--export"])
def test_export_targets_are_checked_before_any_work(small_db, tmp_path, capsys, option):
    in_the_way = tmp_path / "a_file"
    in_the_way.write_text("x")
    targets = {"/proc": "/proc/x.out", "a file in the way": str(in_the_way / "x.out")}
    if option != "--export":
        targets["a directory"] = str(tmp_path)
    _, mnt = _read_only_copy(small_db, tmp_path)
    try:
        targets["a read-only directory"] = str(mnt / "x.out")
        for what, target in targets.items():
            code = main(["results", str(small_db), option, target])
            err = capsys.readouterr().err
            lines = _error_lines(err)
            assert code == 2 and len(lines) == 1 and option in lines[0] and target in lines[0], (what, err)
        assert sorted(p.name for p in mnt.iterdir()) == ["small.sqlite"]
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


@pytest.mark.parametrize("option", ["--csv", "--export"])
def test_an_export_onto_a_full_disk_leaves_nothing_half_written(small_db, tmp_path, capsys, option):
    disk = tmp_path / "disk"
    _mount_small_disk(disk, "64k")
    try:
        _fill(disk / "filler")  # an empty file still fits (the probe passes); no byte of the export does
        code = main(["results", str(small_db), option, str(disk / "x")])
        lines = _error_lines(capsys.readouterr().err)
        assert code == 1 and len(lines) == 1 and "writing failed" in lines[0] and "nothing was written" in lines[0]
        leftovers = [p for p in disk.rglob("*") if p.name != "filler"]
        assert leftovers == [] or (option == "--export" and leftovers == [disk / "x"])  # the directory named
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_a_dask_sweep_stopped_by_sigterm_says_one_line_and_resumes_locally(sweep_file, reference, tmp_path):
    pytest.importorskip("distributed")
    db = tmp_path / "x.sqlite"
    proc = _start(_momp("sweep", str(sweep_file), "--db", str(db), "--jobs", "2", "--executor", "dask",
                        "--no-progress"), tmp_path)
    _, err = _signal_when(proc, lambda _: _stored(db) >= 2, signal.SIGTERM)
    if proc.returncode == 0:
        pytest.skip("the sweep finished before it could be stopped")
    assert proc.returncode == 143
    assert [line for line in err.splitlines() if not line.startswith("sweep ")] == _error_lines(err), err
    assert len(_error_lines(err)) == 1 and "stopped by SIGTERM" in err  # no Dask warning or traceback
    _rerun_equals_reference(_momp("sweep", str(sweep_file), "--db", str(db), "--jobs", "2", "--no-progress"),
                            tmp_path, db, reference)
