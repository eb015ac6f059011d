"""An adversarial pass over the command line: every bad value, path or input file exits 2 with a short
message naming its source (the option or the file), never a traceback, and before anything is opened.

Each case runs the CLI's main() in-process (an unexpected exception fails the test with its traceback), and
one case of each kind also as the real CLI in a subprocess (`python -m vvdyno_rt ...`, PYTHONPATH inherited):
~1 s of imports a process, so not all 85. Read-only paths are under /proc and /sys: the tests run as root, where a chmod'ed
directory still accepts writes.
"""

from __future__ import annotations

import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

BUS = ["--interface", "virtual", "--channel", "vvdyno-inputs"]
RO_FILE = "/proc/vvdyno-ro/x.sqlite"  # /proc: nothing can be created there, not even by root
RO_DIR = "/proc/vvdyno-ro-dir"
SYS_FILE = "/sys/vvdyno-ro.blf"
OMEGA_TOO_HIGH = "controller.feedback.omega_n_rad_s=5000"  # pre-warp above Nyquist at 1 kHz: DesignError


def cli(*argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vvdyno_rt", *argv], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def w(tmp_path_factory) -> dict[str, str]:
    """The workspace: a good run database (a 1 s sim), broken copies, a file, a directory, broken logs."""
    d = tmp_path_factory.mktemp("inputs")
    good = d / "good.sqlite"
    cp = cli("sim", "--duration", "1", "--db", str(good), "--json")
    assert cp.returncode == 0, cp.stderr
    out = {"tmp": str(d), "good": str(good)}

    def broken(name: str, *sql: str) -> None:
        p = d / f"{name}.sqlite"
        shutil.copy(good, p)
        con = sqlite3.connect(p)
        for s in sql:
            con.execute(s)
        con.commit()
        con.close()
        out[name] = str(p)

    values = ["w_rad_s", "w_v_rad_s", "t_meas_nm", "t_veh_hat_nm", "t_ff_nm", "u_ff", "u_fb", "u", "dp_pa",
              "period_us", "compute_us", "w_true_rad_s", "t_veh_true_nm", "t_dyno_true_nm", "v_cycle_mps"]
    broken("dt0", "UPDATE meta SET value='0' WHERE key='dt_s'")
    broken("dtnan", "UPDATE meta SET value='nan' WHERE key='dt_s'")
    broken("dtneg", "UPDATE meta SET value='-0.001' WHERE key='dt_s'")
    broken("dtfar", "UPDATE meta SET value='1e300' WHERE key='dt_s'")
    broken("tnull", "UPDATE samples SET t_s=NULL")
    broken("allnull", "UPDATE samples SET " + ", ".join(f"{c}=NULL" for c in values))
    broken("inf", "UPDATE samples SET w_rad_s=9e999, u=-9e999")
    broken("nosamples", "DELETE FROM samples")
    broken("onesample", "DELETE FROM samples WHERE tick > 0")
    broken("nosamplestable", "DROP TABLE samples")
    broken("nometa", "DROP TABLE meta")
    broken("nostate", "UPDATE samples SET state=NULL")
    broken("cfggarbage", "UPDATE meta SET value='vehicle: {mass_kg: [1, 2' WHERE key='config_yaml'")
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n" \
           "c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: [*c, *c, *c, *c, *c, *c, *c, *c, *c]\n"  # billion laughs
    broken("cfgbomb", f"UPDATE meta SET value='{bomb}' WHERE key='config_yaml'")
    broken("cfgvalue", "UPDATE meta SET value='vehicle: {mass_kg: -5}' WHERE key='config_yaml'")
    broken("duptick", "INSERT INTO samples SELECT * FROM samples WHERE tick = 500")
    broken("tback", "UPDATE samples SET t_s = t_s - 0.5 WHERE tick = 600")
    (d / "garbage.sqlite").write_text("not an SQLite file\n" * 20)
    out["garbage"] = str(d / "garbage.sqlite")
    (d / "afile").write_text("a regular file\n")
    out["file"] = str(d / "afile")
    (d / "adir").mkdir()
    out["dir"] = str(d / "adir")

    import can
    from can.io.blf import BLFWriter

    msgs = [can.Message(arbitration_id=0x100 + i % 3, data=bytes([i % 256] * 8), timestamp=1000 + i * 1e-3, is_rx=bool(i % 2))
            for i in range(20000)]
    bw = BLFWriter(str(d / "whole.blf"))
    for m in msgs:
        bw.on_message_received(m)
    bw.stop()
    data = (d / "whole.blf").read_bytes()
    (d / "half.blf").write_bytes(data[: len(data) // 2])
    out["half_blf"] = str(d / "half.blf")
    ow = BLFWriter(str(d / "open.blf"))  # the writer never closes it: a header with no size, no count
    for m in msgs:
        ow.on_message_received(m)
    ow.file.flush()
    shutil.copy(d / "open.blf", d / "unclosed.blf")
    ow.stop()
    out["unclosed_blf"] = str(d / "unclosed.blf")
    with can.Logger(str(d / "whole.asc")) as lg:
        for m in msgs[:2000]:
            lg.on_message_received(m)
    text = (d / "whole.asc").read_text()
    (d / "half.asc").write_text(text[: len(text) // 2])
    out["half_asc"] = str(d / "half.asc")
    return out


# (id, argv with {placeholders} from the workspace, a word the message must contain)
CASES = [
    # numbers: nan / inf / negative / zero / not a number, each naming its option
    ("sim-duration-nan", "sim --duration nan", "--duration"),
    ("sim-duration-inf", "sim --duration inf", "--duration"),
    ("sim-duration-neg", "sim --duration -1", "--duration"),
    ("sim-duration-zero", "sim --duration 0", "--duration"),
    ("sim-duration-abc", "sim --duration abc", "--duration"),
    ("sim-seed-neg", "sim --seed -1", "--seed"),
    ("sim-seed-abc", "sim --seed abc", "--seed"),
    ("sim-seed-float", "sim --seed 1.5", "--seed"),
    ("run-duration-nan", "run --duration nan", "--duration"),
    ("run-duration-inf", "run --duration inf", "--duration"),
    ("run-duration-zero", "run --duration 0", "--duration"),
    ("run-duration-neg", "run --duration -1", "--duration"),
    ("run-duration-abc", "run --duration abc", "--duration"),
    ("demo-duration-nan", "demo --duration nan", "--duration"),
    ("demo-duration-zero", "demo --duration 0", "--duration"),
    ("demo-duration-neg", "demo --duration -1", "--duration"),
    ("emulate-duration-nan", "emulate --duration nan", "--duration"),
    ("emulate-initial-speed-neg", "emulate --initial-speed -1", "--initial-speed"),
    ("emulate-initial-speed-inf", "emulate --initial-speed inf", "--initial-speed"),
    ("emulate-lockstep-timeout-zero", "emulate --lockstep-timeout 0", "--lockstep-timeout"),
    ("emulate-lockstep-timeout-nan", "emulate --lockstep-timeout nan", "--lockstep-timeout"),
    ("emulate-rt-priority-neg", "emulate --rt-priority -1", "--rt-priority"),
    ("emulate-rt-priority-high", "emulate --rt-priority 100", "--rt-priority"),
    ("emulate-rt-priority-abc", "emulate --rt-priority abc", "--rt-priority"),
    ("emulate-seed-neg", "emulate --seed -5", "--seed"),
    ("verify-rates-nan", "verify inertia --rates 1,nan --no-db", "--rates"),
    ("verify-rates-abc", "verify inertia --rates abc --no-db", "--rates"),
    ("verify-runs-zero", "verify inertia --runs 0", "--runs"),
    ("verify-margin-zero", "verify inertia --margin 0", "--margin"),
    ("verify-margin-nan", "verify inertia --margin nan", "--margin"),
    ("verify-speed-inf", "verify coastdown --speed inf", "--speed"),
    ("verify-powertrain-neg", "verify inertia --powertrain-limit -1", "--powertrain-limit"),
    ("verify-seed-abc", "verify inertia --seed abc", "--seed"),
    # output paths: read-only, a directory where a file is expected (and the reverse), under a file
    ("sim-db-proc", f"sim --db {RO_FILE}", "--db"),
    ("sim-db-dir", "sim --db {dir}", "is a directory"),
    ("sim-db-under-file", "sim --db {file}/x.sqlite", "not a directory"),
    ("run-db-proc", f"run {' '.join(BUS)} --db {RO_FILE}", "--db"),
    ("run-db-dir", f"run {' '.join(BUS)} --db {{dir}}", "is a directory"),
    ("run-db-dir-proc", f"run {' '.join(BUS)} --db-dir {RO_DIR}", "--db-dir"),
    ("run-db-dir-file", f"run {' '.join(BUS)} --db-dir {{file}}", "--db-dir"),
    ("run-raw-log-proc", f"run {' '.join(BUS)} --no-db --raw-log /proc/x.blf", "--raw-log"),
    ("run-raw-log-dir", f"run {' '.join(BUS)} --no-db --raw-log {{dir}}", "--raw-log"),
    ("run-db-no-space", f"run {' '.join(BUS)} --db {{tmp}}/big.sqlite --duration 1e12", "MB free"),
    ("demo-db-proc", f"demo --duration 3 --db {RO_FILE}", "--db"),
    ("demo-db-dir", "demo --duration 3 --db {dir}", "is a directory"),
    ("demo-raw-log-sys", f"demo --duration 3 --db {{tmp}}/demo-never.sqlite --raw-log {SYS_FILE}", "--raw-log"),
    ("emulate-truth-proc", f"emulate {' '.join(BUS)} --truth {RO_FILE}", "--truth"),
    ("emulate-truth-dir", f"emulate {' '.join(BUS)} --truth {{dir}}", "--truth"),
    ("emulate-truth-dir-file", f"emulate {' '.join(BUS)} --truth-dir {{file}}", "--truth-dir"),
    ("emulate-truth-dir-proc", f"emulate {' '.join(BUS)} --truth-dir {RO_DIR}", "--truth-dir"),
    ("verify-db-proc", f"verify inertia --db {RO_FILE}", "--db"),
    ("export-out-dir", "export {good} --to csv --out {dir}", "--out"),
    ("export-out-proc", "export {good} --to csv --out /proc/x.csv", "--out"),
    ("report-out-file", "report {good} --out {file}", "--out"),
    ("report-out-proc", f"report {{good}} --out {RO_DIR}", "--out"),
    # input files: run databases that are not, or hold nothing a report can be made of
    ("export-db-missing", "export {tmp}/missing.sqlite --to csv", "missing.sqlite"),
    ("export-db-dir", "export {dir} --to csv", "adir"),
    ("export-db-garbage", "export {garbage} --to csv --out {tmp}/g.csv", "garbage.sqlite"),
    ("export-db-no-table", "export {nosamplestable} --to csv --out {tmp}/t.csv", "nosamplestable.sqlite"),
    ("export-mf4-no-samples", "export {nosamples} --to mf4 --out {tmp}/n.mf4", "nosamples.sqlite"),
    ("report-db-missing", "report {tmp}/missing.sqlite", "missing.sqlite"),
    ("report-db-garbage", "report {garbage} --out {tmp}/r1", "garbage.sqlite"),
    ("report-db-no-table", "report {nosamplestable} --out {tmp}/r2", "nosamplestable.sqlite"),
    ("report-db-no-meta", "report {nometa} --out {tmp}/r3", "nometa.sqlite"),
    ("report-dt-zero", "report {dt0} --out {tmp}/r4", "dt_s"),
    ("report-dt-nan", "report {dtnan} --out {tmp}/r5", "dt_s"),
    ("report-dt-neg", "report {dtneg} --out {tmp}/r6", "dt_s"),
    ("report-dt-far", "report {dtfar} --out {tmp}/r7", "dt_s"),
    ("report-t-null", "report {tnull} --out {tmp}/r8", "t_s"),
    ("report-all-null", "report {allnull} --out {tmp}/r9", "allnull.sqlite"),
    ("report-inf", "report {inf} --out {tmp}/r10", "infinite"),
    ("report-no-samples", "report {nosamples} --out {tmp}/r11", "no samples"),
    ("report-one-sample", "report {onesample} --out {tmp}/r12", "at least"),
    ("report-no-running", "report {nostate} --out {tmp}/r13", "RUNNING"),
    # the stored config is validated as a config file is; samples must have one row per tick, time increasing
    ("report-config-garbage", "report {cfggarbage} --out {tmp}/r14", "meta config_yaml"),
    ("report-config-alias-bomb", "report {cfgbomb} --out {tmp}/r15", "aliases"),
    ("report-config-bad-value", "report {cfgvalue} --out {tmp}/r16", "vehicle.mass_kg"),
    ("report-duplicate-tick", "report {duptick} --out {tmp}/r17", "tick 500 appears twice"),
    ("report-time-backwards", "report {tback} --out {tmp}/r18", "does not come after"),
    ("replay-from-run-alias-bomb", "replay {half_blf} --from-run {cfgbomb}", "aliases"),
    # run's raw CAN log: a suffix no writer takes, an existing file (never overwritten)
    ("run-raw-log-suffix", "run --interface remote --channel ws://127.0.0.1:1/ --raw-log {tmp}/x.xyz --no-db",
     "expected a file name ending in one of"),
    ("run-raw-log-exists", "run --interface remote --channel ws://127.0.0.1:1/ --raw-log {tmp}/whole.blf --no-db",
     "the file exists"),
    # CAN logs for replay: cut short, never closed, not there
    ("replay-blf-half", "replay {half_blf}", "truncated"),
    ("replay-blf-unclosed", "replay {unclosed_blf}", "truncated"),
    ("replay-asc-half", "replay {half_asc}", "truncated"),
    ("replay-missing", "replay {tmp}/nope.blf", "nope.blf"),
    ("replay-dir", "replay {dir}", "adir"),
    ("replay-from-run-garbage", "replay {half_blf} --from-run {garbage}", "garbage.sqlite"),
    # a design error: exit 2 before the logger, the bus or a process starts
    ("run-design-error", f"run {' '.join(BUS)} --db {{tmp}}/design/run.sqlite --set {OMEGA_TOO_HIGH}", "Nyquist"),
    ("demo-design-error", f"demo --duration 3 --db {{tmp}}/design/demo.sqlite --set {OMEGA_TOO_HIGH}", "Nyquist"),
]


# the cases that also run as a subprocess: one per kind of input (number, path, run database, log, design)
AS_PROCESS = {"sim-duration-nan", "run-duration-zero", "emulate-rt-priority-abc", "verify-rates-abc", "run-db-proc",
              "demo-db-dir", "emulate-truth-dir-file", "export-out-dir", "report-dt-nan", "report-db-garbage",
              "replay-blf-half", "run-design-error"}


def inproc(argv: list[str], capsys) -> tuple[int, str, str]:
    from vvdyno_rt.cli import main

    capsys.readouterr()
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's type errors
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.parametrize("argv, expect, proc", [pytest.param(a, e, i in AS_PROCESS, id=i) for i, a, e in CASES])
def test_bad_input_exits_2_with_a_short_message(w, argv, expect, proc, capsys):
    args = argv.format(**w).split()
    if proc:
        cp = cli(*args)
        rc, out, err = cp.returncode, cp.stdout, cp.stderr
    else:
        rc, out, err = inproc(args, capsys)
    assert rc == 2, f"rc {rc}\nstdout: {out[-1000:]}\nstderr: {err[-2000:]}"
    assert "Traceback" not in err, err
    assert 0 < len(err.strip().splitlines()) <= 4, err
    assert expect in err, err
    assert not (Path(w["tmp"]) / "design" / "run.sqlite").exists()  # nothing opened on a design error
    assert not (Path(w["tmp"]) / "design" / "demo.sqlite").exists()


def test_the_case_count():
    assert len(CASES) >= 40 and len({c[0] for c in CASES}) == len(CASES)


@pytest.mark.parametrize("json_out", [True, False], ids=["json", "table"])
def test_closed_stdout_pipe_is_quiet(json_out):
    """`vvdyno-rt sim --json | head -c 10`: the reader is gone before the output: no BrokenPipeError traceback."""
    p = subprocess.Popen([sys.executable, "-m", "vvdyno_rt", "sim", "--duration", "1", "--no-db", *(["--json"] if json_out else [])],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()
    err = p.stderr.read().decode()
    rc = p.wait(timeout=60)
    assert rc == 141, err
    assert "Traceback" not in err and "BrokenPipe" not in err, err
