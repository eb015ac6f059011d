"""Strict configuration: no coercion, strict YAML, physical ranges, protective safety bounds with an explicit
acknowledgement, errors that name the file / --set and the dotted path, a bad DBC or cycle CSV is exit 2."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vvdyno_rt.cli import main
from vvdyno_rt.config import (
    MAX_DEPTH,
    Config,
    ConfigError,
    PlantConfig,
    SupervisorConfig,
    load_config,
    load_plant,
    unsafe_settings,
)

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def err_of(*args, **kw) -> str:
    with pytest.raises(ConfigError) as ei:
        load_config(*args, **kw)
    return str(ei.value)


def write(tmp_path, text: str | bytes, name: str = "c.yaml") -> Path:
    f = tmp_path / name
    (f.write_bytes if isinstance(text, bytes) else f.write_text)(text)
    return f


def cli(*argv: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vvdyno_rt", *argv], capture_output=True, text=True,
                          timeout=timeout, env=ENV, cwd=ROOT)


# ------------------------------------------------------------------------------------------ 1. no coercion
def test_yaml_int_is_a_float_and_set_values_are_yaml_scalars(tmp_path):
    f = write(tmp_path, "vehicle: {mass_kg: 1500}\nrig: {j_dyno_kgm2: 2.5e-1}\n")
    cfg = load_config([f], ["vehicle.wheel_radius_m=0.31", "supervisor.max_stall_periods=200"])
    assert cfg.vehicle.mass_kg == 1500.0 and isinstance(cfg.vehicle.mass_kg, float)
    assert cfg.rig.j_dyno_kgm2 == 0.25 and cfg.vehicle.wheel_radius_m == 0.31
    assert load_config([], ["vehicle.mass_kg=1500"]).vehicle.mass_kg == 1500.0
    assert load_config([], ["vehicle.mass_kg=1e3"]).vehicle.mass_kg == 1000.0  # YAML 1.2 float without a dot


@pytest.mark.parametrize("value", ["true", "false", "'1500'", '"1500"', "yes", "[1500]", "{a: 1}", "null"])
def test_bool_or_string_is_never_a_number(tmp_path, value):
    f = write(tmp_path, f"vehicle:\n  mass_kg: {value}\n")
    msg = err_of([f])
    assert str(f) in msg and "vehicle.mass_kg" in msg


def test_set_bad_number_names_the_set():
    msg = err_of([], ["vehicle.mass_kg=abc"])
    assert "--set vehicle.mass_kg=abc" in msg and "vehicle.mass_kg" in msg and "valid number" in msg
    assert "embedded defaults" not in msg


@pytest.mark.parametrize("item", ["loop.lock_memory=1", "loop.status_every_n=true", "loop.status_every_n=2.0",
                                  "controller.sensors.torque_sign=true", "controller.observer.order=true",
                                  "can.e2e=1", "can.bitrate='500000'"])
def test_strict_bools_ints_and_literals(item):
    assert "--set " + item in err_of([], [item])


def test_strict_on_direct_construction_too():
    with pytest.raises(ValueError):
        Config.model_validate({"vehicle": {"mass_kg": True}})
    assert Config.model_validate({"vehicle": {"mass_kg": 1500}}).vehicle.mass_kg == 1500.0


# ------------------------------------------------------------------------------------------ 2. strict YAML
def test_duplicate_key_top_level_and_nested(tmp_path):
    f = write(tmp_path, "vehicle:\n  mass_kg: 1500\nvehicle:\n  mass_kg: 1\n")
    msg = err_of([f])
    assert f"{f}:3:" in msg and "duplicate key vehicle" in msg and "line 1" in msg
    f = write(tmp_path, "controller:\n  feedback:\n    zeta: 1\n    omega_n_rad_s: 10\n    zeta: 2\n")
    msg = err_of([f])
    assert f"{f}:5:" in msg and "controller.feedback.zeta" in msg and "first at line 3" in msg


def test_alias_bomb_is_refused_fast_and_short(tmp_path):
    lines = ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    for i in range(1, 9):
        lines.append(f"{chr(97 + i)}: &{chr(97 + i)} [" + ",".join(["*" + chr(96 + i)] * 9) + "]")
    f = write(tmp_path, "\n".join(lines) + "\n")
    assert f.stat().st_size < 400
    t0 = time.monotonic()
    msg = err_of([f])
    assert time.monotonic() - t0 < 1.0
    assert "aliases" in msg and str(f) in msg and len(msg) < 300


def test_any_alias_is_refused(tmp_path):
    f = write(tmp_path, "vehicle: &v {mass_kg: 1500}\nplant_copy: *v\n")
    assert "aliases (*v) are not allowed" in err_of([f])


@pytest.mark.parametrize("text", ["[" * 20000 + "]" * 20000, "{a: " * 5000 + "1" + "}" * 5000,
                                  "".join("  " * i + f"k{i}:\n" for i in range(100))])
def test_deep_nesting_is_an_error_not_recursion(tmp_path, text):
    f = write(tmp_path, text + "\n")
    msg = err_of([f])
    assert str(f) in msg and f"deeper than {MAX_DEPTH}" in msg


def test_deep_set_path_and_value():
    assert "deeper than" in err_of([], ["a." * 5000 + "b=1"])
    assert "deeper than" in err_of([], ["vehicle.name=" + "[" * 5000 + "]" * 5000])


@pytest.mark.parametrize("data, what", [
    (b"vehicle: {mass_kg: 1500\xe9}\n", "offset 23"),      # Latin-1
    (bytes(range(256)) * 4, "not UTF-8"),                  # binary
    (b"\xff\xfe" + "vehicle: {}".encode("utf-16-le"), "offset 0"),
])
def test_file_must_be_utf8(tmp_path, data, what):
    f = write(tmp_path, data)
    msg = err_of([f])
    assert str(f) in msg and what in msg and "not UTF-8 text" in msg


def test_file_size_is_bounded(tmp_path):
    f = write(tmp_path, "# " + "x" * (300 * 1024) + "\nvehicle: {mass_kg: 1500}\n")
    assert "larger than" in err_of([f])


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n", "null\n", "~\n", "---\n", "{}\n"])
def test_empty_file_is_an_error(tmp_path, text):
    f = write(tmp_path, text)
    msg = err_of([f])
    assert msg.startswith(f"empty config file: {f}") and "expected a mapping of sections" in msg


@pytest.mark.parametrize("text", ["- vehicle\n", "42\n", "just a string\n", "[1, 2]\n"])
def test_top_level_non_mapping(tmp_path, text):
    f = write(tmp_path, text)
    assert "expected a mapping of sections at the top level" in err_of([f])


# ------------------------------------------------------------------------------------------ 3. physical ranges
@pytest.mark.parametrize("path, value, bound", [
    ("vehicle.mass_kg", "1e300", "≤ 100000"), ("vehicle.mass_kg", "5", "10 ≤"), ("rig.j_dyno_kgm2", "1e200", "≤ 10000"),
    ("vehicle.wheel_radius_m", "30", "≤ 3"), ("loop.rate_hz", "1e6", "≤ 20000"), ("loop.rate_hz", "1", "10 ≤"),
    ("rig.dp_nominal_psi", "1e7", "≤ 10000"), ("controller.feedback.omega_n_rad_s", "1e9", "≤ 100000"),
    ("controller.feedforward.lambda_rad_s", "0", "0.1 ≤"), ("controller.observer.pole_rad_s", "1e12", "≤ 100000"),
    ("controller.feedback.model.p1", "1e9", "≤ 10000"), ("rig.swash_time_constant_s", "100", "≤ 10"),
])
def test_physical_bounds_state_the_range(path, value, bound):
    msg = err_of([], [f"{path}={value}"])
    assert path in msg and "expected" in msg and bound in msg, msg


def test_plant_bounds_and_plant_set_prefix():
    with pytest.raises(ConfigError) as ei:
        load_plant([], ["shaft.j_dyno_kgm2=1e200"], set_prefix="plant.")
    msg = str(ei.value)
    assert "--set plant.shaft.j_dyno_kgm2=1e200" in msg and "≤ 10000" in msg


def test_cli_plant_set_error_keeps_the_prefix(capsys):
    assert main(["sim", "--no-db", "--duration", "0.1", "--set", "plant.torque_cell.noise_std_nm=abc"]) == 2
    assert "--set plant.torque_cell.noise_std_nm=abc" in capsys.readouterr().err


@pytest.mark.parametrize("preset", sorted(str(p.relative_to(ROOT)) for p in (ROOT / "config").rglob("*.yaml")))
def test_every_preset_still_loads(preset):
    (load_plant if "/plant/" in preset else load_config)([ROOT / preset])


def test_layered_presets_and_test_helper_values_still_load():
    load_config([ROOT / "config/paper-rig.yaml", ROOT / "config/paper-literal.yaml"])
    load_config([ROOT / "config/paper-rig.yaml", ROOT / "config/vehicles/pickup.yaml"])
    # tests/twoproc.py (guest 100 Hz, hub), tests/test_vcan_faults.py, cli/demo.py lockstep, procedures/bus_runner.py
    for sets in (["loop.rate_hz=100.0", "supervisor.stale_ms=200.0", "supervisor.max_stall_periods=200",
                  "controller.feedback.omega_n_rad_s=40", "controller.feedforward.lambda_rad_s=60",
                  "controller.observer.pole_rad_s=100"],
                 ["loop.rate_hz=1000.0", "supervisor.stale_ms=25.0", "supervisor.max_stall_periods=200"],
                 ["loop.rate_hz=100.0", "supervisor.stale_ms=200.0", "can.kernel_filters=false", "supervisor.e2e_window_s=1.0"],
                 ["supervisor.stale_ms=500", "can.rate_check_factor=null", "loop.trigger=frame"],
                 ["supervisor.overspeed_rpm=3000", "controller.feedback.recovery_max_tau_s=1000",
                  "controller.feedback.zeta=0.1", "controller.feedback.omega_n_rad_s=3000", "can.bitrate=500000"]):
        load_config([], sets)


# ------------------------------------------------------------------------------------------ 4. safety limits
ALL_OFF = ("can: {e2e: false}\nsupervisor: {stale_ms: 1e300, overspeed_rpm: 1e300, torque_limit_nm: 1e300, "
           "e2e_error_limit: 1000000000000, max_stall_periods: 1000000000000}\n")


def test_all_protections_off_is_refused(tmp_path):
    f = write(tmp_path, ALL_OFF)
    msg = err_of([f])
    assert str(f) in msg and "supervisor.stale_ms" in msg and "supervisor.overspeed_rpm" in msg


@pytest.mark.parametrize("item, key", [
    ("can.e2e=false", "e2e"), ("can.e2e_exempt=[DynoCommand]", "e2e"), ("supervisor.stale_ms=5000", "stale_ms"),
    ("supervisor.overspeed_rpm=50000", "overspeed_rpm"), ("supervisor.torque_limit_nm=1e5", "torque_limit_nm"),
    ("supervisor.e2e_error_limit=5000", "e2e_error_limit"), ("supervisor.e2e_window_s=100", "e2e_window_s"),
    ("supervisor.max_stall_periods=100000", "max_stall_periods"), ("supervisor.saturation_hold_s=3600", "saturation_hold_s"),
    ("supervisor.max_consecutive_overruns=5000", "max_consecutive_overruns"), ("supervisor.safe_ramp_per_s=0.01", "safe_ramp_per_s"),
    ("supervisor.e2e_window_s=0.002", "e2e_error_rate"),
])
def test_weakened_protection_needs_acknowledgement(item, key):
    extra = ["supervisor.e2e_window_s=10"] if key == "e2e_error_limit" else []  # keeps the error rate protective
    msg = err_of([], [item, *extra])
    assert f"--set {item}" in msg and f"add {key!r} to supervisor.unsafe_acknowledge" in msg, msg
    cfg = load_config([], [item, *extra, f"supervisor.unsafe_acknowledge=[{key}]"])
    warn = unsafe_settings(cfg)
    assert len(warn) == 1 and "acknowledged" in warn[0], warn


def test_acknowledged_beyond_the_hard_range_is_still_refused():
    msg = err_of([], ["supervisor.stale_ms=1e300", "supervisor.unsafe_acknowledge=[stale_ms]"])
    assert "supervisor.stale_ms" in msg and "≤ 1e+06" in msg


def test_unknown_acknowledgement_key():
    assert "supervisor.unsafe_acknowledge[0]" in err_of([], ["supervisor.unsafe_acknowledge=[everything]"])


def test_safety_enforced_on_direct_construction_and_assignment():
    with pytest.raises(ValueError, match="unsafe_acknowledge"):
        SupervisorConfig(stale_ms=5000.0)
    with pytest.raises(ValueError, match="unsafe_acknowledge"):
        Config(can={"e2e": False})
    s = SupervisorConfig()
    with pytest.raises(ValueError):
        s.stale_ms = 5000.0
    assert unsafe_settings(Config()) == [] and unsafe_settings(Config(supervisor={"autostart": True}))


def test_check_warns_for_each_acknowledged_unsafe_setting(capsys):
    rc = main(["check", "--no-rt-probe", "--set", "can.e2e=false", "--set", "supervisor.stale_ms=2000",
               "--set", "supervisor.unsafe_acknowledge=[e2e, stale_ms]"])
    out = capsys.readouterr().out
    assert rc == 0
    warnings = [ln for ln in out.splitlines() if ln.startswith("WARNING: unsafe setting")]
    assert len(warnings) == 2 and any("can.e2e" in w for w in warnings) and any("stale_ms" in w for w in warnings)


def test_check_refuses_everything_off_end_to_end(tmp_path):
    f = write(tmp_path, ALL_OFF)
    p = cli("check", "--no-rt-probe", "-c", str(f))
    assert p.returncode == 2 and "Traceback" not in p.stderr and "config ok" not in p.stdout
    assert str(f) in p.stderr and "supervisor.stale_ms" in p.stderr and len(p.stderr.splitlines()) < 25


# ------------------------------------------------------------------------------------------ 5. attribution
def test_cross_field_error_names_the_file_not_embedded_defaults(tmp_path):
    f = write(tmp_path, "controller:\n  limits: {u_min: 0.5, u_max: 0.2}\n")
    msg = err_of([f])
    assert f"{f}: controller.limits" in msg and "embedded defaults" not in msg


def test_cross_section_error_names_every_source(tmp_path):
    f = write(tmp_path, "supervisor: {e2e_error_limit: 100}\n")
    msg = err_of([f], ["loop.rate_hz=100"])
    assert str(f) in msg and "--set loop.rate_hz=100" in msg and "e2e_error_rate" in msg


def test_echoed_values_are_truncated(tmp_path):
    msg = err_of([], ["vehicle.mass_kg=" + "x" * 100_000])
    assert len(msg) < 400 and "..." in msg
    f = write(tmp_path, "vehicle:\n  mass_kg: '" + "y" * 100_000 + "'\n")
    assert len(err_of([f])) < 400


def test_many_errors_are_capped(tmp_path):
    f = write(tmp_path, "vehicle:\n" + "".join(f"  bad{i}: 1\n" for i in range(500)))
    msg = err_of([f])
    assert "... and 480 more" in msg and len(msg.splitlines()) < 25


# ------------------------------------------------------------------------------------------ 6. codec at load time
@pytest.mark.parametrize("item, path", [
    ("can.dbc=/nonexistent/x.dbc", "can.dbc"), ("can.dbc=/tmp", "can.dbc"), ("can.dbc=GARBAGE", "can.dbc"),
    ("can.signals.speed.message=Nope", "can.signals.speed.message"),
    ("can.signals.torque.signal=Nope", "can.signals.torque.signal"),
    ("can.signals.torque.dbc=/nonexistent/cell.dbc", "can.signals.torque.dbc"),
    ("can.e2e_exempt=[Nope]", "can.e2e_exempt"), ("can.data_ids={Nope: [0,1,2,3,4,5,6,7,8,9,10,11,12,13,14,15]}", "can.data_ids"),
])
@pytest.mark.parametrize("command", ["check", "run"])
def test_bad_catalogue_is_exit_2_before_anything_opens(tmp_path, capsys, item, path, command):
    if "GARBAGE" in item:
        item = item.replace("GARBAGE", str(write(tmp_path, b"\x00\xffnot a dbc\n", "g.dbc")))
    argv = [command, "--set", item] + (["--no-rt-probe"] if command == "check" else ["--no-db", "--no-rt", "--duration", "0.1"])
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"--set {item}: {path}:" in err and len(err.splitlines()) <= 3, err
    assert load_config([], [item]) is not None  # without the codec check the values themselves are fine


def test_bad_catalogue_end_to_end_emulate():
    p = cli("emulate", "--duration", "0.1", "--set", "can.signals.speed.message=Nope")
    assert p.returncode == 2 and "Traceback" not in p.stderr and "can.signals.speed.message" in p.stderr


# ------------------------------------------------------------------------------------------ 7. cycle CSV
@pytest.mark.parametrize("data, what", [
    (b"time_s,speed_mps\n0,0\n1,1\xe9\n", "offset 24"),
    (bytes(range(256)) * 8, "not a UTF-8"),
    (b"time_s,speed_mps\n0,0\x00\n1,1\n", "NUL byte"),
    (b"time_s,speed_mps\n0,0\n1,1e9\n", "beyond any drive cycle"),
    (b"time_s,speed_mps\n0,0\n1e9,1\n", "time 1e+09 s is outside a drive cycle"),
    (b"time_s,speed_mps\n-1,0\n1,1\n", "time -1 s is outside a drive cycle"),
    (b"time_s,speed_mps\n0,0\n0.000001,1\n2,1\n", "time step 1e-06 s after 0 s is below one loop period"),
])
def test_cycle_csv_garbage_is_exit_2(tmp_path, capsys, data, what):
    f = write(tmp_path, data, "trace.csv")
    assert main(["sim", "--no-db", "--duration", "0.1", "--cycle", str(f)]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and what in err, err


def test_cycle_csv_binary_end_to_end(tmp_path):
    f = write(tmp_path, b"\x7fELF\x02\x01\x01" + bytes(range(256)) * 4, "trace.csv")
    p = cli("sim", "--duration", "0.1", "--no-db", "--cycle", str(f))
    assert p.returncode == 2 and "Traceback" not in p.stderr and str(f) in p.stderr


# ------------------------------------------------------------------------------------------ end to end
@pytest.mark.parametrize("text, where", [
    ("vehicle:\n  mass_kg: 1500\nvehicle:\n  mass_kg: 1\n", "duplicate key vehicle"),
    ("vehicle: {mass_kg: true}\n", "vehicle.mass_kg"),
    ("[" * 20000 + "]" * 20000 + "\n", "deeper than"),
    ("", "empty config file"),
])
def test_cli_check_and_sim_exit_2_without_traceback(tmp_path, text, where):
    f = write(tmp_path, text)
    for argv in (["check", "--no-rt-probe", "-c", str(f)], ["sim", "--duration", "0.1", "--no-db", "-c", str(f)]):
        p = cli(*argv)
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        assert str(f) in p.stderr and where in p.stderr and len(p.stderr) < 1000


# ------------------------------------------------------------------------------------------ the table
_DEEP = "[" * 3000 + "]" * 3000
BAD_FILES = [
    # (file content, or None for "--set only", list of --set items)
    *[(f"vehicle: {{mass_kg: {v}}}\n", []) for v in ("true", "false", "'1500'", "1e300", "-1", "0", ".nan", ".inf",
                                                      "heavy", "[1]", "{a: 1}", "null", "5")],
    *[(f"rig: {{{k}: {v}}}\n", []) for k, v in (("j_dyno_kgm2", "1e200"), ("j_trans_kgm2", "0"), ("efficiency", "1.5"),
                                                 ("efficiency", "0"), ("dp_nominal_psi", "1e9"), ("damping_nms_per_rad", "-1"),
                                                 ("swash_time_constant_s", "'0.18'"), ("displacement_max_cc_per_rev", "true"))],
    *[(f"loop: {{{k}: {v}}}\n", []) for k, v in (("rate_hz", "0"), ("rate_hz", "1e9"), ("rt_priority", "100"),
                                                  ("status_every_n", "1.5"), ("lock_memory", "1"), ("cpu_affinity", "[-1]"),
                                                  ("trigger", "sometimes"))],
    *[(f"supervisor: {{{k}: {v}}}\n", []) for k, v in (("stale_ms", "1e300"), ("stale_ms", "5000"), ("overspeed_rpm", "1e9"),
                                                        ("torque_limit_nm", "1e300"), ("e2e_error_limit", "1000000000000"),
                                                        ("max_stall_periods", "100000"), ("e2e_window_s", "0"),
                                                        ("max_consecutive_overruns", "0"), ("autostart", "'yes'"),
                                                        ("unsafe_acknowledge", "[all]"), ("unsafe_acknowledge", "e2e"))],
    ("can: {e2e: false}\n", []),
    ("can: {e2e: 'no'}\n", []),
    ("can: {bitrate: '1M'}\n", []),
    ("can: {bitrate: 1e12}\n", []),
    ("can: {dbc: /nonexistent.dbc}\n", []),
    ("can: {dbc: /}\n", []),
    ("can: {signals: {speed: {message: Nope}}}\n", []),
    ("can: {e2e_exempt: [Nope]}\n", []),
    ("can: {interface: nonsense}\n", []),
    ("controller: {feedback: {zeta: 1e9}}\n", []),
    ("controller: {feedback: {structure: parallel}}\n", []),
    ("controller: {limits: {u_min: 0.5, u_max: 0.2}}\n", []),
    ("controller: {sensors: {torque_sign: true}}\n", []),
    ("controller: {observer: {order: 4}}\n", []),
    ("controller: {feedforward: {adapt_limits: [2, 0.5]}}\n", []),
    ("vehicle: {road_load: {kind: coastdown}}\n", []),
    ("vehicle: {road_load: {kind: physical, crr: 5}}\n", []),
    ("vehicle: {name: ''}\n", []),
    ("nonsense: 1\n", []),
    ("vehicle: 1500\n", []),
    ("vehicle: {mass_kg: 1500}\nvehicle: {mass_kg: 1}\n", []),
    ("vehicle: {mass_kg: 1500, mass_kg: 1}\n", []),
    ("a: &x 1\nb: *x\n", []),
    (_DEEP + "\n", []),
    ("", []), ("# c\n", []), ("null\n", []), ("{}\n", []), ("- 1\n", []), ("42\n", []),
    ("vehicle: {mass_kg: 1500\n", []),          # YAML syntax
    ("\tvehicle: 1\n", []),                     # tab
    (b"vehicle: {mass_kg: 15\xe900}\n", []),    # Latin-1
    (b"\x00\x01\x02\x03" * 100, []),            # binary
    (b"vehicle: {name: \x07}\n", []),           # control character
    (None, ["vehicle.mass_kg=abc"]), (None, ["vehicle.mass_kg=true"]), (None, ["vehicle.mass_kg=1e300"]),
    (None, ["vehicle.mass_kg"]), (None, ["=1"]), (None, ["vehicle..mass_kg=1"]), (None, ["a" + ".a" * 100 + "=1"]),
    (None, ["vehicle.mass_kg=" + _DEEP]), (None, ["vehicle.mass_kg={a: 1, a: 2}"]), (None, ["can.e2e=false"]),
    (None, ["plant.shaft.j_dyno_kgm2=1"]),      # check has no plant config
    (None, ["supervisor.unsafe_acknowledge=[e2e]", "can.e2e=false", "supervisor.stale_ms=1e300"]),
]


@pytest.mark.parametrize("content, sets", BAD_FILES, ids=[f"bad{i}" for i in range(len(BAD_FILES))])
def test_table_of_malformed_inputs_exit_2(tmp_path, capsys, content, sets):
    argv = ["check", "--no-rt-probe"]
    if content is not None:
        argv += ["-c", str(write(tmp_path, content))]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 2  # an unexpected exception (a traceback) fails the test here
    cap = capsys.readouterr()
    assert "config ok" not in cap.out
    assert cap.err.startswith("vvdyno-rt check: ") and len(cap.err) < 1500 and len(cap.err.splitlines()) < 25, cap.err
    if content is not None:
        assert str(tmp_path) in cap.err  # names the file
    else:
        assert "--set" in cap.err


def test_table_is_large_enough():
    assert len(BAD_FILES) >= 60


def test_missing_and_directory_config(tmp_path, capsys):
    assert main(["check", "--no-rt-probe", "-c", str(tmp_path / "nope.yaml")]) == 2
    assert main(["check", "--no-rt-probe", "-c", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "nope.yaml" in err and str(tmp_path) in err


def test_defaults_unchanged():
    assert load_config([ROOT / "config/paper-rig.yaml"]) == Config()
    assert load_plant([ROOT / "config/plant/paper-rig.yaml"]) == PlantConfig()
